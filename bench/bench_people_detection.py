"""Benchmark: how small a street-style person a detector finds, by box height and width over height.

Renders walking and standing street-style people (``tools.citygen.street_meshes``) at 8 to 42 m in the
intersection city, eight to a frame at spread bearings, random headings, gait phases, looks and lighting
(seeded: the same frames every run), runs the detector on each 741x540 frame and counts a person found when a
``person`` detection overlaps its true box at IoU >= 0.5. A COCO-trained YOLOv3-tiny misses people under about
35 px tall unless their box is wide (docs/design.md, the render styles).

    .venv/bin/python bench/bench_people_detection.py --detector .cache/coco/yolov3-tiny-coco10.onnx
        [--frames 12] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

from livemap.config import CameraConfig
from livemap.detection import ModelError, OnnxDetector
from livemap.geometry import Intrinsics, camera_pose
from tools.citygen.generate import _model_matrix
from tools.citygen.mobility import PERSON_TYPES
from tools.citygen.network import build_network
from tools.citygen.render import Lighting, Renderer, RenderItem
from tools.citygen.scene import build_city
from tools.citygen.street_meshes import GAIT_POSES, person_box, street_object_mesh

DISTANCES_M = (8.0, 14.0, 20.0, 26.0, 30.0, 34.0, 38.0, 42.0)
HEIGHT_BINS_PX = (0, 30, 35, 40, 50, 100, 10_000)
ASPECT_BINS = (0.0, 0.3, 0.36, 0.44, 10.0)
MIN_VISIBLE_FRACTION = 0.3


def _iou(a, b) -> float:
    """IoU of two inclusive pixel boxes (u0, v0, u1, v1)."""
    w = min(a[2], b[2]) - max(a[0], b[0]) + 1
    h = min(a[3], b[3]) - max(a[1], b[1]) + 1
    if w <= 0 or h <= 0:
        return 0.0
    area = lambda r: (r[2] - r[0] + 1) * (r[3] - r[1] + 1)  # noqa: E731
    return float(w * h / (area(a) + area(b) - w * h))


def _bins(values, edges) -> list[str]:
    return [f"{edges[i]}-{edges[i + 1]}" for i in np.clip(np.searchsorted(edges, values, side="right") - 1, 0,
                                                           len(edges) - 2)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--detector", required=True, help="detector .onnx (livemap metadata)")
    parser.add_argument("--frames", type=int, default=12, help="frames of eight people each (default 12)")
    parser.add_argument("--json", help="write the counts as JSON")
    args = parser.parse_args()
    if args.frames < 1:
        sys.exit("bench_people_detection: --frames must be at least 1")
    try:
        detector = OnnxDetector(args.detector)
    except (ModelError, OSError, ValueError) as exc:
        sys.exit(f"bench_people_detection: {exc}")
    cam = CameraConfig()
    intrinsics = Intrinsics.from_horizontal_fov(cam.width_px, cam.height_px, cam.hfov_deg)
    renderer = Renderer(intrinsics, style="street")
    with tempfile.TemporaryDirectory() as tmp:
        city = build_city(build_network("intersection", Path(tmp)), np.random.default_rng([7, 1]), style="street")
    scenery = renderer.upload(city.scenery)
    x0, y0, x1, y1 = city.bounds_m
    cx, cy = (x0 + x1) / 2.0 - 40.0, (y0 + y1) / 2.0 - 1.5  # on the approach road, looking at the junction
    rows = []  # (height px, width / height, found)
    for frame in range(args.frames):
        rng = np.random.default_rng([99, frame])
        bearings = np.linspace(-22.0, 22.0, len(DISTANCES_M))
        rng.shuffle(bearings)
        items = []
        for k, (distance, bearing) in enumerate(zip(DISTANCES_M, bearings)):
            size = person_box(PERSON_TYPES[k % len(PERSON_TYPES)][1:4])
            phase = None if rng.random() < 0.2 else float(rng.integers(GAIT_POSES)) / GAIT_POSES
            mesh = street_object_mesh("person", "", size, k + 1, np.random.default_rng([frame, 4, k + 1]), phase=phase)
            centre = (cx + distance, cy + distance * math.tan(math.radians(bearing)), size[2] / 2.0)
            items.append(RenderItem(k + 1, renderer.upload(mesh), _model_matrix(centre, rng.uniform(0, 2 * math.pi)),
                                    max(size)))
        result = renderer.render(camera_pose(np.array([cx, cy, cam.height_m]), 0.0, 0.0), scenery, items,
                                 Lighting.random(np.random.default_rng([frame, 2])), noise_seed=float(frame))
        found = detector.detect(result.color)
        people = [box for name, box in zip(found.class_names, found.boxes_px) if name == "person"]
        for obj in result.visible:
            if obj["visible_fraction"] < MIN_VISIBLE_FRACTION:
                continue
            u0, v0, u1, v1 = obj["bbox"]
            height = v1 - v0 + 1
            rows.append((height, (u1 - u0 + 1) / height, any(_iou(obj["bbox"], b) >= 0.5 for b in people)))
        for item in items:
            item.vao.release()
    heights, aspects, hits = (np.array(c) for c in zip(*rows))
    report = {"detector": args.detector, "frames": args.frames, "people": len(rows),
              "found_fraction": round(float(hits.mean()), 3), "by_height_px": {}, "by_aspect_under_35_px": {}}
    for label in dict.fromkeys(_bins(heights, HEIGHT_BINS_PX)):
        sel = np.array(_bins(heights, HEIGHT_BINS_PX)) == label
        report["by_height_px"][label] = [int(hits[sel].sum()), int(sel.sum())]
    small = heights < 35
    for label in dict.fromkeys(_bins(aspects[small], ASPECT_BINS)):
        sel = np.array(_bins(aspects[small], ASPECT_BINS)) == label
        report["by_aspect_under_35_px"][label] = [int(hits[small][sel].sum()), int(sel.sum())]
    print(f"people found by {Path(args.detector).name}: {int(hits.sum())} of {len(rows)} "
          f"({report['found_fraction']:.3f}), {args.frames} frames at {cam.width_px}x{cam.height_px}")
    for title, table in (("box height px", report["by_height_px"]),
                         ("width/height, under 35 px", report["by_aspect_under_35_px"])):
        print(f"  {title}: " + "  ".join(f"{k} {v[0]}/{v[1]}" for k, v in sorted(
            table.items(), key=lambda kv: float(kv[0].split("-")[0]))))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
