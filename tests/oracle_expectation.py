"""Expectations for the oracle map computed from a trace's ground truth alone, independently of the map and of
the evaluation's scoring (tests/test_evaluate.py, tests/test_acceptance_dataplane.py)."""

from __future__ import annotations

import csv
import io
from collections import Counter, defaultdict

from livemap.geometry import point_to_box_distance_m
from livemap.trace import observable, open_trace
from tools.evaluate import EvalConfig


def oracle_expectation(trace_dir, config=None):
    """What the oracle map must score, computed from the trace's ground truth alone (not from the map or the
    scoring): the oracle detects exactly the objects ``observable`` counts, each vehicle's detection of an
    object joins that object's map object, and the map reports an object once it has combined
    ``report_min_observations`` detections (an object unseen for longer than ``ttl_s`` comes back as a new
    one). So at each step every visible object is a hit or, while it has
    fewer detections so far, a miss; nothing else is reported (no false positives, no identity switches)."""
    config = config or EvalConfig()
    trace = open_trace(trace_dir)
    seen_by: dict[float, dict[int, int]] = defaultdict(Counter)  # step -> object -> vehicles that see it
    cls_of = {}
    for vehicle in trace.vehicles:
        for frame in trace.frames(vehicle, load_images=False):
            for o in frame.objects:
                if observable(o, frame.cam_to_world[:3, 3], config.min_visible_fraction, config.min_box_px,
                              config.range_m):
                    seen_by[frame.t_s][o.id] += 1
                    cls_of[o.id] = o.cls
    map_config = config.map
    detections, last_seen = Counter(), {}
    truth, misses, rows, created = Counter(), Counter(), 0, 0
    for t in sorted(seen_by):
        for obj_id, n in seen_by[t].items():
            if obj_id not in last_seen or last_seen[obj_id] < t - map_config.ttl_s:
                detections[obj_id] = 0  # new, or expired since: a new map object, unconfirmed
                created += 1
            detections[obj_id] += n
            last_seen[obj_id] = t
        for obj_id in seen_by[t]:
            truth[cls_of[obj_id]] += 1
            misses[cls_of[obj_id]] += detections[obj_id] < map_config.report_min_observations
        rows += sum(1 for seen in last_seen.values() if seen >= t - map_config.ttl_s)  # held until the TTL
    return {"truth": truth, "misses": misses, "objects": created, "track_rows": rows}


def updated_track_errors_m(trace_dir, tracks_csv: str) -> list[float]:
    """Per exported row of an object updated at its step: the distance to the nearest ground-truth box of its
    class at that step (livemap.geometry's box distance, not the evaluation's)."""
    steps = {round(s["t_s"], 3): s["objects"] for s in open_trace(trace_dir).steps()}
    errors = []
    for row in csv.DictReader(io.StringIO(tracks_csv)):
        if row["last_seen_s"] != row["t_s"]:
            continue
        point = [float(row[k]) for k in ("x_m", "y_m", "z_m")]
        errors.append(min(point_to_box_distance_m(point, o.center_m, o.size_m, o.yaw_rad)
                          for o in steps[float(row["t_s"])].values() if o.cls == row["cls"]))
    return errors
