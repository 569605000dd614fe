"""Benchmark: the shipped pruned detector against the unpruned YOLOv3-tiny, onnxruntime on this CPU, batch 1,
measured side by side in one run (interleaved rounds, so machine noise falls on both alike).

The unpruned model is the same architecture at darknet's full widths with the shipped model's classes and
input size, exported by the same ``models.export`` code. By default its weights are a fresh initialisation:
a dense network's CPU latency does not depend on its weight values, and the trained unpruned model (35 MB)
is not shipped. ``--unpruned PATH`` times a trained one instead (``python -m models.slim`` leaves one in its
output when asked, or export ``.cache/runs/base/best.pt``). With ``--int8`` the quantised file is timed too.
The aim: the pruned model at most 0.3 of the unpruned latency.

    .venv/bin/python bench/bench_detector.py [--model models/detector.onnx] [--int8 models/detector_int8.onnx]
        [--rounds 5 --runs 20 --threads N --json PATH]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path


from livemap.detection import OnnxDetector
from models.profile import onnx_session, session_latency_ms, summarise_ms

ROOT = Path(__file__).resolve().parents[1]
AIM_RATIO = 0.3


def export_unpruned(meta, out: Path) -> Path:
    from models.export import export_detector
    from models.yolo import YoloV3Tiny

    model = YoloV3Tiny(len(meta.classes), None, tuple(tuple(map(tuple, head)) for head in meta.anchors_px))
    return export_detector(model, out, meta.classes, meta.input_size_wh, version="bench-unpruned",
                           training_data_hash="untrained (latency only)")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=ROOT / "models" / "detector.onnx")
    parser.add_argument("--unpruned", type=Path, default=None)
    parser.add_argument("--int8", type=Path, default=None)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--runs", type=int, default=20, help="timed runs per model per round")
    parser.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads (default: all)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    if not args.model.is_file():
        parser.error(f"--model {args.model}: file does not exist (see models/MODEL_CARD.md to build it)")
    meta = OnnxDetector(args.model, providers=("CPUExecutionProvider",)).meta

    with tempfile.TemporaryDirectory() as tmp:
        unpruned = args.unpruned or export_unpruned(meta, Path(tmp) / "unpruned.onnx")
        files = {"unpruned": unpruned, "pruned": args.model}
        if args.int8 is not None:
            files["pruned_int8"] = args.int8
        sessions = {name: onnx_session(path, args.threads) for name, path in files.items()}
        times: dict[str, list[float]] = {name: [] for name in sessions}
        for _ in range(args.rounds):
            for name, session in sessions.items():
                times[name] += session_latency_ms(session, args.runs, warmup=3)
        file_bytes = {name: Path(path).stat().st_size for name, path in files.items()}
    result = {"input_size": list(meta.input_size_wh), "threads": args.threads, "rounds": args.rounds,
              "runs_per_round": args.runs, "unpruned_weights": "trained" if args.unpruned else "fresh init",
              "models": {name: {"file": str(files[name]), "file_bytes": file_bytes[name]}
                         | summarise_ms(t) for name, t in times.items()}}
    base = result["models"]["unpruned"]["latency_ms_p50"]
    for name, row in result["models"].items():
        row["ratio_to_unpruned"] = row["latency_ms_p50"] / base
    w, h = meta.input_size_wh
    print(f"detector latency, onnxruntime CPU, batch 1, {w}x{h}, {args.rounds} x {args.runs} runs each")
    for name, row in result["models"].items():
        print(f"  {name:<12} p50 {row['latency_ms_p50']:7.2f} ms  p90 {row['latency_ms_p90']:7.2f} ms  "
              f"{row['file_bytes'] / 1e6:6.2f} MB  ratio {row['ratio_to_unpruned']:.3f}")
    ratio = result["models"]["pruned"]["ratio_to_unpruned"]
    print(f"pruned / unpruned = {ratio:.3f} (aim <= {AIM_RATIO}: {'met' if ratio <= AIM_RATIO else 'NOT met'})")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
