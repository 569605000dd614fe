"""D-HEAD, the paper's distributed algorithm (Algorithm 1), as a vehicle's ``Chooser``; and the fleet's choosers
run by one ``Policy`` for the simulator.

A vehicle's inputs are explicit, so the algorithm runs without sockets:

* ``observe(objects, t_s)``: its local map replica's objects (``livemap.map.ObjectState``) at one time slot; the
  vehicle objects (``vehicle_classes``, seen within ``max_age_s``) other than itself (one within
  ``self_exclusion_m`` of its own position is itself) are the other vehicles. ``observe_positions`` takes
  ``{key: (x, y)}`` directly.
* ``choose(report, edge)``: its own report. Whenever its last offloading has completed (no frame in flight,
  and a frame finished since the last schedule, or none made yet) it predicts the others' next positions
  ``g(t+1) = 2 g(t) - g(t-1)`` from their last two observed slots (one slot seen: where it was), gives them its
  own coverage radius, and runs HEAD's pruning (``aor_schedule``) over them and itself. Scheduled: ``y`` from
  the shared learned policy on its local state; otherwise ``x = 0``.

Without observations a vehicle is alone in its estimate and offloads. ``vehicle_agent`` observes the replica
at each control response, so the prediction's slot is the control interval (``control.interval_s``).

Its local state lacks the global part the edge has (the paper: "the lack of timely global states"): the
connected vehicles are those its own estimate schedules, and the queued ones are taken to be as many (at the
paper's 0.1 MHz the scheduled vehicles' links are saturated, so nearly all have a frame in flight).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

from livemap.classes import class_index
from livemap.control.head import UNSCHEDULED, system_state
from livemap.control.learned import LearnedPolicy
from livemap.control.policy import Decision, VehicleReport
from livemap.control.scheduling import aor_schedule
from livemap.control.state import state_vector


def predict_next(previous: tuple[float, float] | None, current: tuple[float, float]) -> tuple[float, float]:
    """The paper's linear prediction ``g(t+1) = 2 g(t) - g(t-1)`` (``previous`` None: ``current``)."""
    if previous is None:
        return current
    return (2.0 * current[0] - previous[0], 2.0 * current[1] - previous[1])


class DHeadChooser:
    def __init__(self, learned: LearnedPolicy, config):
        self.learned, self.config = learned, config
        self.vehicle_classes = {class_index(name) for name in config.vehicle_classes}
        self.history: dict[object, tuple[tuple[float, float] | None, tuple[float, float]]] = {}
        self.scheduled: bool = True  # before its first schedule a vehicle offloads (as HEAD's unplaced)
        self.connected = 1
        self.frames_at_schedule: int | None = None
        self.schedules = 0  # how many times it ran the pruning

    @classmethod
    def from_config(cls, config) -> "DHeadChooser":
        return cls(LearnedPolicy(config.policy), config)

    # -- the replica ---------------------------------------------------------------------------------

    def observe(self, objects: Iterable, t_s: float) -> None:
        """One time slot of the replica: its vehicle objects seen within ``max_age_s`` of ``t_s``."""
        self.observe_positions({o.id: (float(o.position_m[0]), float(o.position_m[1])) for o in objects
                                if o.cls in self.vehicle_classes and t_s - o.last_seen_s <= self.config.max_age_s})

    def observe_positions(self, positions: Mapping[object, tuple[float, float]]) -> None:
        """One time slot: each other vehicle's position; those absent from it are forgotten."""
        self.history = {k: (self.history[k][1] if k in self.history else None, (float(p[0]), float(p[1])))
                        for k, p in positions.items()}

    def predicted_positions(self, own_m: tuple[float, float] | None = None) -> np.ndarray:
        """(K, 2) the others' predicted next positions, without any within ``self_exclusion_m`` of ``own_m``."""
        pred = np.array([predict_next(prev, cur) for prev, cur in self.history.values()], np.float64).reshape(-1, 2)
        if own_m is not None and len(pred) and self.config.self_exclusion_m > 0:
            far = np.hypot(pred[:, 0] - own_m[0], pred[:, 1] - own_m[1]) > self.config.self_exclusion_m
            pred = pred[far]
        return pred

    # -- the decision --------------------------------------------------------------------------------

    def reschedule(self, report: VehicleReport) -> bool:
        """The pruning over its estimate (itself first); whether it is scheduled."""
        own = report.position_m
        if own is None:
            self.scheduled, self.connected = True, 1  # nowhere yet: it offloads, as HEAD does
        else:
            others = self.predicted_positions(own)
            centres = np.vstack([np.asarray(own, np.float64).reshape(1, 2), others])
            radii = np.full(len(centres), report.coverage_radius_m)  # the others are assumed to share its radius
            mask = aor_schedule(centres, radii, self.config.beta, stop_at_first_keep=self.config.stop_at_first_keep)
            self.scheduled, self.connected = bool(mask[0]), int(mask.sum())
        self.frames_at_schedule = report.frames
        self.schedules += 1
        return self.scheduled

    def choose(self, report: VehicleReport, edge: Decision | None = None) -> Decision:
        completed = report.frames_in_flight == 0 and report.frames != self.frames_at_schedule
        if completed or self.frames_at_schedule is None:
            self.reschedule(report)
        if not self.scheduled:
            return UNSCHEDULED
        system = system_state(self.config, self.connected, self.connected)
        return Decision(1, self.learned.choose(state_vector(report, system))[0])


class DHeadPolicy:
    """Each vehicle's D-HEAD chooser, its replica holding the other vehicles' reported positions at every
    decision (the simulator's stand-in for the shared map); one policy file for all."""

    def __init__(self, learned: LearnedPolicy, config):
        self.learned, self.config = learned, config
        self.choosers: dict[str, DHeadChooser] = {}

    @classmethod
    def from_config(cls, config) -> "DHeadPolicy":
        return cls(LearnedPolicy(config.policy), config)

    def decide(self, reports: Mapping[str, VehicleReport], now_s: float) -> dict[str, Decision]:
        positions = {v: r.position_m for v, r in reports.items() if r.position_m is not None}
        out = {}
        for v, report in reports.items():
            chooser = self.choosers.get(v)
            if chooser is None:
                chooser = self.choosers[v] = DHeadChooser(self.learned, self.config)
            chooser.observe_positions({k: p for k, p in positions.items() if k != v})
            out[v] = chooser.choose(report)
        return out
