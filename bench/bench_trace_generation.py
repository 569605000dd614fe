"""Benchmark: synthetic trace generation speed at the paper's 741x540.

Generates a real trace (SUMO + moderngl on EGL/llvmpipe + PNG writing) into a temporary folder and
prints rendered frames per second (the render call alone: draw, read back, boxes and visible fractions)
and overall frames per second (everything, including SUMO and writing the trace), against the 20 fps aim.

    .venv/bin/python bench/bench_trace_generation.py [--scenario intersection] [--vehicles 4] [--seconds 5]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

from livemap.config import GeneratorConfig
from tools.citygen.generate import generate_trace

TARGET_RENDERED_FPS = 20.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="intersection", choices=("intersection", "highway", "grid"))
    parser.add_argument("--vehicles", type=int, default=4)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--json", help="write the numbers as JSON")
    args = parser.parse_args()
    config = GeneratorConfig(scenario=args.scenario, vehicles=args.vehicles, seconds=args.seconds, seed=1234)
    with tempfile.TemporaryDirectory() as tmp:
        stats = generate_trace(config, Path(tmp) / "bench", progress=False)
    result = {
        "scenario": args.scenario, "resolution": f"{config.camera.width_px}x{config.camera.height_px}",
        "frames": stats.frames, "cpu_count": os.cpu_count(),
        "rendered_fps": round(stats.rendered_fps, 1), "overall_fps": round(stats.overall_fps, 1),
        "target_rendered_fps": TARGET_RENDERED_FPS,
        "rendered_vs_target": round(stats.rendered_fps / TARGET_RENDERED_FPS, 2),
    }
    print(f"trace generation, {result['scenario']}, {args.vehicles} vehicles, {stats.frames} frames at "
          f"{result['resolution']} on {os.cpu_count()} CPUs")
    print(f"  rendered frames/s : {result['rendered_fps']:7.1f}  ({result['rendered_vs_target']:.2f}x the "
          f"{TARGET_RENDERED_FPS:g} fps aim)")
    print(f"  overall frames/s  : {result['overall_fps']:7.1f}  (SUMO + render + PNG writing)")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
