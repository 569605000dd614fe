"""``livemap trace info``: a trace's summary, from its metadata and ground truth (no image decoding,
except ``check_images=True``, which opens every image and so finds a missing or corrupt one)."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from livemap.trace import open_trace


def summarize_trace(trace_dir, check_images: bool = False) -> dict:
    trace = open_trace(trace_dir)
    steps = trace.steps()
    classes: dict[int, str] = {}
    for step in steps:
        for obj in step["objects"].values():
            classes[obj.id] = obj.cls
    range_m = float(trace.meta.get("perception_range_m", 50.0))
    vehicles = {}
    seen_by_any: set[int] = set()
    for vid in trace.vehicles:
        visible_counts, in_range_counts = [], []
        for frame in trace.frames(vid, load_images=check_images):
            cam = frame.cam_to_world[:3, 3]
            visible = [o for o in frame.objects if o.bbox is not None]
            seen_by_any.update(o.id for o in visible)
            visible_counts.append(len(visible))
            in_range_counts.append(sum(1 for o in visible if np.linalg.norm(np.asarray(o.center_m) - cam) <= range_m))
        intr = trace.intrinsics(vid)
        vehicles[vid] = {"frames": len(visible_counts), "object_id": trace.vehicle_object_ids.get(vid),
                         "image_px": [intr.width, intr.height],
                         "visible_objects_per_frame": float(np.mean(visible_counts)) if visible_counts else 0.0,
                         "visible_within_range_per_frame": float(np.mean(in_range_counts)) if in_range_counts else 0.0}
    size_bytes = sum(p.stat().st_size for p in Path(trace_dir).rglob("*") if p.is_file())
    return {
        "path": str(trace_dir),
        "scenario": trace.meta.get("scenario"),
        "seed": trace.meta.get("seed"),
        "fps": trace.fps,
        "seconds": trace.meta.get("seconds"),
        "steps": len(steps),
        "vehicles": vehicles,
        "objects": len(classes),
        "objects_by_class": dict(sorted(Counter(classes.values()).items())),
        "objects_seen_by_a_vehicle": len(seen_by_any),
        "size_mb": round(size_bytes / 1e6, 1),
        "images_checked": check_images,
    }


def format_summary(summary: dict) -> str:
    lines = [f"trace {summary['path']}: scenario {summary['scenario']}, seed {summary['seed']}, "
             f"{summary['steps']} steps at {summary['fps']:g} fps ({summary['seconds']:g} s), {summary['size_mb']} MB",
             f"objects: {summary['objects']} ({summary['objects_seen_by_a_vehicle']} seen by a connected vehicle)"]
    lines += [f"  {cls:<14} {n}" for cls, n in summary["objects_by_class"].items()]
    lines.append(f"{'vehicle':<10} {'frames':>6} {'size':>9} {'visible/frame':>14} {'in range/frame':>15}")
    for vid, v in summary["vehicles"].items():
        lines.append(f"{vid:<10} {v['frames']:>6} {v['image_px'][0]:>4}x{v['image_px'][1]:<4} "
                     f"{v['visible_objects_per_frame']:>14.1f} {v['visible_within_range_per_frame']:>15.1f}")
    return "\n".join(lines)
