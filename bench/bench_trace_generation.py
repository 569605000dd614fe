"""Benchmark: synthetic trace generation speed at the paper's 741x540, per render style, side by side.

Generates a real trace (SUMO + moderngl on EGL/llvmpipe + PNG writing) into a temporary folder for each
style and prints rendered frames per second (the render call alone: draw, read back, boxes and visible
fractions) against the 20 fps aim, the render call's CPU time per frame (all threads, llvmpipe's included:
what the wall-clock figure would be on an idle machine times the cores it keeps busy, so it stays
comparable on a shared machine) and overall frames per second (everything, including SUMO and writing). The
street style runs with each of its anti-aliasing modes (msaa4, the default, and none).

    .venv/bin/python bench/bench_trace_generation.py [--scenario intersection] [--vehicles 4] [--seconds 5]
        [--render-style flat|street|both]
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
    parser.add_argument("--render-style", default="both", choices=("flat", "street", "both"))
    parser.add_argument("--json", help="write the numbers as JSON")
    args = parser.parse_args()
    runs = {"flat": ("flat", "msaa4"), "street": ("street", "msaa4"), "street-no-aa": ("street", "none")}
    if args.render_style != "both":
        runs = {name: run for name, run in runs.items() if run[0] == args.render_style}
    styles = tuple(runs)
    results = {}
    for name, (style, antialiasing) in runs.items():
        config = GeneratorConfig(scenario=args.scenario, vehicles=args.vehicles, seconds=args.seconds, seed=1234,
                                 render_style=style, antialiasing=antialiasing)
        with tempfile.TemporaryDirectory() as tmp:
            stats = generate_trace(config, Path(tmp) / "bench", progress=False)
        results[name] = {
            "scenario": args.scenario, "resolution": f"{config.camera.width_px}x{config.camera.height_px}",
            "frames": stats.frames, "cpu_count": os.cpu_count(),
            "rendered_fps": round(stats.rendered_fps, 1), "overall_fps": round(stats.overall_fps, 1),
            "render_cpu_ms_per_frame": round(stats.render_cpu_ms_per_frame, 1),
            "target_rendered_fps": TARGET_RENDERED_FPS,
            "rendered_vs_target": round(stats.rendered_fps / TARGET_RENDERED_FPS, 2),
        }
    first = results[styles[0]]
    print(f"trace generation, {args.scenario}, {args.vehicles} vehicles, {first['frames']} frames at "
          f"{first['resolution']} on {os.cpu_count()} CPUs (load average {os.getloadavg()[0]:.1f})")
    print(f"  {'style':12s} {'rendered frames/s':>18s} {'x aim':>6s} {'render CPU ms/frame':>20s} "
          f"{'overall frames/s':>17s}")
    for style, r in results.items():
        print(f"  {style:12s} {r['rendered_fps']:18.1f} {r['rendered_vs_target']:6.2f} "
              f"{r['render_cpu_ms_per_frame']:20.1f} {r['overall_fps']:17.1f}")
    if args.json:
        Path(args.json).write_text(json.dumps(results if len(results) > 1 else first, indent=2) + "\n")


if __name__ == "__main__":
    main()
