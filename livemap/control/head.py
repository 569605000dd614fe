"""HEAD, the paper's central algorithm, and LiveMap-Lite, as ``Policy`` implementations (the edge daemon's and
the simulator's):

* **outer layer**, every ``interval_s`` (and at once when a vehicle the schedule does not know reports):
  ``aor_schedule`` over the reports' positions and coverage radii with ``beta``; a vehicle that has no position
  yet (no frame) cannot be placed and stays scheduled, so that its frames come; the unscheduled answer
  ``x = 0`` (every stage on the vehicle, ``y`` the maximum by the paper's default);
* **inner layer**, at every decision: the learned policy's ``y`` (``LearnedPolicy``) for each scheduled
  vehicle from its report and the system's state (``livemap.control.state``: the configured edge and
  bandwidths, the scheduled vehicles as connected, the vehicles with a frame in flight as queued).

LiveMap-Lite (``LitePolicy``) is the inner layer alone: every vehicle scheduled.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from livemap.control.learned import LearnedPolicy
from livemap.control.policy import Decision, VehicleReport
from livemap.control.scheduling import aor_schedule
from livemap.control.state import SystemState, queued_vehicles, state_vector
from livemap.partition import PARTITIONS

UNSCHEDULED = Decision(0, PARTITIONS[-1])


def system_state(config, connected: int, queued: int) -> SystemState:
    """The system's part of the state from a learned policy's configuration (``_LearnedPolicyConfig``)."""
    return SystemState(edge_servers=config.edge_servers, edge_speed=config.edge_speed,
                       connected_vehicles=connected, queued_vehicles=queued,
                       uplink_bandwidth_mhz=config.uplink_bandwidth_mhz,
                       downlink_bandwidth_mhz=config.downlink_bandwidth_mhz)


class LitePolicy:
    """Every vehicle scheduled; ``y`` from the learned policy."""

    def __init__(self, learned: LearnedPolicy, config):
        self.learned, self.config = learned, config

    @classmethod
    def from_config(cls, config) -> "LitePolicy":
        return cls(LearnedPolicy(config.policy), config)

    def schedule(self, reports: Mapping[str, VehicleReport], now_s: float) -> set[str]:
        return set(reports)

    def decide(self, reports: Mapping[str, VehicleReport], now_s: float) -> dict[str, Decision]:
        scheduled = self.schedule(reports, now_s)
        ids = sorted(v for v in reports if v in scheduled)
        out = {v: UNSCHEDULED for v in reports if v not in scheduled}
        if ids:
            system = system_state(self.config, len(ids), queued_vehicles(reports.values()))
            ys = self.learned.choose(np.stack([state_vector(reports[v], system) for v in ids]))
            out.update({v: Decision(1, y) for v, y in zip(ids, ys)})
        return out


class HeadPolicy(LitePolicy):
    """The outer layer on its own period, then the learned ``y`` for the scheduled."""

    def __init__(self, learned: LearnedPolicy, config):
        super().__init__(learned, config)
        self.scheduled: set[str] = set()
        self.known: set[str] = set()  # the vehicles the last schedule placed or kept
        self.next_schedule_s: float | None = None

    @classmethod
    def from_config(cls, config) -> "HeadPolicy":
        return cls(LearnedPolicy(config.policy), config)

    def schedule(self, reports: Mapping[str, VehicleReport], now_s: float) -> set[str]:
        due = self.next_schedule_s is None or now_s >= self.next_schedule_s - 1e-9
        if due or not set(reports) <= self.known:
            self.scheduled = self.schedule_now(reports, now_s)
            self.known = set(reports)
            if due:
                self.next_schedule_s = now_s + self.config.interval_s
        return self.scheduled

    def schedule_now(self, reports: Mapping[str, VehicleReport], now_s: float) -> set[str]:
        """The outer layer over the reports as they are."""
        return schedule_fleet(reports, self.config.beta, self.config.stop_at_first_keep)


def schedule_fleet(reports: Mapping[str, VehicleReport], beta: float, stop_at_first_keep: bool = False,
                   ahead=None, ahead_beta: float | None = None) -> set[str]:
    """The outer layer over the reports: ``aor_schedule`` of the placed vehicles, and every unplaced one.
    ``ahead(placed ids, their centres) -> layouts``: further layouts the constraint must hold at (at
    ``ahead_beta``; ``aor_schedule``'s ``also_at``)."""
    placed = sorted(v for v, r in reports.items() if r.position_m is not None)
    unplaced = {v for v, r in reports.items() if r.position_m is None}
    if not placed:
        return unplaced
    centres = np.array([reports[v].position_m for v in placed], np.float64)
    radii = np.array([reports[v].coverage_radius_m for v in placed], np.float64)
    mask = aor_schedule(centres, radii, beta, stop_at_first_keep=stop_at_first_keep,
                        also_at=() if ahead is None else ahead(placed, centres), also_beta=ahead_beta)
    return {v for v, keep in zip(placed, mask) if keep} | unplaced
