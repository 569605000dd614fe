"""Test stand-ins for the simulator's inputs: a channel of given spectral efficiencies, vehicles that stand
still, a profile of exact numbers and a policy of fixed per-vehicle decisions (test code only)."""

from __future__ import annotations

import numpy as np

from livemap.control import Decision
from livemap.partition import PARTITIONS
from tools.sim.profile import HardwareInfo, PartitionSamples, Profile


class FixedChannel:
    """SE per vehicle (bit/s/Hz), optionally varying in time: ``se(t) = base * (1 + wobble * sin(t_s + i))``."""

    def __init__(self, se_up, se_down, wobble: float = 0.0, rssi_dbm: float = -70.0):
        self.base_up = np.asarray(se_up, np.float64)
        self.base_down = np.asarray(se_down, np.float64)
        self.wobble, self.rssi = wobble, rssi_dbm
        self.t_s = 0.0
        self.updates = 0

    def update(self, positions_m, t_s):
        self.t_s = t_s
        self.updates += 1

    def _factor(self):
        return 1.0 + self.wobble * np.sin(self.t_s + np.arange(len(self.base_up)))

    def uplink_se_bps_hz(self):
        return self.base_up * self._factor()

    def downlink_se_bps_hz(self):
        return self.base_down * self._factor()

    def uplink_rssi_dbm(self):
        return np.full(len(self.base_up), self.rssi)


class StillMobility:
    """Vehicles at fixed positions (``ArrayMobility``'s interface)."""

    def __init__(self, positions_m, duration_s: float = 3600.0):
        self.pos = np.asarray(positions_m, np.float64)
        self.n = len(self.pos)
        self.duration_s = duration_s

    def positions_m(self, t_s):
        return self.pos

    def heading_rad(self, t_s):
        return np.zeros(self.n)


class PerVehicle:
    """Vehicle ``v{i}`` gets ``decisions[i]``."""

    def __init__(self, decisions):
        self.decisions = [Decision(*d) for d in decisions]

    def decide(self, reports, now_s):
        return {v: self.decisions[int(v[1:])] for v in reports}


def make_profile(rows: dict[int, list[tuple[float, int, float, int]]], vehicle_scale: float = 1.0) -> Profile:
    """A profile whose ``y`` has the given (onboard_ms, uplink_bytes, edge_ms, downlink_bytes) rows (a ``y`` not
    given has the highest given ``y``'s); the edge time is all combination."""
    parts = {}
    for y in PARTITIONS:
        r = rows.get(y, rows[max(rows)])
        parts[y] = PartitionSamples(onboard_ms={"acquire": [row[0] for row in r]},
                                    uplink_bytes=[row[1] for row in r],
                                    edge_ms={"decode": [0.0] * len(r), "combine": [row[2] for row in r]},
                                    downlink_bytes=[row[3] for row in r])
    hw = HardwareInfo(cpu_model="test", cpu_cores=4, cpu_max_mhz=2000.0)
    return Profile(command="test", measured_utc="2026-01-01T00:00:00Z", trace="test", detector="oracle",
                   features="none", vehicle_hardware=hw, edge_hardware=hw, vehicle_scale=vehicle_scale,
                   partitions=parts)
