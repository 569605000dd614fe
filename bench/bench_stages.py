"""Benchmark: the data plane on this CPU at 741x540, on a freshly generated trace.

Prints, measured in one run:
* per-stage latency (median, p95, ms) for every stage that exists: acquisition, detection (the oracle, and
  an ONNX detector when ``models/detector.onnx`` is shipped or ``--detector`` is given), projection,
  extraction (ORB; the VAE when ``models/vae_encoder.onnx`` is shipped or ``--vae`` is given), matching
  with combination, and the wire (encode + decode);
* bytes shipped per frame for each partition point y, raw and LZ4-compressed, and their ratio;
* feature bytes per object, VAE against ORB.

    .venv/bin/python bench/bench_stages.py [--trace DIR] [--frames 120] [--json PATH]
"""

from __future__ import annotations

import argparse
import heapq
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from livemap import wire
from livemap.codec import unpack_ragged
from livemap.config import GeneratorConfig
from livemap.detection import OracleDetector
from livemap.features import OrbExtractor
from livemap.map import LiveMap, LocalMapReplica
from livemap.pipeline import PARTITIONS, DataPlane, Extraction, acquire, oracle_detect
from livemap.trace import open_trace
from tools.evaluate import SHIPPED_DETECTOR, SHIPPED_VAE

VAE_LATENT_DIM_PAPER = 25


def stats(ms: list[float]) -> dict:
    return {"median_ms": round(float(np.median(ms)), 3), "p95_ms": round(float(np.percentile(ms, 95)), 3),
            "n": len(ms)}


def timed(fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    return out, (time.perf_counter() - t0) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trace", help="a trace folder (default: generate a 4-vehicle intersection)")
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--detector", help="an ONNX detector (default: the shipped one, if any)")
    parser.add_argument("--vae", help="an ONNX VAE encoder (default: the shipped one, if any)")
    parser.add_argument("--json")
    args = parser.parse_args()
    tmp = None
    trace_dir = args.trace
    if trace_dir is None:
        tmp = tempfile.TemporaryDirectory()
        from tools.citygen.generate import generate_trace

        trace_dir = Path(tmp.name) / "bench"
        generate_trace(GeneratorConfig(vehicles=4, seconds=max(args.frames / 40.0, 1.0), seed=4242), trace_dir,
                       progress=False)
    trace = open_trace(trace_dir)
    frames = list(heapq.merge(*[trace.frames(v) for v in trace.vehicles], key=lambda f: (f.t_s, f.vehicle_id)))
    frames = frames[:args.frames]

    oracle = OracleDetector()
    orb = OrbExtractor()
    # the models as the data plane runs them (livemap.pipeline.data_plane_from_config's defaults)
    from livemap.config import DetectionConfig
    from livemap.onnx_model import session_options

    detection = DetectionConfig()
    detector = None
    detector_path = args.detector or (str(SHIPPED_DETECTOR) if SHIPPED_DETECTOR.exists() else None)
    if detector_path:
        from livemap.detection import OnnxDetector

        detector = OnnxDetector(detector_path, conf_threshold=detection.conf_threshold,
                                iou_threshold=detection.iou_threshold, nms_class_groups=detection.nms_class_groups,
                                session_options=session_options())
    vae = None
    vae_path = args.vae or (str(SHIPPED_VAE) if SHIPPED_VAE.exists() else None)
    if vae_path:
        from livemap.features import VaeEncoder

        vae = VaeEncoder(vae_path, session_options=session_options())

    # Per-stage latency, each stage on its real inputs, one frame at a time.
    plane = DataPlane(oracle_detect(oracle, trace), Extraction.orb(orb))
    live = LiveMap(feature_kind="orb")
    times: dict[str, list[float]] = {k: [] for k in ("acquire", "detect_oracle", "detect_onnx", "project",
                                                     "extract_orb", "extract_vae", "match_combine",
                                                     "wire_y3_encode_decode")}
    orb_bytes, n_objects = 0, 0
    for frame in frames:
        _, ms = timed(acquire, frame)
        times["acquire"].append(ms)
        _, ms = timed(oracle.detect_frame, frame)
        times["detect_oracle"].append(ms)
        if detector is not None:
            _, ms = timed(detector.detect, frame.color)
            times["detect_onnx"].append(ms)
        inter = plane.vehicle_stages(frame, 3, None)
        stage = inter.header["stage_ms"]
        times["project"].append(stage["project_ms"])
        times["extract_orb"].append(stage["extract_ms"])
        crops_inter = plane.vehicle_stages(frame, 2, None)
        if vae is not None and "crops" in crops_inter.arrays:
            crops = unpack_ragged(crops_inter.arrays["crops"], crops_inter.arrays["crop_shapes"], (3,))
            _, ms = timed(vae.extract, crops)
            times["extract_vae"].append(ms)
        orb_bytes += int(inter.arrays["orb"].nbytes)
        n_objects += len(inter.arrays["boxes"])
        received, ms = timed(lambda i: wire.decode(wire.encode(wire.Upload(1, i))), inter)
        times["wire_y3_encode_decode"].append(ms)
        obs, _, _ = plane.edge_stages(received.intermediate)
        _, ms = timed(live.apply, obs)
        times["match_combine"].append(ms)

    # Bytes per partition point (features as the pipeline would ship them: ORB here; VAE computed below).
    sizes = {}
    for y in PARTITIONS:
        plane_y = DataPlane(oracle_detect(oracle, trace), Extraction.orb(orb))
        live_y, replica = LiveMap(feature_kind="orb"), LocalMapReplica(feature_kind="orb")
        raw, compressed = [], []
        for frame in frames:
            upload = wire.Upload(len(raw) + 1, plane_y.vehicle_stages(frame, y, replica))
            shipped = wire.encode(upload)
            raw.append(sum(len(b) for b in wire.encode(upload, compress=False)))
            compressed.append(sum(len(b) for b in shipped))
            delta = live_y.apply(*plane_y.edge_stages(wire.decode(shipped).intermediate))
            replica.apply(delta)
        sizes[y] = {"raw_bytes": int(np.mean(raw)), "compressed_bytes": int(np.mean(compressed)),
                    "ratio": round(float(np.mean(compressed)) / max(float(np.mean(raw)), 1.0), 3)}

    latent_dim = vae.latent_dim if vae is not None else VAE_LATENT_DIM_PAPER
    features = {"vae_bytes_per_object": latent_dim * 4, "vae_latent_dim": latent_dim,
                "vae_measured": vae is not None,
                "orb_bytes_per_object": round(orb_bytes / max(n_objects, 1), 1), "objects": n_objects}
    features["orb_over_vae"] = round(features["orb_bytes_per_object"] / features["vae_bytes_per_object"], 2)
    result = {"frames": len(frames), "resolution": "741x540",
              "stages": {k: stats(v) for k, v in times.items() if v},
              "not_measured": [k for k, v in times.items() if not v], "bytes_per_frame": sizes, "features": features}

    print(f"data plane stages, {len(frames)} frames at 741x540 (ms)")
    for name, row in result["stages"].items():
        print(f"  {name:<24} median {row['median_ms']:8.3f}   p95 {row['p95_ms']:8.3f}")
    for name in result["not_measured"]:
        print(f"  {name:<24} not measured (no model shipped yet; pass --detector / --vae)")
    print("bytes shipped per frame by partition point (ORB features at y >= 3; LZ4 includes the header)")
    for y, row in sizes.items():
        print(f"  y={y}: raw {row['raw_bytes']:>9}   LZ4 {row['compressed_bytes']:>9}   ratio {row['ratio']:.3f}")
    print(f"feature bytes per object: VAE {features['vae_bytes_per_object']} ({latent_dim} float32"
          f"{'' if vae is not None else ', the paper size: no encoder shipped yet'}), "
          f"ORB {features['orb_bytes_per_object']} (mean over {n_objects} objects): ORB/VAE {features['orb_over_vae']}x")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
