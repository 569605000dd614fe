"""``livemap eval``: replay every vehicle of a trace, in time order, through the data plane at partition
point ``y``, and score the map against ground truth at every time step.

What is scored
--------------
* The ground-truth set at a step: objects visible to at least one connected vehicle (a box, visible
  fraction >= ``min_visible_fraction``, box >= ``min_box_px`` on both sides, centre within ``range_m`` of the
  camera): what the map could know.
* Position error: the distance on the ground plane (x, y) from a map object's position to the object's
  ground-truth *centre*, the paper's criterion (``criterion: centre``, the default). A camera sees an object's surface, not its centre, so
  the distance to the ground-truth *box* (0 inside it) is reported beside it: every figure under ``box`` is the
  same scoring with that distance (``criterion: box`` makes it the headline instead).
* The paper's criterion ("detected"): the object's identity is matched and its position error is under
  ``match_radius_m`` (1 m). A map object's identity is the ground-truth object it was most often associated
  with over the whole trace (the same global assignment IDF1 uses); ``detected_ratio`` is detected over
  ground truth, summed over steps.
* CLEAR-MOT and identity metrics from py-motmetrics (MOTA, MOTP in metres, IDF1, identity switches, and
  MOTA's misses and false positives) on world positions, with the map's reported view at that step as
  hypotheses (``livemap.map.reported_view``: confirmed objects seen within ``map.report_coast_s``, moved to
  the step) and ``match_radius_m`` as the distance limit; per class the same with each class alone. The
  detected ratio judges what the map holds, the paper's criterion; MOTA what it reports. A hypothesis
  within ``match_radius_m`` of a real object that the ground-truth set leaves out (beyond ``range_m``,
  mostly hidden, too small) and of no counted one is ignored, neither a hit nor a false positive, as MOT
  benchmarks treat detections of their "ignore" objects; ``ignored_hypotheses`` counts them. (The oracle sees exactly the counted set,
  so this only matters for real detectors.)
"""

from __future__ import annotations

import heapq
import math
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from typing import Literal, Mapping, Sequence
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from livemap import wire
from livemap.classes import CLASS_NAMES
from livemap.config import DataPlaneConfig, DetectionConfig, MapConfig, StrictModel
from livemap.detection import OracleDetector
from livemap.exports import TrackExport
from livemap.map import LiveMap, LocalMapReplica, reported_view
from livemap.pipeline import DataPlane, data_plane_from_config, oracle_detect
from livemap.trace import observable, open_trace
from pydantic import Field

MODELS_DIR = Path(__file__).resolve().parent.parent / "models"
SHIPPED_DETECTOR = MODELS_DIR / "detector.onnx"
SHIPPED_VAE = MODELS_DIR / "vae_encoder.onnx"


class EvalConfig(StrictModel):
    """What counts as visible, and as a correct position."""

    min_visible_fraction: float = Field(0.3, ge=0.0, le=1.0)
    min_box_px: float = Field(6.0, ge=0.0)
    range_m: float = Field(50.0, gt=0.0)
    match_radius_m: float = Field(1.0, gt=0.0)
    criterion: Literal["centre", "box"] = Field("centre", description="the headline's distance: to the object's "
                                                "centre (the paper's) or to its box; the other is reported too")
    detection: DetectionConfig = DetectionConfig()  # an ONNX detector's thresholds
    map: MapConfig = MapConfig()


def default_detector() -> str:
    return str(SHIPPED_DETECTOR) if SHIPPED_DETECTOR.exists() else "oracle"


def default_features() -> str:
    return "vae" if SHIPPED_VAE.exists() else "none"


def build_data_plane(trace, detector: str, features: str, vae_path: str | None, config: EvalConfig) -> DataPlane:
    """The data plane to evaluate; the oracle uses the evaluation's own visibility rule."""
    if features == "vae" and vae_path is None:
        vae_path = str(SHIPPED_VAE)
    plane = data_plane_from_config(DataPlaneConfig(detector=detector, detection=config.detection,
                                                   features=features, vae=vae_path), trace)
    if detector == "oracle":
        plane.detect = oracle_detect(OracleDetector(min_visible_fraction=config.min_visible_fraction,
                                                    min_box_px=config.min_box_px, max_range_m=config.range_m), trace)
    return plane


def _distances(gt_boxes: list, points: np.ndarray, criterion: str) -> np.ndarray:
    """(G, H) distances from points to the ground-truth objects: to their boxes, or on the ground plane to their
    centres (a map's location is where on the road an object is; the height of a 3.5 m truck's centre is not
    part of it, as in nuScenes' centre-distance criterion)."""
    if criterion == "box":
        return _box_distances(gt_boxes, points)
    centres = np.array([c for c, _, _ in gt_boxes], float).reshape(-1, 3)[:, :2]
    return np.linalg.norm(centres[:, None, :] - np.asarray(points, float).reshape(1, -1, 3)[:, :, :2], axis=2)


def _box_distances(gt_boxes: list, points: np.ndarray) -> np.ndarray:
    """(G, H) distances from points to upright ground-truth boxes (0 inside)."""
    out = np.zeros((len(gt_boxes), len(points)))
    for g, (center, size, yaw) in enumerate(gt_boxes):
        d = points - np.asarray(center)
        c, s = math.cos(yaw), math.sin(yaw)
        local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)
        out[g] = np.linalg.norm(np.maximum(np.abs(local) - np.asarray(size) / 2.0, 0.0), axis=1)
    return out


@dataclass
class _Step:
    t_s: float
    gt_ids: list[int]
    gt_cls: list[str]
    gt_boxes: list
    gt_centres: np.ndarray
    map_ids: list[int]
    map_cls: list[int]
    map_pos: np.ndarray
    updated: np.ndarray  # bool per map object: updated at this step (what the identity votes count)
    hyp_ids: list[int]  # the reported view: the MOT hypotheses
    hyp_cls: list[int]
    hyp_pos: np.ndarray
    uncounted_boxes: list = field(default_factory=list)  # real objects outside the ground-truth set


def _frames_in_time_order(trace):
    iters = [trace.frames(v) for v in trace.vehicles]
    return heapq.merge(*iters, key=lambda f: (f.t_s, f.vehicle_id))


def visible_truth(trace, config: EvalConfig, vehicles: Sequence[str] | None = None) -> dict[float, list]:
    """Per step time, the objects visible to at least one of ``vehicles`` (default: every connected vehicle
    of the trace; a run of some of them can only know what those saw). Ground truth only, no images."""
    steps = {s["t_s"]: s for s in trace.steps()}
    visible: dict[float, set[int]] = defaultdict(set)
    for vehicle in trace.vehicles if vehicles is None else vehicles:
        for frame in trace.frames(vehicle, load_images=False):
            cam = frame.cam_to_world[:3, 3]
            for obj in frame.objects:
                if observable(obj, cam, config.min_visible_fraction, config.min_box_px, config.range_m):
                    visible[frame.t_s].add(obj.id)
    return {t: [steps[t]["objects"][i] for i in sorted(visible.get(t, ()))] for t in sorted(steps)}


def make_step(t_s: float, truths: list, states, world: Mapping | None = None,
              map_config: MapConfig | None = None) -> _Step:
    """The ground truth and the map at one step; the map's reported view at ``t_s`` (``map_config``'s rule)
    gives the hypotheses. ``world`` (id -> object, every object at the step) gives the real objects outside
    the ground-truth set."""
    states = list(states)
    updated = np.array([abs(s.last_seen_s - t_s) < 1e-9 for s in states], bool)
    reported = reported_view(states, t_s, map_config or MapConfig())
    counted = {o.id for o in truths}
    uncounted = [(o.center_m, o.size_m, o.yaw_rad) for i, o in (world or {}).items() if i not in counted]
    return _Step(t_s, [o.id for o in truths], [o.cls for o in truths],
                 [(o.center_m, o.size_m, o.yaw_rad) for o in truths],
                 np.array([o.center_m for o in truths]).reshape(-1, 3), [s.id for s in states],
                 [s.cls for s in states], np.array([s.position_m for s in states]).reshape(-1, 3), updated,
                 [s.id for s in reported], [s.cls for s in reported],
                 np.array([s.position_m for s in reported]).reshape(-1, 3), uncounted)


def world_objects(trace) -> dict[float, Mapping]:
    """Per step time, every object in the world (id -> ObjectTruth)."""
    return {s["t_s"]: s["objects"] for s in trace.steps()}


def evaluate(trace_dir, detector: str | None = None, features: str | None = None, partition: int = 3,
             vae_path: str | None = None, config: EvalConfig | None = None, export_tracks: str | None = None,
             progress: bool = False, tracks_format: str | None = None,
             origin: tuple[float, float, float] | None = None) -> dict:
    from tqdm import tqdm

    config = config or EvalConfig()
    detector = detector or default_detector()
    features = features or default_features()
    trace = open_trace(trace_dir)
    plane = build_data_plane(trace, detector, features, vae_path, config)
    kind = plane.extraction.kind
    live = LiveMap(config.map, kind, plane.extraction.latent_dim)
    replicas = {v: LocalMapReplica(config.map, kind, plane.extraction.latent_dim) for v in trace.vehicles}
    truth = visible_truth(trace, config)
    world = world_objects(trace)
    bytes_shipped = bytes_raw = frames = 0
    steps: list[_Step] = []
    stage_s = Counter()
    # livemap.exports: this project's CSV, MOTChallenge-style CSV or GeoJSON (by format or the path's suffix)
    tracks = TrackExport(export_tracks, tracks_format, origin) if export_tracks else None
    started = time.perf_counter()

    def close_step(t_s: float) -> None:
        states = live.objects()
        steps.append(make_step(t_s, truth.get(t_s, []), states, world.get(t_s), config.map))
        if tracks:
            tracks.add(t_s, states)

    current_t = None
    n_frames_total = sum(len(trace.frame_records(v)) for v in trace.vehicles)
    for frame in tqdm(_frames_in_time_order(trace), total=n_frames_total, disable=not progress, desc="eval"):
        if current_t is not None and frame.t_s != current_t:
            close_step(current_t)
        current_t = frame.t_s
        t0 = time.perf_counter()
        inter = plane.vehicle_stages(frame, partition, replicas[frame.vehicle_id])
        t1 = time.perf_counter()
        # The daemons' encoder and decoder: what is counted is what a vehicle ships and the edge accepts.
        upload = wire.Upload(frames + 1, inter)
        shipped = wire.encode(upload)
        bytes_shipped += sum(len(b) for b in shipped)
        bytes_raw += sum(len(b) for b in wire.encode(upload, compress=False))
        obs, proposals, version = plane.edge_stages(wire.decode(shipped, expect=(wire.Upload,)).intermediate)
        t2 = time.perf_counter()
        delta = live.apply(obs, proposals, version)
        t3 = time.perf_counter()
        for replica in replicas.values():
            if not replica.apply(delta):
                replica.load_snapshot(live.snapshot())
        stage_s["vehicle"] += t1 - t0
        stage_s["wire_and_edge_stages"] += t2 - t1
        stage_s["match_and_combine"] += t3 - t2
        frames += 1
    if current_t is not None:
        close_step(current_t)
    if tracks:
        tracks.close()
    wall_s = time.perf_counter() - started
    return {
        "trace": str(trace_dir), "detector": detector, "features": features, "partition": partition,
        "frames": frames, **scores(steps, config),
        "map_objects_created": live.counters["objects_created"],
        "counters": {**plane.counters, **live.counters},
        "bytes_per_frame": round(bytes_shipped / max(frames, 1)), "raw_bytes_per_frame": round(bytes_raw / max(frames, 1)),
        "seconds": {k: round(v, 3) for k, v in stage_s.items()} | {"wall": round(wall_s, 2)},
        "config": config.model_dump(mode="json"),
    }


def scores(steps: list[_Step], config: EvalConfig) -> dict:
    """The headline scores by ``config.criterion``, and under its other name the same by the other distance."""
    other = "box" if config.criterion == "centre" else "centre"
    secondary = score_steps(steps, config, other)
    keep = ("detected", "detected_ratio", "mota", "motp_m", "idf1", "id_switches", "misses", "false_positives")
    return {**score_steps(steps, config, config.criterion), "criterion": config.criterion,
            other: {k: secondary[k] for k in keep} | {"per_class": {c: {"detected_ratio": r["detected_ratio"],
                                                                        "mota": r.get("mota")}
                                                                    for c, r in secondary["per_class"].items()}}}


def score_steps(steps: list[_Step], config: EvalConfig, criterion: str | None = None) -> dict:
    """The map against ground truth over all steps by one distance (``criterion``: centre or box; default the
    configuration's): the paper's detected ratio, CLEAR-MOT, IDF1, and the RMSE to the box and to the centre."""
    criterion = criterion or config.criterion
    import motmetrics as mm

    # Identity of each map object: the ground truth it was most often associated with (global, like IDF1).
    votes: dict[int, Counter] = defaultdict(Counter)
    for st in steps:
        hyp = np.flatnonzero(st.updated)
        if not len(st.gt_ids) or not len(hyp):
            continue
        dist = _distances(st.gt_boxes, st.map_pos[hyp], criterion)
        cls_ok = np.array([[CLASS_NAMES[st.map_cls[h]] == c for h in hyp] for c in st.gt_cls])
        cost = np.where((dist < config.match_radius_m) & cls_ok, dist, 1e9)
        for g, h in zip(*linear_sum_assignment(cost)):
            if cost[g, h] < 1e9:
                votes[st.map_ids[hyp[h]]][st.gt_ids[g]] += 1
    identity = {m: c.most_common(1)[0][0] for m, c in votes.items()}

    detected = total_gt = ignored_hypotheses = 0
    per_class_detected, per_class_total = Counter(), Counter()
    errors_box, errors_centre = [], []
    accumulators = {"all": mm.MOTAccumulator(auto_id=True)}
    for cls in CLASS_NAMES:
        accumulators[cls] = mm.MOTAccumulator(auto_id=True)
    for st in steps:
        total_gt += len(st.gt_ids)
        for c in st.gt_cls:
            per_class_total[c] += 1
        by_identity: dict[int, list[int]] = defaultdict(list)
        for k, m in enumerate(st.map_ids):
            if m in identity:
                by_identity[identity[m]].append(k)
        for g, gid in enumerate(st.gt_ids):
            ks = by_identity.get(gid)
            if not ks:
                continue
            d = _distances([st.gt_boxes[g]], st.map_pos[ks], criterion)[0]
            if d.min() < config.match_radius_m:
                detected += 1
                per_class_detected[st.gt_cls[g]] += 1
                k = ks[int(np.argmin(d))]
                errors_box.append(float(_box_distances([st.gt_boxes[g]], st.map_pos[[k]])[0, 0]))
                errors_centre.append(float(np.linalg.norm(st.map_pos[k, :2] - st.gt_centres[g, :2])))
        hyp = np.arange(len(st.hyp_ids))
        if len(hyp) and st.uncounted_boxes:  # on a real object the set leaves out: neither right nor wrong
            on_uncounted = _distances(st.uncounted_boxes, st.hyp_pos, criterion).min(0) < config.match_radius_m
            on_counted = (_distances(st.gt_boxes, st.hyp_pos, criterion).min(0) < config.match_radius_m
                          if st.gt_boxes else np.zeros(len(hyp), bool))
            ignore = on_uncounted & ~on_counted
            ignored_hypotheses += int(ignore.sum())
            hyp = hyp[~ignore]
        for name, acc in accumulators.items():
            gsel = [g for g, c in enumerate(st.gt_cls) if name == "all" or c == name]
            hsel = [h for h in hyp if name == "all" or CLASS_NAMES[st.hyp_cls[h]] == name]
            if name != "all" and not gsel and not hsel:
                continue
            dist = _distances([st.gt_boxes[g] for g in gsel], st.hyp_pos[hsel], criterion) if gsel and hsel else \
                np.zeros((len(gsel), len(hsel)))
            if name == "all" and gsel and hsel:
                cls_ok = np.array([[CLASS_NAMES[st.hyp_cls[h]] == st.gt_cls[g] for h in hsel] for g in gsel])
                dist = np.where(cls_ok, dist, np.nan)
            dist = np.where(dist < config.match_radius_m, dist, np.nan)
            acc.update([st.gt_ids[g] for g in gsel], [st.hyp_ids[h] for h in hsel], dist)

    mh = mm.metrics.create()
    names = [n for n, acc in accumulators.items() if len(acc.events)]
    summary = mh.compute_many([accumulators[n] for n in names], names=names,
                              metrics=["mota", "motp", "idf1", "num_switches", "num_misses",
                                       "num_false_positives", "num_objects"]) if names else None

    def row(name: str) -> dict:
        if summary is None or name not in names:
            return {"mota": None, "motp_m": None, "idf1": None, "id_switches": 0, "misses": 0, "false_positives": 0}
        r = summary.loc[name]
        # MOTA is 1 - errors / ground truth: undefined without ground truth (motmetrics gives -inf with false
        # positives, which JSON cannot carry), so None, as for a class with no events
        mota = _num(r["mota"]) if int(r["num_objects"]) else None
        return {"mota": mota, "motp_m": _num(r["motp"]), "idf1": _num(r["idf1"]),
                "id_switches": int(r["num_switches"]), "misses": int(r["num_misses"]),
                "false_positives": int(r["num_false_positives"])}

    per_class = {}
    for cls in CLASS_NAMES:
        if per_class_total[cls] or cls in names:
            per_class[cls] = {"ground_truth": per_class_total[cls],
                              "detected_ratio": _ratio(per_class_detected[cls], per_class_total[cls]),
                              **(row(cls) if cls in names else {})}
    return {"steps": len(steps), "ground_truth": total_gt, "detected": detected,
            "detected_ratio": _ratio(detected, total_gt), **row("all"), "ignored_hypotheses": ignored_hypotheses,
            "rmse_m": _rmse(errors_box), "rmse_centre_m": _rmse(errors_centre), "per_class": per_class}


def _num(x) -> float | None:
    x = float(x)
    return None if math.isnan(x) else round(x, 4)


def _ratio(a: int, b: int) -> float | None:
    return round(a / b, 4) if b else None


def _rmse(errors: list[float]) -> float | None:
    return round(float(np.sqrt(np.mean(np.square(errors)))), 4) if errors else None


def format_result(r: dict) -> str:
    """A short table for the terminal."""
    def f(x, spec=".3f"):
        return "-" if x is None else format(x, spec)

    other = "box" if r["criterion"] == "centre" else "centre"
    lines = [f"{r['trace']}: {r['frames']} frames, {r['steps']} steps; detector {r['detector']}, features "
             f"{r['features']}, partition y={r['partition']}; an object is detected within "
             f"{r['config']['match_radius_m']:g} m of its {r['criterion']}",
             f"detected ratio {f(r['detected_ratio'])} ({r['detected']}/{r['ground_truth']})  MOTA {f(r['mota'])}  "
             f"MOTP {f(r['motp_m'])} m  IDF1 {f(r['idf1'])}  ID switches {r['id_switches']}  "
             f"RMSE {f(r['rmse_centre_m'])} m to the centre, {f(r['rmse_m'])} m to the box; by the distance to the "
             f"{other}: detected ratio {f(r[other]['detected_ratio'])}, MOTA {f(r[other]['mota'])}",
             f"MOTA's errors: {r['misses']} misses, {r['false_positives']} false positives, {r['id_switches']} ID "
             f"switches; {r['ignored_hypotheses']} hypotheses on uncounted objects ignored",
             f"{'class':<14} {'truth':>6} {'detected':>9} {'MOTA':>7} {'IDF1':>7} {'IDsw':>5} {'miss':>5} {'FP':>5}"]
    for cls, row in r["per_class"].items():
        lines.append(f"{cls:<14} {row['ground_truth']:>6} {f(row['detected_ratio']):>9} {f(row.get('mota')):>7} "
                     f"{f(row.get('idf1')):>7} {row.get('id_switches', 0):>5} {row.get('misses', 0):>5} "
                     f"{row.get('false_positives', 0):>5}")
    lines.append(f"shipped {r['bytes_per_frame']} B/frame (raw {r['raw_bytes_per_frame']} B); counters {r['counters']}")
    return "\n".join(lines)
