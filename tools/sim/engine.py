"""The paper's time-driven network simulator (section "Network Simulator"): vehicles' onboard compute, a shared
uplink, parallel edge server queues and a shared downlink, with tasks sampled from a measured profile.

What it models:

* **A task per offloading.** A vehicle's next task is created at the step its previous one completes (so its
  onboard FIFO never holds more than one). A task is one measured frame of the profile for its ``y`` (one aligned
  row of ``Profile.task_table``): onboard compute ms, uplink bytes, edge compute ms, downlink bytes.
* **Onboard compute**: the task's onboard time, at least one step.
* **Uplink, downlink**: the bandwidth is shared equally among the vehicles transmitting at that moment, each at the
  rate its channel allows: ``rate_i = SE_i x bandwidth / n`` (bit/s), SE from the channel in bit/s/Hz. A vehicle
  whose channel gives SE 0 keeps its share and sends nothing until its channel improves.
* **Edge**: ``servers`` parallel FIFO queues; an arriving task joins the queue with the least load, load being the
  queued work in ms (what the new task would wait; ties: the lowest server index).
* **Unscheduled vehicles** (``x = 0``) process every component on the vehicle and send nothing: the paper's "it
  will continue to process all the computation components locally, i.e., its offloading decision is the maximum
  by default". What the runtime runs for such a frame (``vehicle_agent``: the stages to ``LOCAL_PARTITION`` and
  matching and combination into its local map) is what a local task costs: the onboard time of a ``y = 3`` row
  plus that row's combination time, on the vehicle's hardware.
* **Latency** of a task: from the start of its onboard work to the end of its downlink, with its components
  (onboard, uplink, edge queue, edge compute, downlink). The uplink has no queue: sharing makes it slower, and a
  transfer starts at once.
* **Coverage** per time slot: the area of the union of the scheduled vehicles' circles over that of all vehicles'
  (exact, with the scheduler's geometry, ``livemap.control.coverage``).

Every state change happens on a multiple of ``step_ms`` (the paper's 1 ms: a stage that ends within a step ends at
that step's end), and the rates change only at step boundaries. The engine computes the step at which the next
change happens and moves there at once; the result is the same as stepping every millisecond (a test checks
it against a naive stepper), and it runs far faster. Task state is numpy arrays over vehicles; the shared links
use a virtual clock per link (the service one vehicle's channel of SE 1 would have received since the last
sync), so a step costs a few array reductions, whatever the number of vehicles transmitting.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Mapping
from heapq import heapify, heappop, heappush
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from livemap.control.coverage import union_area_m2
from livemap.control.policy import ChannelQuality, Decision, Hardware, Policy, VehicleReport
from livemap.partition import LOCAL_PARTITION, PARTITIONS
from tools.sim.config import SimConfig
from tools.sim.profile import EDGE_COMBINE, Profile

ONBOARD, UPLINK, EDGE, DOWNLINK, AWAIT = 0, 1, 2, 3, 4  # a vehicle's task stage (AWAIT: waiting for its y)
TOL = 1e-7  # virtual-clock slack (Hz s): a transfer within it of done is done (float rounding, not physics)
REBASE_HZ_S = 1e6  # a link's clock is rebased before it grows past this, so that TOL stays above its rounding
COMPONENTS = ("onboard_ms", "uplink_ms", "edge_queue_ms", "edge_compute_ms", "downlink_ms")


class ChannelModel(Protocol):
    """``livemap.channel.Channel``'s interface as the engine uses it."""

    def update(self, positions_m: np.ndarray, t_s: float) -> None: ...
    def uplink_se_bps_hz(self) -> np.ndarray: ...
    def downlink_se_bps_hz(self) -> np.ndarray: ...
    def uplink_rssi_dbm(self) -> np.ndarray: ...


class Mobility(Protocol):
    """``tools.sim.mobility.Mobility``: where each of ``n`` vehicles is at ``t_s``."""

    n: int
    duration_s: float

    def positions_m(self, t_s: float) -> np.ndarray: ...
    def heading_rad(self, t_s: float) -> np.ndarray: ...


def _steps(ms: float, step_ms: float) -> int:
    """Whole steps a duration occupies (a stage that ends inside a step ends at its end)."""
    return max(0, math.ceil(ms / step_ms - 1e-9))


def coverage_ratio(positions_m: np.ndarray, radii_m: np.ndarray, scheduled: np.ndarray) -> float:
    """Area of the union of the scheduled vehicles' circles over the area of the union of all circles (exact:
    ``livemap.control.coverage``, the scheduler's own geometry). All or none scheduled: 1 or 0 without a union."""
    n_scheduled = int(np.count_nonzero(scheduled))
    if n_scheduled == len(scheduled):
        return 1.0
    if n_scheduled == 0:
        return 0.0
    return float(union_area_m2(positions_m[scheduled], radii_m[scheduled]) / union_area_m2(positions_m, radii_m))


@dataclass
class SimResult:
    """Every completed task and every time slot of one run (``summary()`` for the numbers)."""

    config: SimConfig
    tasks: np.ndarray  # structured: vehicle, x, y, start_ms, latency_ms and the COMPONENTS
    coverage: np.ndarray  # (slots,) the ratio per coverage slot
    scheduled_ratio: np.ndarray  # (decisions,) the fraction of vehicles scheduled at each decision
    unfinished_age_ms: np.ndarray  # offloaded tasks in flight at the end: how long they had run
    sim_s: float
    wall_s: float
    macro_steps: int  # steps at which something changed (the rest were skipped)

    def summary(self, cdf_points: int = 101) -> dict:
        offloaded = self.tasks[self.tasks["x"] == 1]
        local = self.tasks[self.tasks["x"] == 0]
        lat = offloaded["latency_ms"]
        out: dict = {"tasks": int(len(offloaded)), "local_tasks": int(len(local))}
        if len(lat):
            q = np.linspace(0.0, 1.0, cdf_points)
            out["latency_ms"] = {"mean": _r(lat.mean()), "p50": _r(np.percentile(lat, 50)),
                                 "p95": _r(np.percentile(lat, 95)), "p99": _r(np.percentile(lat, 99)),
                                 "max": _r(lat.max())}
            out["latency_cdf"] = [[_r(v), _r(p, 4)] for v, p in zip(np.quantile(lat, q), q)]
            out["components_ms"] = {c: _r(offloaded[c].mean()) for c in COMPONENTS}
            out["tasks_per_y"] = {int(y): int(np.count_nonzero(offloaded["y"] == y)) for y in PARTITIONS}
        else:
            out["latency_ms"] = None  # nothing offloaded finished (see unfinished)
            out["latency_cdf"] = []
            out["components_ms"] = None
            out["tasks_per_y"] = {int(y): 0 for y in PARTITIONS}
        ages = self.unfinished_age_ms
        out["local_latency_ms_mean"] = _r(local["latency_ms"].mean()) if len(local) else None
        everything = np.concatenate([lat, ages])  # an unfinished task's latency is at least its age
        out["latency_ms_mean_at_least"] = _r(everything.mean()) if len(everything) else None
        out["unfinished"] = {"tasks": int(len(ages)), "age_ms_mean": _r(ages.mean()) if len(ages) else None,
                             "age_ms_max": _r(ages.max()) if len(ages) else None}
        cov = self.coverage
        out["coverage"] = {"mean": _r(cov.mean(), 4), "min": _r(cov.min(), 4),
                           "fraction_at_or_above_beta": _r(np.mean(cov >= self.config.beta - 1e-12), 4),
                           "slots": int(len(cov))}
        out["scheduled_ratio"] = _r(self.scheduled_ratio.mean(), 4)
        out["sim_s"] = _r(self.sim_s, 3)
        out["wall_s"] = _r(self.wall_s, 3)
        out["speed_x_realtime"] = _r(self.sim_s / self.wall_s, 1) if self.wall_s > 0 else None
        out["macro_steps"] = self.macro_steps
        return out


def _r(value, digits: int = 3):
    return round(float(value), digits)


_TASK_DTYPE = np.dtype([("vehicle", np.int32), ("x", np.int8), ("y", np.int8), ("start_ms", np.float64),
                        ("latency_ms", np.float64)] + [(c, np.float64) for c in COMPONENTS])


class Simulation:
    """One run of the network: ``run()`` to the end, or ``advance(t_s)`` / ``decide_pending(y)`` step by step.

    ``external_y``: scheduled vehicles' ``y`` comes from outside (the gymnasium Env): a vehicle whose task
    completes waits (``pending``) until ``decide_pending`` gives its next task's ``y``; the policy still decides
    ``x``. Otherwise the policy's ``y`` is used."""

    @classmethod
    def default_config(cls) -> SimConfig:
        return SimConfig()

    def __init__(self, config: SimConfig, profile: Profile, policy: Policy, channel: ChannelModel,
                 mobility: Mobility, *, external_y: bool = False, vehicle_ids: list[str] | None = None):
        if mobility.n != config.vehicles:
            raise ValueError(f"the mobility has {mobility.n} vehicles, the configuration {config.vehicles}")
        if mobility.duration_s < config.seconds:
            raise ValueError(f"the mobility lasts {mobility.duration_s:g} s, shorter than seconds={config.seconds:g}")
        self.config, self.profile, self.policy = config, profile, policy
        self.channel, self.mobility, self.external_y = channel, mobility, external_y
        n = config.vehicles
        self.n = n
        self.ids = vehicle_ids or [f"v{i}" for i in range(n)]
        self.index = {v: i for i, v in enumerate(self.ids)}
        self.rng = np.random.default_rng(config.seed)
        self.step_ms = config.step_ms
        self.step_s = config.step_ms / 1000.0
        if config.radius_range_m is not None:
            self.radii_m = self.rng.uniform(*config.radius_range_m, size=n)
        else:
            self.radii_m = np.broadcast_to(np.asarray(config.radius_m, np.float64), (n,)).copy()
        # the profile as Python lists (a task's numbers are read one at a time)
        self.tables = {y: profile.task_table(y).tolist() for y in PARTITIONS}
        local = profile.task_table(LOCAL_PARTITION)[:, 0] + \
            np.asarray(profile.partitions[LOCAL_PARTITION].edge_ms[EDGE_COMBINE]) * profile.vehicle_scale
        self.local_ms = local.tolist()
        self.hardware = Hardware(cpu_model=profile.vehicle_hardware.cpu_model,
                                 cpu_cores=profile.vehicle_hardware.cpu_cores,
                                 cpu_max_mhz=profile.vehicle_hardware.cpu_max_mhz,
                                 gpu_model=profile.vehicle_hardware.gpu_model)
        self.up_hz_step = config.uplink_bandwidth_mhz * 1e6 * self.step_s  # Hz x one step's seconds
        self.down_hz_step = config.downlink_bandwidth_mhz * 1e6 * self.step_s

        # Task state, one entry per vehicle, in lists: an event touches a few entries, and a list item is several
        # times cheaper to read or write than an array's.
        self.stage = [ONBOARD] * n
        self.task_x = [0] * n
        self.task_y = [0] * n
        self.t_start = [0] * n  # steps
        self.t_onboard_end = [0] * n
        self.t_up_end = [0] * n
        self.t_edge_start = [0] * n
        self.t_edge_end = [0] * n
        self.task_up_bits = [0.0] * n
        self.task_edge_steps = [0] * n
        self.task_down_bits = [0.0] * n
        self.up_bits = [0.0] * n  # bits left at the last sync
        self.down_bits = [0.0] * n
        self.up_vsync = [0.0] * n  # the link's virtual clock at that sync
        self.down_vsync = [0.0] * n
        # The next events: (step, vehicle) of onboard and edge compute ends; (virtual clock, vehicle) of transfer
        # ends. Every entry is live (a stage is never cut short); a channel sync rebuilds the transfer heaps.
        self.fixed_heap: list[tuple[int, int]] = []
        self.up_heap: list[tuple[float, int]] = []
        self.down_heap: list[tuple[float, int]] = []
        self.dec_x = np.ones(n, np.int8)  # the decision in force for each vehicle's next task
        self.dec_y = np.full(n, LOCAL_PARTITION, np.int8)
        self._dec_x = self.dec_x.tolist()
        self._dec_y = self.dec_y.tolist()
        self.frames = [0] * n
        self.latency_last_ms: list[float | None] = [None] * n
        self.y_last: list[int | None] = [None] * n
        self.server_free = [0] * config.servers  # the step each server's queue is worked off
        self.v_up = 0.0  # virtual clocks: Hz s each transmitting vehicle was given since the last channel sync
        self.v_down = 0.0
        self.n_edge = 0
        self.se_up = np.zeros(n)
        self.se_down = np.zeros(n)
        self._se_up: list[float] = [0.0] * n
        self._se_down: list[float] = [0.0] * n
        self.rssi_dbm = np.zeros(n)
        self.pending: deque[int] = deque()  # vehicles waiting for their next y (external_y)
        self.completed_since: list[tuple[int, int, float]] = []  # (vehicle, x, latency_ms): take_completed()

        self.now = 0  # steps
        self.end_step = _steps(config.seconds * 1000.0, self.step_ms)
        self.decision_steps = max(1, round(config.decision_interval_s * 1000.0 / self.step_ms))
        self.channel_steps = max(1, round(config.channel_interval_ms / self.step_ms))
        self.coverage_steps = max(1, round(config.coverage_interval_s * 1000.0 / self.step_ms))
        self.next_decision = self.next_channel = self.next_coverage = 0
        self.records: list[tuple] = []
        self.coverage_samples: list[float] = []
        self.scheduled_samples: list[float] = []
        self.macro_steps = 0
        self._u: list[float] = []  # pre-drawn uniforms for sampling profile rows
        self._u_next = 0
        self.wall_s = 0.0
        self._started = False

    # ------------------------------------------------------------------ running

    def start(self) -> None:
        """t = 0: the channel, the first decisions and coverage slot, every vehicle's first task."""
        if self._started:
            return
        self._started = True
        self._channel_update()
        self.next_channel = self.channel_steps
        self._decide()
        self.next_decision = self.decision_steps
        self._sample_coverage()
        self.next_coverage = self.coverage_steps
        for i in range(self.n):
            self._next_task(i)

    @property
    def done(self) -> bool:
        return self.now >= self.end_step and not self.pending

    @property
    def n_up(self) -> int:
        return len(self.up_heap)

    @property
    def n_down(self) -> int:
        return len(self.down_heap)

    def advance(self, until_s: float | None = None) -> bool:
        """Run to ``until_s`` (default: the end). False if it stopped early for a pending decision."""
        t0 = time.perf_counter()
        end = self.end_step if until_s is None else min(self.end_step, _steps(until_s * 1000.0, self.step_ms))
        self.start()
        reached = self._run_to(end)
        self.wall_s += time.perf_counter() - t0
        return reached

    def decide_pending(self, y: int) -> int:
        """Start the first pending vehicle's next task at ``y`` (external_y); returns the vehicle."""
        i = self.pending.popleft()
        self._start_task(i, 1, int(y))
        return i

    def run(self, progress: bool = False) -> SimResult:
        from tqdm import tqdm

        with tqdm(total=round(self.config.seconds), unit="sim s", disable=not progress, leave=False) as bar:
            t_s = 0.0
            while t_s < self.config.seconds:
                t_s = min(self.config.seconds, t_s + 1.0)
                self.advance(t_s)
                bar.update(1)
        return self.result()

    def _run_to(self, end: int) -> bool:
        fixed_heap, up_heap, down_heap = self.fixed_heap, self.up_heap, self.down_heap
        up_hz_step, down_hz_step, ceil = self.up_hz_step, self.down_hz_step, math.ceil
        while True:
            if self.pending:
                return False
            if self.now >= end:
                return True
            periodic = min(end, self.next_decision, self.next_channel, self.next_coverage)
            # the changes before the next periodic step (decision, coverage slot, channel refresh, the end)
            while True:
                now = self.now
                nxt = periodic
                if fixed_heap and fixed_heap[0][0] < nxt:
                    nxt = fixed_heap[0][0]
                share_up = share_down = 0.0
                if up_heap:
                    share_up = up_hz_step / len(up_heap)
                    gap = (up_heap[0][0] - self.v_up - TOL) / share_up
                    if gap < nxt - now:
                        nxt = now + (ceil(gap) if gap > 1.0 else 1)
                if down_heap:
                    share_down = down_hz_step / len(down_heap)
                    gap = (down_heap[0][0] - self.v_down - TOL) / share_down
                    if gap < nxt - now:
                        nxt = now + (ceil(gap) if gap > 1.0 else 1)
                dk = nxt - now
                self.v_up += share_up * dk
                self.v_down += share_down * dk
                self.now = nxt
                self.macro_steps += 1
                if nxt == periodic:
                    break
                self._transitions()
                if self.pending:
                    return False
            if periodic == self.next_decision:
                self._decide()
                self.next_decision += self.decision_steps
            if periodic == self.next_coverage:
                self._sample_coverage()
                self.next_coverage += self.coverage_steps
            self._transitions()
            if periodic == self.next_channel:
                self._channel_update()
                self.next_channel += self.channel_steps

    # ------------------------------------------------------------------ stages

    def _transitions(self) -> None:
        """Every stage that ends at this step, in order (a zero-length stage hands on within the step); events
        of one step are taken in vehicle order (a compute heap pops equal steps by vehicle already)."""
        now = self.now
        fixed, up, down = self.fixed_heap, self.up_heap, self.down_heap
        stage, task_x = self.stage, self.task_x
        again = True
        while again:
            again = False
            while fixed and fixed[0][0] <= now:
                i = heappop(fixed)[1]
                if stage[i] == ONBOARD:
                    self.t_onboard_end[i] = now
                    if task_x[i] == 0:
                        self._complete(i)
                    else:
                        self._enter_uplink(i)
                else:  # EDGE
                    self.n_edge -= 1
                    self.t_edge_end[i] = now
                    self._enter_downlink(i)
            if up and up[0][0] <= self.v_up + TOL:
                limit = self.v_up + TOL
                due = [heappop(up)[1]]
                while up and up[0][0] <= limit:
                    due.append(heappop(up)[1])
                if len(due) > 1:
                    due.sort()
                for i in due:
                    self.t_up_end[i] = now
                    again |= self._enter_edge(i)
            if down and down[0][0] <= self.v_down + TOL:
                limit = self.v_down + TOL
                due = [heappop(down)[1]]
                while down and down[0][0] <= limit:
                    due.append(heappop(down)[1])
                if len(due) > 1:
                    due.sort()
                for i in due:
                    self._complete(i)

    def _enter_uplink(self, i: int) -> None:
        self.stage[i] = UPLINK
        bits = self.task_up_bits[i]
        self.up_bits[i] = bits
        self.up_vsync[i] = self.v_up
        se = self._se_up[i]
        heappush(self.up_heap, (self.v_up + (bits / se if se > 0 else math.inf) if bits > 0 else self.v_up, i))

    def _enter_edge(self, i: int) -> bool:
        """Min-load assignment; True if the task's edge work is already done (zero compute, idle server)."""
        now = self.now
        free = self.server_free
        least = min(free)  # the least queued work: the earliest free; among idle servers (no work), the first
        s = free.index(least) if least > now else next(k for k, f in enumerate(free) if f <= now)
        start = max(least, now)
        end = start + self.task_edge_steps[i]
        free[s] = end
        self.stage[i] = EDGE
        self.n_edge += 1
        self.t_edge_start[i] = start
        heappush(self.fixed_heap, (end, i))
        return end <= now

    def _enter_downlink(self, i: int) -> None:
        self.stage[i] = DOWNLINK
        bits = self.task_down_bits[i]
        self.down_bits[i] = bits
        self.down_vsync[i] = self.v_down
        se = self._se_down[i]
        heappush(self.down_heap,
                 (self.v_down + (bits / se if se > 0 else math.inf) if bits > 0 else self.v_down, i))

    def _complete(self, i: int) -> None:
        now, ms = self.now, self.step_ms
        start, x, y = self.t_start[i], self.task_x[i], self.task_y[i]
        latency_ms = (now - start) * ms
        if x:
            onboard_end, up_end = self.t_onboard_end[i], self.t_up_end[i]
            edge_start, edge_end = self.t_edge_start[i], self.t_edge_end[i]
            self.records.append((i, 1, y, start * ms, latency_ms, (onboard_end - start) * ms,
                                 (up_end - onboard_end) * ms, (edge_start - up_end) * ms,
                                 (edge_end - edge_start) * ms, (now - edge_end) * ms))
        else:
            self.records.append((i, 0, y, start * ms, latency_ms, latency_ms, 0.0, 0.0, 0.0, 0.0))
        self.frames[i] += 1
        self.latency_last_ms[i] = latency_ms
        self.y_last[i] = y
        if self.external_y:  # the Env reads them; a plain run keeps only the records
            self.completed_since.append((i, x, latency_ms))
        self._next_task(i)

    def _next_task(self, i: int) -> None:
        x = self._dec_x[i]
        if x and self.external_y:
            self.stage[i] = AWAIT
            self.pending.append(i)
        else:
            self._start_task(i, x, self._dec_y[i])

    def _uniform(self) -> float:
        if self._u_next >= len(self._u):
            self._u = self.rng.random(4096).tolist()
            self._u_next = 0
        self._u_next += 1
        return self._u[self._u_next - 1]

    def _start_task(self, i: int, x: int, y: int) -> None:
        now, ms = self.now, self.step_ms
        self.stage[i] = ONBOARD
        self.task_x[i] = x
        self.t_start[i] = now
        if x:
            table = self.tables[y]
            onboard_ms, up_bytes, edge_ms, down_bytes = table[int(self._uniform() * len(table))]
            self.task_y[i] = y
            self.task_up_bits[i] = up_bytes * 8.0
            self.task_edge_steps[i] = _steps(edge_ms, ms)
            self.task_down_bits[i] = down_bytes * 8.0
        else:  # every component on the vehicle; the paper's "maximum" y
            onboard_ms = self.local_ms[int(self._uniform() * len(self.local_ms))]
            self.task_y[i] = PARTITIONS[-1]
        heappush(self.fixed_heap, (now + max(1, _steps(onboard_ms, ms)), i))  # acquisition is never free

    # ------------------------------------------------------------------ periodic

    def _channel_update(self) -> None:
        """New positions and spectral efficiencies; transfers in flight keep the bits they have sent."""
        t_s = self.now * self.step_s
        self.channel.update(np.asarray(self.mobility.positions_m(t_s), np.float64), t_s)
        se_up = np.maximum(np.asarray(self.channel.uplink_se_bps_hz(), np.float64), 0.0)
        se_down = np.maximum(np.asarray(self.channel.downlink_se_bps_hz(), np.float64), 0.0)
        self.rssi_dbm = np.asarray(self.channel.uplink_rssi_dbm(), np.float64)
        se_up_list, se_down_list = se_up.tolist(), se_down.tolist()
        self.v_up = self._resync(self.up_heap, self.up_bits, self.up_vsync, self.v_up, self._se_up, se_up_list)
        self.v_down = self._resync(self.down_heap, self.down_bits, self.down_vsync, self.v_down, self._se_down,
                                   se_down_list)
        self.se_up, self.se_down = se_up, se_down
        self._se_up, self._se_down = se_up_list, se_down_list

    @staticmethod
    def _resync(heap: list, bits: list, vsync: list, v: float, se_old: list, se_new: list) -> float:
        """A link's transfers re-timed for new SEs (each keeps the bits it has sent); returns the link's clock,
        rebased to 0 when the heap is rebuilt. With nothing changed (the CQI table's SE moves in steps) nothing
        is done until the clock grows past ``REBASE_HZ_S``."""
        if not heap:
            return 0.0
        if v < REBASE_HZ_S and all(se_old[i] == se_new[i] for _, i in heap):
            return v
        rebuilt = []
        for tag, i in heap:
            left = bits[i] - (v - vsync[i]) * se_old[i]
            bits[i] = left if left > 0.0 else 0.0
            vsync[i] = 0.0
            se = se_new[i]
            rebuilt.append(((bits[i] / se if se > 0.0 else math.inf) if bits[i] > 0.0 else 0.0, i))
        heap[:] = rebuilt
        heapify(heap)
        return 0.0

    def reports(self) -> "FleetReports":
        """Every vehicle's state now, as its control request would carry it."""
        return FleetReports(self)

    def _decide(self) -> None:
        decisions = self.policy.decide(self.reports(), self.now * self.step_s)
        try:
            chosen = [decisions[v] for v in self.ids]
        except KeyError as exc:
            raise ValueError(f"{type(self.policy).__name__} gave no decision for {exc.args[0]}") from None
        if not all(isinstance(d, Decision) for d in chosen):
            raise ValueError(f"{type(self.policy).__name__} answered something other than a Decision")
        self._dec_x = [d.x for d in chosen]
        self._dec_y = [d.y for d in chosen]
        self.dec_x[:] = self._dec_x
        self.dec_y[:] = self._dec_y
        self.scheduled_samples.append(float(self.dec_x.mean()))

    def _sample_coverage(self) -> None:
        pos = np.asarray(self.mobility.positions_m(self.now * self.step_s), np.float64)
        self.coverage_samples.append(coverage_ratio(pos, self.radii_m, self.dec_x == 1))

    def take_completed(self) -> list[tuple[int, int, float]]:
        """(vehicle, x, latency_ms) of the tasks completed since the last call."""
        out, self.completed_since = self.completed_since, []
        return out

    # ------------------------------------------------------------------ results

    def result(self) -> SimResult:
        tasks = np.array(self.records, dtype=_TASK_DTYPE) if self.records else np.zeros(0, _TASK_DTYPE)
        ages = np.array([(self.now - t) * self.step_ms for t, x, stage in zip(self.t_start, self.task_x, self.stage)
                         if x == 1 and stage != AWAIT], np.float64)
        return SimResult(config=self.config, tasks=tasks, coverage=np.asarray(self.coverage_samples),
                         scheduled_ratio=np.asarray(self.scheduled_samples), unfinished_age_ms=ages,
                         sim_s=self.now * self.step_s, wall_s=self.wall_s, macro_steps=self.macro_steps)


class FleetReports(Mapping):
    """Every vehicle's ``VehicleReport`` at one moment, built when a policy reads it (the baselines read only
    the ids, and a thousand reports every decision would cost more than the rest of the simulation)."""

    def __init__(self, sim: Simulation):
        self.t_s = sim.now * sim.step_s
        self.pos = np.asarray(sim.mobility.positions_m(self.t_s), np.float64).tolist()
        self.heading = np.asarray(sim.mobility.heading_rad(self.t_s), np.float64).tolist()
        self.rssi = sim.rssi_dbm.tolist()
        self.radii = sim.radii_m.tolist()
        self.in_flight = [int(x == 1 and stage not in (ONBOARD, AWAIT)) for x, stage in zip(sim.task_x, sim.stage)]
        self.frames, self.latency, self.y_last = list(sim.frames), list(sim.latency_last_ms), list(sim.y_last)
        self.hardware = sim.hardware
        self.ids = sim.ids
        self.index = sim.index

    def __getitem__(self, vehicle_id: str) -> VehicleReport:
        i = self.index[vehicle_id]
        return VehicleReport(vehicle_id=vehicle_id, coverage_radius_m=self.radii[i],
                             position_m=(self.pos[i][0], self.pos[i][1]), heading_rad=self.heading[i], t_s=self.t_s,
                             hardware=self.hardware, channel=ChannelQuality(rssi_dbm=self.rssi[i]),
                             frames=self.frames[i], frames_in_flight=self.in_flight[i],
                             latency_ms_last=self.latency[i], y_last=self.y_last[i])

    def __iter__(self):
        return iter(self.ids)

    def __len__(self) -> int:
        return len(self.ids)
