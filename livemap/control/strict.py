"""HEAD-strict: HEAD whose schedule keeps the coverage constraint through its period, not only when it is made
(beyond the paper, whose HEAD meets beta at each schedule and on average, while vehicles driving off between
two schedules leave the instant coverage anywhere between 55% and 100%).

At each schedule a vehicle is unscheduled only if the scheduled union stays at or above ``beta`` of the whole
at the reported positions and, at ``beta + margin``, at the fleet's positions predicted every ``horizon_step_s``
up to ``horizon_s`` ahead (``aor_schedule``'s ``also_at``). The prediction is D-HEAD's, linear: each vehicle
keeps the velocity between its last two reported positions (``g(t + tau) = g(t) + tau (g(t) - g(t')) /
(t - t')``); a vehicle seen once stands still. The margin absorbs what the line misses (a turn, a stop).
The horizon defaults to the schedule's period (``interval_s``) or, if the policy is asked less often, the
time between its last two decisions, since a schedule holds until the next one.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from livemap.control.head import HeadPolicy, schedule_fleet
from livemap.control.learned import LearnedPolicy
from livemap.control.policy import VehicleReport


class HeadStrictPolicy(HeadPolicy):
    def __init__(self, learned: LearnedPolicy, config):
        super().__init__(learned, config)
        self.track: dict[str, tuple[float, np.ndarray, np.ndarray]] = {}  # vehicle -> (t_s, position, velocity)
        self.last_call_s: float | None = None
        self.call_gap_s = 0.0

    @classmethod
    def from_config(cls, config) -> "HeadStrictPolicy":
        return cls(LearnedPolicy(config.policy), config)

    def observe(self, reports: Mapping[str, VehicleReport], now_s: float) -> None:
        """Each placed vehicle's velocity from its previous report (zero when first seen)."""
        track = {}
        for v, r in reports.items():
            if r.position_m is None:
                continue
            t_s = now_s if r.t_s is None else float(r.t_s)
            p = np.asarray(r.position_m, np.float64)
            last = self.track.get(v)
            if last is None:
                track[v] = (t_s, p, np.zeros(2))
            elif t_s > last[0]:
                track[v] = (t_s, p, (p - last[1]) / (t_s - last[0]))
            else:  # the same pose again: its velocity stands
                track[v] = (last[0], last[1], last[2])
        self.track = track
        if self.last_call_s is not None and now_s > self.last_call_s:
            self.call_gap_s = now_s - self.last_call_s
        self.last_call_s = now_s

    def horizon_s(self) -> float:
        if self.config.horizon_s is not None:
            return self.config.horizon_s
        return max(self.config.interval_s, self.call_gap_s)

    def predicted_layouts(self, placed: list[str], centres: np.ndarray, now_s: float) -> list[np.ndarray]:
        """The placed vehicles' predicted centres at each step ahead."""
        steps = max(1, math.ceil(self.horizon_s() / self.config.horizon_step_s - 1e-9))
        velocity = np.array([self.track[v][2] for v in placed], np.float64).reshape(-1, 2)
        since = np.array([now_s - self.track[v][0] for v in placed], np.float64)  # a pose older than now
        taus = [min(k * self.config.horizon_step_s, self.horizon_s()) for k in range(1, steps + 1)]
        return [centres + velocity * (since + tau)[:, None] for tau in taus]

    def schedule(self, reports: Mapping[str, VehicleReport], now_s: float) -> set[str]:
        self.observe(reports, now_s)
        return super().schedule(reports, now_s)

    def schedule_now(self, reports: Mapping[str, VehicleReport], now_s: float) -> set[str]:
        return schedule_fleet(reports, self.config.beta, self.config.stop_at_first_keep,
                              ahead=lambda placed, centres: self.predicted_layouts(placed, centres, now_s),
                              ahead_beta=min(1.0, self.config.beta + self.config.margin))
