"""GPU check: the shipped detector and the edge's stages (y = 0: detection, projection, VAE extraction) on
onnxruntime's CUDA and, where present, TensorRT execution providers against the CPU: latency, and whether the
outputs agree within a stated tolerance. Without a GPU it says why it skips and exits 0.

    .venv/bin/python bench/bench_gpu.py [--trace .cache/traces/default] [--frames 20] [--runs 3]
        [--engine-cache DIR] [--json PATH]

Tolerances (FP32 kernels sum in another order than the CPU's; TensorRT builds FP16 kernels):

* CUDA: the detector's raw outputs within 1e-3 (absolute, on scores and box offsets); per frame the same
  detections, boxes within 0.5 px and confidences within 1e-3; the edge's observations the same in number,
  positions within 0.01 m and VAE features within 1e-3.
* TensorRT (FP16): at least 95% of the CPU's boxes have a box of the same class with IoU >= 0.9; positions of
  frames with the same number of observations within 0.10 m.

The trace is any trace folder (``make demo`` leaves ``.cache/traces/default``); ``--engine-cache`` keeps
TensorRT's engines (the first run builds them: minutes on a Jetson).
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from livemap.config import SHIPPED_MODELS_DIR, DataPlaneConfig, ExecutionConfig
from livemap.detection import OnnxDetector
from livemap.onnx_model import PROVIDER_NAMES, providers_from_config
from livemap.pipeline import data_plane_from_config
from livemap.trace import open_trace

ROOT = Path(__file__).resolve().parents[1]
DETECTOR = SHIPPED_MODELS_DIR / "detector.onnx"
VAE = SHIPPED_MODELS_DIR / "vae_encoder.onnx"
TOLERANCE = {
    "cuda": {"raw": 1e-3, "box_px": 0.5, "confidence": 1e-3, "position_m": 0.01, "feature": 1e-3},
    "tensorrt": {"matched_share": 0.95, "iou": 0.9, "position_m": 0.10},
}


def gpu_backends(engine_cache: Path) -> tuple[dict[str, ExecutionConfig], list[str]]:
    """The GPU backends this machine can run (an execution configuration each), and why the others cannot."""
    import onnxruntime as ort

    available = ort.get_available_providers()
    backends, why_not = {}, []
    for kind in ("cuda", "tensorrt"):
        if PROVIDER_NAMES[kind] not in available:
            why_not.append(f"{PROVIDER_NAMES[kind]} is not in this onnxruntime build (it has {available})")
            continue
        execution = ExecutionConfig(providers=[kind, "cpu"], tensorrt_engine_cache=engine_cache)
        used = OnnxDetector(DETECTOR, providers=providers_from_config(execution)).providers
        if used[0] != PROVIDER_NAMES[kind]:
            why_not.append(f"{PROVIDER_NAMES[kind]} is in this build but a session falls back to {used} "
                           "(no GPU, or no driver/CUDA/TensorRT libraries)")
            continue
        backends[kind] = execution
    return backends, why_not


def iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of each box of ``a`` (N x 4, x1 y1 x2 y2) with each of ``b`` (M x 4)."""
    lo, hi = np.maximum(a[:, None, :2], b[None, :, :2]), np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(hi - lo, 0.0, None), axis=2)
    area = lambda boxes: np.prod(boxes[:, 2:] - boxes[:, :2], axis=1)  # noqa: E731
    return inter / np.maximum(area(a)[:, None] + area(b)[None, :] - inter, 1e-9)


def time_detector(detector: OnnxDetector, images, runs: int) -> tuple[list[float], list, list]:
    """Inference latency per run (ms), and each image's raw outputs and detections (from the last run)."""
    times, raws, dets = [], [], []
    names, input_name = detector._output_names, detector._input_name
    for image in images:
        x, lb = detector.preprocess(image)
        for _ in range(runs):
            t0 = time.perf_counter()
            out = detector.session.run(names, {input_name: x})
            times.append((time.perf_counter() - t0) * 1e3)
        raws.append(out)
        dets.append(detector.postprocess(out, lb, image.shape[1], image.shape[0]))
    return times, raws, dets


def time_edge(plane, frames, runs: int) -> tuple[list[float], list]:
    """The edge's stages for a raw upload (y = 0), per frame (ms), and each frame's observations."""
    times, observations = [], []
    for frame in frames:
        inter = plane.vehicle_stages(frame, 0)
        for _ in range(runs):
            t0 = time.perf_counter()
            obs, _, _ = plane.edge_stages(inter)
            times.append((time.perf_counter() - t0) * 1e3)
        observations.append(obs)
    return times, observations


def compare(kind: str, cpu: dict, gpu: dict) -> dict:
    tol = TOLERANCE[kind]
    raw = max(float(np.max(np.abs(a - b))) for ra, rb in zip(cpu["raw"], gpu["raw"]) for a, b in zip(ra, rb))
    same_count = [len(a) == len(b) for a, b in zip(cpu["detections"], gpu["detections"])]
    matched = total = 0
    box_px = confidence = 0.0
    for a, b in zip(cpu["detections"], gpu["detections"]):
        total += len(a)
        if len(a) and len(b):
            overlap = iou(a.boxes_px, b.boxes_px) * (a.class_ids[:, None] == b.class_ids[None, :])
            matched += int(np.sum(overlap.max(axis=1) >= TOLERANCE["tensorrt"]["iou"]))
        if len(a) == len(b) and len(a):
            box_px = max(box_px, float(np.max(np.abs(a.boxes_px - b.boxes_px))))
            confidence = max(confidence, float(np.max(np.abs(a.confidences - b.confidences))))
    position_m = feature = 0.0
    for a, b in zip(cpu["observations"], gpu["observations"]):
        if len(a) == len(b) and len(a):
            position_m = max(position_m, float(np.nanmax(np.abs(a.positions_m - b.positions_m))))
            if a.features is not None and b.features is not None:
                feature = max(feature, float(np.nanmax(np.abs(np.asarray(a.features) - np.asarray(b.features)))))
    same_obs = [len(a) == len(b) for a, b in zip(cpu["observations"], gpu["observations"])]
    found = {"raw_max_abs": raw, "frames_same_detections": f"{sum(same_count)}/{len(same_count)}",
             "boxes_matched_share": matched / total if total else 1.0, "box_max_px": box_px,
             "confidence_max_abs": confidence, "frames_same_observations": f"{sum(same_obs)}/{len(same_obs)}",
             "position_max_m": position_m, "feature_max_abs": feature}
    if kind == "cuda":
        ok = (raw <= tol["raw"] and all(same_count) and box_px <= tol["box_px"] and confidence <= tol["confidence"]
              and all(same_obs) and position_m <= tol["position_m"] and feature <= tol["feature"])
    else:
        ok = found["boxes_matched_share"] >= tol["matched_share"] and position_m <= tol["position_m"]
    return {**found, "tolerance": tol, "within_tolerance": bool(ok)}


def summary_ms(values: list[float]) -> dict:
    return {"p50": round(statistics.median(values), 3), "mean": round(statistics.fmean(values), 3),
            "n": len(values)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trace", type=Path, default=ROOT / ".cache" / "traces" / "default")
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--runs", type=int, default=3, help="timed runs per frame")
    parser.add_argument("--engine-cache", type=Path, default=None, help="TensorRT's engine cache (default: a "
                                                                         "temporary folder)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        backends, why_not = gpu_backends(args.engine_cache or Path(tmp) / "trt")
        if not backends:
            result = {"skipped": "; ".join(why_not)}
            print("bench_gpu: skipped: " + result["skipped"])
        else:
            if not args.trace.is_dir():
                print(f"bench_gpu: error: --trace {args.trace}: no such trace folder (make demo generates one)",
                      file=sys.stderr)
                return 2
            trace = open_trace(args.trace)
            frames = list(itertools.islice(trace.frames(trace.vehicles[0]), args.frames))
            result = run(frames, {"cpu": ExecutionConfig(providers=["cpu"]), **backends}, args.runs)
            result["not_run"] = why_not
            for kind, row in result["backends"].items():
                line = (f"{kind:9s} detector {row['detector_ms']['p50']:8.2f} ms  "
                        f"edge stages {row['edge_ms']['p50']:8.2f} ms")
                if "agreement" in row:
                    line += "  within tolerance" if row["agreement"]["within_tolerance"] else "  OUT OF TOLERANCE"
                print(line)
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2))
    return 0 if all(row.get("agreement", {}).get("within_tolerance", True)
                    for row in result.get("backends", {}).values()) else 1


def run(frames, executions: dict[str, ExecutionConfig], runs: int) -> dict:
    images = [frame.color for frame in frames]
    outputs, rows = {}, {}
    for kind, execution in executions.items():
        detector = OnnxDetector(DETECTOR, providers=providers_from_config(execution))
        detector_ms, raw, dets = time_detector(detector, images, runs)
        plane = data_plane_from_config(DataPlaneConfig(detector=str(DETECTOR), features="vae", vae=VAE,
                                                       execution=execution), trace=None)
        edge_ms, observations = time_edge(plane, frames, runs)
        outputs[kind] = {"raw": raw, "detections": dets, "observations": observations}
        rows[kind] = {"providers": list(detector.providers), "detector_ms": summary_ms(detector_ms),
                      "edge_ms": summary_ms(edge_ms)}
        if kind != "cpu":
            rows[kind]["agreement"] = compare(kind, outputs["cpu"], outputs[kind])
            cpu_ms, gpu_ms = rows["cpu"]["detector_ms"]["p50"], rows[kind]["detector_ms"]["p50"]
            rows[kind]["speedup_detector"] = round(cpu_ms / gpu_ms, 2)
    return {"frames": len(frames), "runs_per_frame": runs, "backends": rows}


if __name__ == "__main__":
    sys.exit(main())
