"""Checks a trace's geometry end to end: lift the robust depth at each mostly visible object's box centre
into the world with ``livemap.geometry`` and measure how far it lands from the object's ground-truth box.

This is the foundation's acceptance check (at least 95% of objects within 0.5 m) and a quick test that a
user's own trace (or RealSense recording with poses) has consistent intrinsics, depth and poses.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

from livemap.geometry import camera_to_world, pixel_to_camera, point_to_box_distance_m, robust_depth
from livemap.trace import open_trace


def check_projection(trace_dir, min_visible_fraction: float = 0.7, max_range_m: float = 50.0,
                     tolerance_m: float = 0.5, min_box_px: int = 4) -> dict:
    """Fraction of mostly visible objects within ``max_range_m`` whose lifted box centre is within
    ``tolerance_m`` of their ground-truth box, overall and per class."""
    trace = open_trace(trace_dir)
    errors_m: list[float] = []
    per_class_total: Counter = Counter()
    per_class_ok: Counter = Counter()
    invalid_depth = 0
    for vehicle in trace.vehicles:
        for frame in trace.frames(vehicle):
            cam_pos = frame.cam_to_world[:3, 3]
            for obj in frame.objects:
                if obj.bbox is None or obj.visible_fraction < min_visible_fraction:
                    continue
                u0, v0, u1, v1 = obj.bbox
                if u1 - u0 + 1 < min_box_px or v1 - v0 + 1 < min_box_px:
                    continue
                if np.linalg.norm(np.asarray(obj.center_m) - cam_pos) > max_range_m:
                    continue
                per_class_total[obj.cls] += 1
                depth = robust_depth(frame.depth_m, obj.bbox, seed=[frame.index, obj.id])
                if not math.isfinite(depth):
                    invalid_depth += 1
                    errors_m.append(math.inf)
                    continue
                p_cam = pixel_to_camera((u0 + u1) / 2.0, (v0 + v1) / 2.0, depth, frame.intrinsics)
                error = point_to_box_distance_m(camera_to_world(p_cam, frame.cam_to_world), obj.center_m,
                                                obj.size_m, obj.yaw_rad)
                errors_m.append(error)
                if error <= tolerance_m:
                    per_class_ok[obj.cls] += 1
    errors = np.asarray(errors_m)
    finite = errors[np.isfinite(errors)]
    return {
        "trace": str(trace_dir),
        "objects_checked": int(errors.size),
        "within_tolerance_fraction": float((errors <= tolerance_m).mean()) if errors.size else 0.0,
        "tolerance_m": tolerance_m,
        "invalid_depth": invalid_depth,
        "error_m_median": float(np.median(finite)) if finite.size else None,
        "error_m_p95": float(np.percentile(finite, 95)) if finite.size else None,
        "per_class": {cls: {"objects": n, "within_tolerance_fraction": per_class_ok[cls] / n}
                      for cls, n in sorted(per_class_total.items())},
    }
