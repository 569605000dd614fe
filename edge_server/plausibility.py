"""What a frame's objects must satisfy before they reach the map (docs/design.md, "Hardening"): a vehicle may
only write where it can see. No sockets, no clock: ``check`` takes one frame's observations, the pose the frame
was taken at and the map's time, and returns what may be applied with every rejection counted by reason.

Per object (the row is left out; the rest of the frame is applied): ``nonfinite`` (a NaN or infinite
coordinate), ``outside_area`` (outside ``plausibility.area``), ``out_of_coverage`` (farther than ``max_range_m``
from the frame's pose). Per frame (nothing of it is applied): ``future_timestamp`` (stamped later than the
map's time plus ``future_window_s``, plus the time the edge's clock ran since the map's time last moved: a frame
from the future would move the map's time forward, expire every other object and make its own objects outlive
them); before that, on receipt, ``frame_time_future`` (``received``: stamped later than the edge's wall clock plus
``clock_tolerance_s``; vehicles and edge keep their clocks in step, docs/design.md). The second bounds the map's
time by the edge's own clock, the first frame's included, for frames stamped on that shared clock; a replay on a
trace's own time (from t = 0) stays far below it and is bounded by the first check alone.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from livemap.config import PlausibilityConfig
from livemap.map import FrameObservations

ROW_REASONS = ("nonfinite", "outside_area", "out_of_coverage")


@dataclass(frozen=True)
class Checked:
    obs: FrameObservations | None  # None: the whole frame is rejected (``frame_reason``)
    proposals: list | None  # y = 4's proposals, None where rows were left out (the map re-matches)
    frame_reason: str | None
    rows: Counter  # rejected objects by reason


def _keep_rows(obs: FrameObservations, keep: np.ndarray) -> FrameObservations:
    features = obs.features
    if isinstance(features, np.ndarray):
        features = features[keep]
    elif features is not None:
        features = [f for f, k in zip(features, keep) if k]
    return FrameObservations(obs.frame_id, obs.vehicle_id, obs.t_s, obs.class_ids[keep], obs.positions_m[keep],
                             obs.confidences[keep], features)


class Plausibility:
    def __init__(self, config: PlausibilityConfig):
        self.config = config
        a = config.area
        self._lo = np.array([a.x_min_m, a.y_min_m, a.z_min_m])
        self._hi = np.array([a.x_max_m, a.y_max_m, a.z_max_m])

    def received(self, t_s: float, now_unix_s: float | None) -> str | None:
        """On receipt: ``frame_time_future`` for a frame stamped later than the edge's wall clock ``now_unix_s``
        plus ``clock_tolerance_s`` (None: no wall clock, a replay on a scripted one), else None."""
        if now_unix_s is not None and float(t_s) > now_unix_s + self.config.clock_tolerance_s:
            return "frame_time_future"
        return None

    def check(self, obs: FrameObservations, proposals: list | None, pose_m, map_time_s: float,
              idle_s: float = 0.0) -> Checked:
        """``idle_s``: how long the edge's clock ran since the map's time last moved (a quiet map's time stands
        still while the vehicles' clocks go on)."""
        if math.isfinite(map_time_s) and float(obs.t_s) > map_time_s + self.config.future_window_s + idle_s:
            return Checked(None, None, "future_timestamp", Counter())
        rows: Counter = Counter()
        pos = np.asarray(obs.positions_m, np.float64).reshape(len(obs), 3)
        keep = np.all(np.isfinite(pos), axis=1)
        rows["nonfinite"] = int((~keep).sum())
        with np.errstate(invalid="ignore"):
            inside = np.all((pos >= self._lo) & (pos <= self._hi), axis=1)
        rows["outside_area"] = int((keep & ~inside).sum())
        keep &= inside
        if pose_m is not None:
            reach = self.config.max_range_m
            with np.errstate(invalid="ignore", over="ignore"):
                near = np.sum((pos - np.asarray(pose_m, np.float64)) ** 2, axis=1) <= reach * reach
            rows["out_of_coverage"] = int((keep & ~near).sum())
            keep &= near
        rows = +rows  # only the reasons that occurred
        if keep.all():
            return Checked(obs, proposals, None, rows)
        return Checked(_keep_rows(obs, keep), None, None, rows)
