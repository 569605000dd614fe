"""Benchmark: matching plus combination per frame (50 detections) against maps of 100, 1,000 and 10,000
objects, with the spatial index and by brute force, measured side by side in one run.

The map is spread at one object per 400 m^2 (a 2 km x 2 km city for 10,000 objects), a third of them
moving at up to 12 m/s; frames arrive every 2 ms (50 vehicles at 10 fps), each with 45 existing objects
seen again (0.1 m noise) and 5 new ones. The aim: at most 1 ms per frame at 10,000 objects.

    .venv/bin/python bench/bench_matching.py [--frames 200] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from livemap.config import MapConfig
from livemap.map import FrameObservations, LiveMap

DETECTIONS = 50
AIM_MS = 1.0


FRAME_INTERVAL_S = 0.002  # 50 vehicles at 10 fps: the edge applies a frame every 2 ms
SPACING_M = 20.0  # one object per 400 m^2


def build_world(n_objects: int, rng: np.random.Generator):
    """Objects on a jittered 20 m grid (a 2 km x 2 km city for 10,000), a third of them moving."""
    side = int(np.ceil(np.sqrt(n_objects)))
    cells = np.stack(np.meshgrid(np.arange(side), np.arange(side)), axis=-1).reshape(-1, 2)[:n_objects]
    start = np.c_[(cells + rng.uniform(0.25, 0.75, cells.shape)) * SPACING_M, np.ones(n_objects)]
    heading = rng.uniform(0, 2 * np.pi, n_objects)
    speed = np.where(rng.random(n_objects) < 1 / 3, rng.uniform(1.0, 12.0, n_objects), 0.0)
    velocity = np.c_[np.cos(heading) * speed, np.sin(heading) * speed, np.zeros(n_objects)]
    classes = rng.integers(0, 7, n_objects).astype(np.int32)
    return start, velocity, classes


def build_map(start, classes) -> LiveMap:
    live = LiveMap(MapConfig())
    for k in range(0, len(start), 200):
        sl = slice(k, k + 200)
        live.apply(FrameObservations(f"build:{k}", "builder", 0.0, classes[sl], start[sl].astype(np.float32),
                                     np.full(len(classes[sl]), 0.9, np.float32)))
    return live


def frames(world, n_frames: int, rng: np.random.Generator) -> list[FrameObservations]:
    start, velocity, classes = world
    out = []
    for f in range(n_frames):
        t_s = FRAME_INTERVAL_S * (f + 1)
        seen = rng.choice(len(start), DETECTIONS - 5, replace=False)
        pos = start[seen] + velocity[seen] * t_s + rng.normal(0, 0.1, (len(seen), 3)) * [1, 1, 0]
        new = np.c_[rng.uniform(0, 50, (5, 2)) - 500.0, np.ones(5)]
        out.append(FrameObservations(f"v:{f}", f"v{f % 50}", t_s,
                                     np.r_[classes[seen], rng.integers(0, 7, 5)].astype(np.int32),
                                     np.r_[pos, new].astype(np.float32), np.full(DETECTIONS, 0.8, np.float32)))
    return out


def time_frames(n_objects: int, n_frames: int, use_index: bool, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    world = build_world(n_objects, rng)
    live = build_map(world[0], world[2])
    work = frames(world, n_frames, rng)
    live.apply(work[0], use_index=use_index)  # warm up (builds the index)
    times = []
    for obs in work[1:]:
        t0 = time.perf_counter()
        live.apply(obs, use_index=use_index)
        times.append((time.perf_counter() - t0) * 1e3)
    return np.array(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--json")
    args = parser.parse_args()
    rows = []
    print(f"matching + combination, {DETECTIONS} detections per frame, {args.frames} frames (ms per frame)")
    print(f"{'map objects':>12} {'index p50':>10} {'index p95':>10} {'brute p50':>10} {'brute p95':>10} {'brute/index':>12}")
    for n in (100, 1000, 10000):
        indexed = time_frames(n, args.frames, True, seed=n)
        brute = time_frames(n, args.frames, False, seed=n)
        row = {"objects": n, "index_p50_ms": float(np.median(indexed)), "index_p95_ms": float(np.percentile(indexed, 95)),
               "brute_p50_ms": float(np.median(brute)), "brute_p95_ms": float(np.percentile(brute, 95))}
        row["brute_over_index"] = row["brute_p50_ms"] / row["index_p50_ms"]
        rows.append(row)
        print(f"{n:>12} {row['index_p50_ms']:>10.3f} {row['index_p95_ms']:>10.3f} {row['brute_p50_ms']:>10.3f} "
              f"{row['brute_p95_ms']:>10.3f} {row['brute_over_index']:>11.1f}x")
    at_10k = rows[-1]["index_p50_ms"]
    print(f"aim: <= {AIM_MS} ms at 10,000 objects; measured p50 {at_10k:.3f} ms "
          f"({'met' if at_10k <= AIM_MS else 'NOT met'})")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
