"""Transmit-power schedules: stepped on a Wi-Fi interface with ``iw``, or emulated as link rates with tc.

The paper's testbed emulates wireless dynamics by stepping the Wi-Fi transmit power of the router and the
vehicles between 1 and 22 dBm with ``iw``. A schedule says which power holds for how long::

    steps:                 # or  sweep: {from_dbm: 1, to_dbm: 22, step_dbm: 3, hold_s: 10}
      - {dbm: 22, hold_s: 10}
      - {dbm: 1, hold_s: 10}
    repeat: 1              # 0: forever

On a radio, each step is ``iw dev DEV set txpower fixed <mBm>`` (mBm = 100 x dBm). Without one (``--emulate``),
each power is turned into a rate through the simulator's channel (``livemap.channel``: TR 38.901 UMi street
canyon path loss at ``distance_m``, thermal noise over the band plus the noise figure, the SINR, then the
rate model, Shannon by default) with the power as both the vehicle's and the access point's (the paper steps
both ends), and that rate is set with tc on the testbed links: the uplink rate on ``up``, the downlink's on
``down``.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from livemap.channel import UMI_FC_RANGE_GHZ, Channel, ChannelConfig
from livemap.config import StrictModel, load_config
from tools.emu.netns import EmuError, require_net_admin, require_tool, run

IW_DBM_RANGE = (-100.0, 100.0)  # what `iw ... txpower fixed` takes is the driver's business; this only catches typos


class Step(StrictModel):
    dbm: float = Field(..., ge=IW_DBM_RANGE[0], le=IW_DBM_RANGE[1])
    hold_s: float = Field(..., gt=0.0, le=86_400.0)


class Sweep(StrictModel):
    from_dbm: float = Field(..., ge=IW_DBM_RANGE[0], le=IW_DBM_RANGE[1])
    to_dbm: float = Field(..., ge=IW_DBM_RANGE[0], le=IW_DBM_RANGE[1])
    step_dbm: float = Field(..., gt=0.0)
    hold_s: float = Field(..., gt=0.0, le=86_400.0)


class TxPowerSchedule(StrictModel):
    """Transmit power over time (``steps``, or a ``sweep`` from one power to another)."""

    steps: list[Step] | None = Field(None, min_length=1, max_length=10_000)
    sweep: Sweep | None = None
    repeat: int = Field(1, ge=0, le=1_000_000, description="times through the steps; 0: forever")

    @model_validator(mode="after")
    def _one(self):
        if (self.steps is None) == (self.sweep is None):
            raise ValueError("give exactly one of steps and sweep")
        return self

    def step_list(self) -> list[Step]:
        if self.steps is not None:
            return list(self.steps)
        s = self.sweep
        sign = 1.0 if s.to_dbm >= s.from_dbm else -1.0
        n = int(np.floor(abs(s.to_dbm - s.from_dbm) / s.step_dbm + 1e-9)) + 1
        return [Step(dbm=round(s.from_dbm + sign * i * s.step_dbm, 6), hold_s=s.hold_s) for i in range(n)]

    def timeline(self, cycles: int | None = None) -> list[tuple[float, Step]]:
        """(start offset in s, step) for ``cycles`` passes (default ``repeat``; forever is not listable)."""
        cycles = self.repeat if cycles is None else cycles
        if cycles == 0:
            raise ValueError("a schedule that repeats forever has no finite timeline")
        out, t = [], 0.0
        for _ in range(cycles):
            for step in self.step_list():
                out.append((t, step))
                t += step.hold_s
        return out


def fixed_schedule(dbm: float, hold_s: float = 1.0) -> TxPowerSchedule:
    return TxPowerSchedule(steps=[Step(dbm=dbm, hold_s=hold_s)])


def load_schedule(path: str | Path, overrides=()) -> TxPowerSchedule:
    return load_config(path, TxPowerSchedule, overrides)


# ------------------------------------------------------------------------------------------ a real radio


def mbm(dbm: float) -> int:
    """iw's unit: mBm, hundredths of a dBm."""
    return int(round(dbm * 100))


def iw_command(dev: str, dbm: float) -> list[str]:
    return ["iw", "dev", dev, "set", "txpower", "fixed", str(mbm(dbm))]


def check_wireless(dev: str) -> None:
    """Refuse a device that is not an nl80211 wireless interface (the one kind ``iw`` drives)."""
    if not os.path.exists(f"/sys/class/net/{dev}"):
        raise EmuError(f"--dev {dev}: no such network interface")
    if not os.path.exists(f"/sys/class/net/{dev}/phy80211"):
        raise EmuError(f"--dev {dev} is not an nl80211 wireless interface (no /sys/class/net/{dev}/phy80211): "
                       f"iw cannot set its transmit power; use --emulate --testbed P to emulate the schedule")


def step_radio(dev: str, schedule: TxPowerSchedule, dry_run: bool = False, out=sys.stdout,
               sleep: Callable[[float], None] = time.sleep) -> int:
    """Step ``iw`` through the schedule (``dry_run``: print the commands with their times, run nothing)."""
    if dry_run:
        if not os.path.exists(f"/sys/class/net/{dev}/phy80211"):
            print(f"livemap-emu: note: {dev} is not an nl80211 wireless interface here; the commands would be refused",
                  file=sys.stderr)
        for offset_s, step in schedule.timeline(1 if schedule.repeat == 0 else None):
            print(f"+{offset_s:g}s {' '.join(iw_command(dev, step.dbm))}", file=out)
        if schedule.repeat == 0:
            print("(then again, forever)", file=out)
        return 0
    check_wireless(dev)
    require_tool("iw", "iw")
    require_net_admin("txpower")
    _follow(schedule, lambda step: run(iw_command(dev, step.dbm)), sleep)
    return 0


def _follow(schedule: TxPowerSchedule, apply: Callable[[Step], None], sleep: Callable[[float], None],
            should_stop: Callable[[], bool] = lambda: False) -> None:
    """Apply each step at its time (measured from the first, on the monotonic clock: no drift over a long run)."""
    start = time.monotonic()
    offset = 0.0
    cycle = 0
    while schedule.repeat == 0 or cycle < schedule.repeat:
        for step in schedule.step_list():
            wait = start + offset - time.monotonic()
            if wait > 0:
                sleep(wait)
            if should_stop():
                return
            apply(step)
            offset += step.hold_s
        cycle += 1
    wait = start + offset - time.monotonic()  # the last step holds for its time too
    if wait > 0 and not should_stop():
        sleep(wait)


# ------------------------------------------------------------------------------------------ emulated


class EmulatedChannelConfig(ChannelConfig):
    """``livemap.channel.ChannelConfig`` with the testbed's defaults: the paper's 5 GHz Wi-Fi router on a 20 MHz
    channel, the vehicle out of its sight (NLOS), no shadowing (the schedule is the only thing that changes),
    Shannon's rate capped at 64QAM's efficiency. At 50 m, 1 dBm gives 12.9 Mbit/s (y=0's 600 kB frames do not
    fit at 10 fps) and 22 dBm the cap, 111 Mbit/s."""

    carrier_ghz: float = Field(5.0, ge=UMI_FC_RANGE_GHZ[0], le=UMI_FC_RANGE_GHZ[1])
    bandwidth_mhz: float = Field(20.0, gt=0.0, le=400.0)
    los_state: Literal["random", "los", "nlos"] = "nlos"
    shadowing: bool = False
    rate_model: Literal["cqi", "shannon"] = "shannon"


class EmulationConfig(StrictModel):
    """How a transmit power becomes a link rate (``livemap-emu txpower --emulate``)."""

    distance_m: float = Field(50.0, ge=0.0, le=5000.0, description="vehicle to access point, horizontal")
    channel: EmulatedChannelConfig = EmulatedChannelConfig()
    min_rate_mbit: float = Field(0.01, gt=0.0, description="tc needs a positive rate: the floor of an outage")


def load_emulation(path: str | Path | None, overrides=()) -> EmulationConfig:
    return load_config(path, EmulationConfig, overrides)


def emulated_rates_mbit(config: EmulationConfig, dbm: float) -> tuple[float, float]:
    """(uplink, downlink) Mbit/s at transmit power ``dbm`` on both ends, from ``livemap.channel.Channel``."""
    channel_config = config.channel.model_copy(update={"ue_tx_power_dbm": dbm, "bs_tx_power_dbm": dbm})
    channel = Channel(channel_config, 1, np.random.default_rng(0))
    bs_x, bs_y = channel_config.bs_positions_m[0]
    channel.update(np.array([[bs_x + config.distance_m, bs_y]]), 0.0)
    bandwidth_hz = channel_config.bandwidth_mhz * 1e6
    up = float(channel.uplink_se_bps_hz()[0]) * bandwidth_hz / 1e6
    down = float(channel.downlink_se_bps_hz()[0]) * bandwidth_hz / 1e6
    return max(up, config.min_rate_mbit), max(down, config.min_rate_mbit)


def _pairs(values: list) -> list[tuple]:
    return list(zip(values[0::2], values[1::2]))


def emulate(prefix: str, vehicles: list[int], schedule: TxPowerSchedule, config: EmulationConfig,
            log_path: Path | None = None, out=sys.stdout, should_stop: Callable[[], bool] = lambda: False,
            sleep: Callable[[float], None] = time.sleep) -> list[dict]:
    """Follow the schedule on the testbed's vehicle links: at each step, the channel model's rates set with tc and
    read back. One record per step and vehicle (also appended to ``log_path`` as JSON lines)."""
    from tools.emu import shaping
    from tools.emu.testbed import require_testbed

    testbed = require_testbed(prefix)
    for k in vehicles:
        testbed.vehicle_host(k)
    records: list[dict] = []
    shaped: set[int] = set()
    log = open(log_path, "a") if log_path else None
    start = time.time()

    links = {k: shaping.testbed_links(testbed, k, "both") for k in vehicles}
    all_links = [link for k in vehicles for link in links[k]]  # v1 up, v1 down, v2 up, ...

    def apply(step: Step) -> None:
        up, down = emulated_rates_mbit(config, step.dbm)
        if not shaped:  # the first step: shape what is not shaped yet (a rate set before is changed in place)
            unshaped = [k for k, (u, d) in zip(vehicles, _pairs(shaping.read_rates(all_links))) if u is None or d is None]
            for k in unshaped:
                shaping.set_links([links[k][0]], rate_mbit=up)
                shaping.set_links([links[k][1]], rate_mbit=down)
            shaped.update(vehicles)
        applied_s = time.time()
        shaping.change_rates([(link, rate) for k in vehicles for link, rate in zip(links[k], (up, down))])
        applied = shaping.read_rates(all_links)
        for i, k in enumerate(vehicles):
            record = {"unix_s": round(applied_s, 4), "t_s": round(applied_s - start, 4), "vehicle": k,
                      "dbm": step.dbm, "up_mbit": round(up, 4), "down_mbit": round(down, 4),
                      "applied_up_mbit": applied[2 * i], "applied_down_mbit": applied[2 * i + 1]}
            records.append(record)
            if log:
                log.write(json.dumps(record) + "\n")
                log.flush()
        print(f"+{applied_s - start:.2f}s {step.dbm:g} dBm: up {up:.2f} Mbit/s, down {down:.2f} Mbit/s "
              f"on {prefix} v{','.join(map(str, vehicles))}", file=out, flush=True)

    try:
        _follow(schedule, apply, sleep, should_stop)
    finally:
        if log:
            log.close()
    return records
