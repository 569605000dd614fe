"""D-HEAD, the paper's distributed algorithm (Algorithm 1), as a vehicle's ``Chooser``; and the fleet's choosers
run by one ``Policy`` for the simulator.

What a vehicle knows of the others is the **fleet**: the connected vehicles (CAVs) as the edge last heard of them,
each one's reported position, coverage radius and time (``FleetRecord``; the edge sends them in every
``ControlResponse``). The map's other vehicle objects (background traffic, parked cars) are not connected and are
not in it: counting them as vehicles that could cover for this one made it leave the schedule where it should
not. A vehicle's inputs are explicit, so the algorithm runs without sockets:

* ``observe(records)``: the fleet's records at one slot (``FleetEstimate``); a vehicle absent from them is
  forgotten, one whose record has not changed (the same ``t_s``) has not moved a slot on.
* ``choose(report, edge)``: its own report. Whenever its last offloading has completed (no frame in flight, and a
  frame finished since the last schedule, or none made yet) it predicts every fleet vehicle's next position
  ``g(t+1) = 2 g(t) - g(t-1)`` from its last two records (one record: where it was), each with its own radius,
  and runs HEAD's pruning (``aor_schedule``) over them. Scheduled: ``y`` from the shared learned policy on its
  local state; otherwise ``x = 0``.

Its own circle is predicted from its own records like the others' (not taken from its current pose): every
vehicle then prunes the same layout, in the same order (by vehicle id), and the fleet's schedules agree. With its
own circle at its current position and the others' one slot ahead, two vehicles that overlap each found the other
kept in its estimate and both left (the union fell below beta in half the slots). A vehicle not yet in the fleet
adds itself at its own position and radius; one with no position yet offloads (as HEAD's unplaced).

The pruning depends on the records alone, so an estimate computes it once per observation (``schedule``) and
every vehicle of the simulator, whose replicas all receive the same records at the same moment, shares one.

Its local state lacks the global part the edge has (the paper: "the lack of timely global states"): the
connected vehicles are those its estimate schedules, and the queued ones are taken to be as many (at the paper's
0.1 MHz the scheduled vehicles' links are saturated, so nearly all have a frame in flight).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

from livemap.control.head import UNSCHEDULED, system_state
from livemap.control.learned import LearnedPolicy
from livemap.control.policy import Decision, FleetRecord, VehicleReport
from livemap.control.scheduling import aor_schedule
from livemap.control.state import state_vector


def predict_next(previous: tuple[float, float] | None, current: tuple[float, float]) -> tuple[float, float]:
    """The paper's linear prediction ``g(t+1) = 2 g(t) - g(t-1)`` (``previous`` None: ``current``)."""
    if previous is None:
        return current
    return (2.0 * current[0] - previous[0], 2.0 * current[1] - previous[1])


class FleetEstimate:
    """One vehicle's view of the connected fleet: each vehicle's previous position and latest record."""

    def __init__(self):
        self.history: dict[str, tuple[tuple[float, float] | None, FleetRecord]] = {}
        self._schedules: dict[tuple[float, bool], dict[str, bool]] = {}  # (beta, stop_at_first_keep) -> schedule

    def observe(self, records: Iterable[FleetRecord]) -> None:
        """The fleet at one slot: a newer record moves its vehicle a slot on, the same one (same ``t_s``) does not,
        an older one is ignored; vehicles absent from ``records`` are forgotten."""
        history = {}
        for r in records:
            old = self.history.get(r.vehicle_id)
            if old is None:
                history[r.vehicle_id] = (None, r)
            elif r.t_s > old[1].t_s:
                history[r.vehicle_id] = (old[1].position_m, r)
            elif r.t_s == old[1].t_s:
                history[r.vehicle_id] = (old[0], r)
            else:
                history[r.vehicle_id] = old
        self.history = history
        self._schedules.clear()

    def __contains__(self, vehicle_id: str) -> bool:
        return vehicle_id in self.history

    def predicted(self) -> tuple[list[str], np.ndarray, np.ndarray]:
        """The fleet's ids (sorted), predicted next positions (K, 2) and radii (K,)."""
        ids = sorted(self.history)
        centres = np.array([predict_next(self.history[v][0], self.history[v][1].position_m) for v in ids],
                           np.float64).reshape(-1, 2)
        radii = np.array([self.history[v][1].radius_m for v in ids], np.float64)
        return ids, centres, radii

    def schedule(self, beta: float, stop_at_first_keep: bool = False,
                 own: tuple[str, tuple[float, float], float] | None = None) -> dict[str, bool]:
        """Vehicle id -> scheduled, the pruning over the predicted fleet; ``own`` (id, position, radius): a vehicle
        not in the fleet, added at its position (not remembered: the next records may hold it)."""
        key = (beta, stop_at_first_keep)
        if own is None and key in self._schedules:
            return self._schedules[key]
        ids, centres, radii = self.predicted()
        if own is not None:
            ids, centres, radii = ids + [own[0]], np.vstack([centres, np.reshape(own[1], (1, 2))]), \
                np.append(radii, own[2])
            order = np.argsort(ids, kind="stable")
            ids, centres, radii = [ids[k] for k in order], centres[order], radii[order]
        mask = aor_schedule(centres, radii, beta, stop_at_first_keep=stop_at_first_keep) if ids else []
        out = {v: bool(keep) for v, keep in zip(ids, mask)}
        if own is None:
            self._schedules[key] = out
        return out


class DHeadChooser:
    def __init__(self, learned: LearnedPolicy, config, estimate: FleetEstimate | None = None):
        self.learned, self.config = learned, config
        self.estimate = FleetEstimate() if estimate is None else estimate
        self.scheduled: bool = True  # before its first schedule a vehicle offloads (as HEAD's unplaced)
        self.connected = 1
        self.frames_at_schedule: int | None = None
        self.schedules = 0  # how many times it ran the pruning

    @classmethod
    def from_config(cls, config) -> "DHeadChooser":
        return cls(LearnedPolicy(config.policy), config)

    def observe(self, records: Iterable[FleetRecord]) -> None:
        """The edge's fleet records (each ``ControlResponse``'s)."""
        self.estimate.observe(records)

    # -- the decision --------------------------------------------------------------------------------

    def reschedule(self, report: VehicleReport) -> bool:
        """The pruning over its estimate of the fleet; whether it is scheduled."""
        beta, stop = self.config.beta, self.config.stop_at_first_keep
        if report.vehicle_id in self.estimate:
            schedule = self.estimate.schedule(beta, stop)
            self.scheduled = schedule[report.vehicle_id]
        elif report.position_m is None:
            schedule = self.estimate.schedule(beta, stop)
            self.scheduled = True  # nowhere yet: it offloads, as HEAD does
        else:
            schedule = self.estimate.schedule(beta, stop, own=(report.vehicle_id, tuple(report.position_m),
                                                               report.coverage_radius_m))
            self.scheduled = schedule[report.vehicle_id]
        self.connected = sum(schedule.values()) + int(report.vehicle_id not in schedule)
        self.frames_at_schedule = report.frames
        self.schedules += 1
        return self.scheduled

    def decision(self, report: VehicleReport) -> Decision:
        """The decision of its last schedule: ``y`` from the learned policy on its local state, or unscheduled."""
        if not self.scheduled:
            return UNSCHEDULED
        system = system_state(self.config, self.connected, self.connected)
        return Decision(1, self.learned.choose(state_vector(report, system))[0])

    def choose(self, report: VehicleReport, edge: Decision | None = None) -> Decision:
        completed = report.frames_in_flight == 0 and report.frames != self.frames_at_schedule
        if completed or self.frames_at_schedule is None:
            self.reschedule(report)
        return self.decision(report)


def fleet_records(reports: Mapping[str, VehicleReport], now_s: float) -> list[FleetRecord]:
    """The fleet as the edge publishes it: every placed vehicle's last reported position, radius and time."""
    return [FleetRecord(v, (float(r.position_m[0]), float(r.position_m[1])), float(r.coverage_radius_m),
                        float(now_s if r.t_s is None else r.t_s))
            for v, r in reports.items() if r.position_m is not None]


class DHeadPolicy:
    """Each vehicle's D-HEAD chooser for the simulator: at every decision the edge publishes the fleet's records
    (the reports' positions, radii and times) and every vehicle's replica receives them; one policy file for all.

    Every vehicle reschedules at every decision: its decision takes effect at its next task's start, i.e. when
    its last offloading completes, which is when the vehicle itself reschedules (``choose``), and no records
    arrive in between. The replicas are identical, so the choosers share one estimate (one pruning per
    decision, the same result as fifty)."""

    def __init__(self, learned: LearnedPolicy, config):
        self.learned, self.config = learned, config
        self.estimate = FleetEstimate()
        self.choosers: dict[str, DHeadChooser] = {}

    @classmethod
    def from_config(cls, config) -> "DHeadPolicy":
        return cls(LearnedPolicy(config.policy), config)

    def decide(self, reports: Mapping[str, VehicleReport], now_s: float) -> dict[str, Decision]:
        self.estimate.observe(fleet_records(reports, now_s))
        out = {}
        for v, report in reports.items():
            chooser = self.choosers.get(v)
            if chooser is None:
                chooser = self.choosers[v] = DHeadChooser(self.learned, self.config, self.estimate)
            chooser.reschedule(report)
            out[v] = chooser.decision(report)
        return out
