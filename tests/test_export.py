"""Tests of tools/export.py on a tiny synthetic trace with known boxes."""

from __future__ import annotations

import csv
import json
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from livemap.classes import CLASS_NAMES, CLASS_INDEX
from livemap.geometry import Intrinsics, camera_pose
from livemap.trace import ObjectTruth, TraceError, TraceWriter
from tools.cli import main as livemap_main
from tools.export import ExportError, export_crops, export_yolo

W_PX, H_PX = 64, 48
N_FRAMES = 5
VEHICLES = ("a", "b")
BACKGROUND_RGB = (50, 50, 50)
CAR_RGB = (255, 0, 0)
PERSON_RGB = (0, 255, 0)
CAMERA_M = {"a": (0.0, 0.0, 1.5), "b": (10.0, 5.0, 1.5)}

# World objects: id -> (class, centre, size)
WORLD = {
    1: ("car", (20.0, 0.0, 0.75), (4.0, 1.8, 1.5)),
    2: ("person", (15.0, 3.0, 0.9), (0.5, 0.5, 1.8)),
    3: ("truck", (30.0, -2.0, 1.5), (8.0, 2.5, 3.0)),
    4: ("stop sign", (12.0, 4.0, 2.0), (0.1, 0.8, 0.8)),
    5: ("bus", (40.0, 0.0, 1.5), (12.0, 2.5, 3.0)),  # never visible
}


def car_box(vehicle: str, index: int) -> list[int]:
    """The car moves one pixel right per frame; 20 x 20 px."""
    u0 = 10 + index + (5 if vehicle == "b" else 0)
    return [u0, 8, u0 + 19, 27]


PERSON_BOX = [40, 30, 45, 41]  # 6 x 12 px: kept by YOLO (>= 4 px), dropped for crops (< 8 px)
TRUCK_BOX = [50, 2, 60, 12]  # visible_fraction 0.2: below both thresholds
SIGN_BOX = [0, 0, 2, 2]  # 3 x 3 px: too small for both


def visible_list(vehicle: str, index: int) -> list[dict]:
    """What a camera sees; vehicle b's last frame sees nothing (a background image)."""
    if vehicle == "b" and index == N_FRAMES - 1:
        return []
    entries = [{"id": 1, "bbox": car_box(vehicle, index), "visible_fraction": 1.0, "pixels": 400}]
    if vehicle == "a":
        entries += [
            {"id": 2, "bbox": PERSON_BOX, "visible_fraction": 0.8, "pixels": 72},
            {"id": 3, "bbox": TRUCK_BOX, "visible_fraction": 0.2, "pixels": 20},
            {"id": 4, "bbox": SIGN_BOX, "visible_fraction": 1.0, "pixels": 9},
        ]
    return entries


def render(visible: list[dict]) -> np.ndarray:
    image = np.full((H_PX, W_PX, 3), BACKGROUND_RGB, np.uint8)
    colours = {1: CAR_RGB, 2: PERSON_RGB}
    for entry in visible:
        u0, v0, u1, v1 = entry["bbox"]
        image[v0:v1 + 1, u0:u1 + 1] = colours.get(entry["id"], (0, 0, 255))
    return image


@pytest.fixture(scope="module")
def trace_dir(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("trace") / "trace"
    intr = Intrinsics.from_horizontal_fov(W_PX, H_PX, 90.0)
    with TraceWriter(path, {"fps": 10.0}) as writer:
        for vehicle in VEHICLES:
            writer.add_vehicle(vehicle, intr)
        for step in range(N_FRAMES):
            t_s = step / 10.0
            writer.add_step(step, t_s, [ObjectTruth(i, cls, c, s, 0.0) for i, (cls, c, s) in WORLD.items()])
            for vehicle in VEHICLES:
                visible = visible_list(vehicle, step)
                writer.add_frame(vehicle, step, t_s, render(visible), np.full((H_PX, W_PX), 10.0, np.float32),
                                 camera_pose(CAMERA_M[vehicle], 0.0), visible)
    return path


@pytest.fixture(scope="module")
def yolo_dir(trace_dir, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("yolo") / "dataset"
    export_yolo(trace_dir, out, progress=False)
    return out


def read_labels(path: Path) -> list[list[float]]:
    return [[float(x) for x in line.split()] for line in path.read_text().splitlines()]


def test_yolo_labels_have_class_indices_and_normalised_boxes(yolo_dir):
    rows = read_labels(yolo_dir / "labels" / "train" / "a_000002.txt")
    by_class = {int(r[0]): r[1:] for r in rows}
    assert set(by_class) == {CLASS_INDEX["car"], CLASS_INDEX["person"]}  # truck and sign filtered out
    u0, v0, u1, v1 = car_box("a", 2)  # 12..31 x 8..27: centre 22 px, 18 px; size 20 x 20
    assert by_class[CLASS_INDEX["car"]] == pytest.approx(
        [(u0 + u1 + 1) / 2 / W_PX, (v0 + v1 + 1) / 2 / H_PX, 20 / W_PX, 20 / H_PX], abs=1e-6)
    assert by_class[CLASS_INDEX["person"]] == pytest.approx([43 / W_PX, 36 / H_PX, 6 / W_PX, 12 / H_PX], abs=1e-6)
    line = (yolo_dir / "labels" / "train" / "a_000002.txt").read_text().splitlines()[0]
    assert all(len(field.split(".")[1]) == 6 for field in line.split()[1:])


def test_yolo_time_split_and_background_images(yolo_dir, trace_dir):
    for split, indices in (("train", range(N_FRAMES - 1)), ("val", [N_FRAMES - 1])):
        expected = sorted(f"{v}_{i:06d}" for v in VEHICLES for i in indices)
        assert sorted(p.stem for p in (yolo_dir / "images" / split).glob("*.png")) == expected
        assert sorted(p.stem for p in (yolo_dir / "labels" / split).glob("*.txt")) == expected
    assert (yolo_dir / "labels" / "val" / "b_000004.txt").read_text() == ""  # background image
    copied = (yolo_dir / "images" / "val" / "a_000004.png").read_bytes()
    assert copied == (trace_dir / "vehicles" / "a" / "color" / "000004.png").read_bytes()


def test_yolo_val_fraction_and_filters(trace_dir, tmp_path):
    out = tmp_path / "ds"
    summary = export_yolo(trace_dir, out, val_fraction=0.4, min_visible_fraction=0.1, min_box_px=3,
                          progress=False)
    assert sorted(p.stem for p in (out / "images" / "val").glob("*.png")) == [
        "a_000003", "a_000004", "b_000003", "b_000004"]
    classes = {int(r[0]) for r in read_labels(out / "labels" / "train" / "a_000000.txt")}
    assert classes == {CLASS_INDEX[c] for c in ("car", "person", "truck", "stop sign")}
    assert summary["splits"]["train"]["objects_per_class"]["truck"] == 3
    assert summary["splits"]["val"]["images"] == 4


def test_yolo_data_yaml_and_summary(yolo_dir):
    data = yaml.safe_load((yolo_dir / "data.yaml").read_text())
    assert data == {"path": str(yolo_dir.resolve()), "train": "images/train", "val": "images/val",
                    "nc": 10, "names": list(CLASS_NAMES)}
    summary = json.loads((yolo_dir / "summary.json").read_text())
    train, val = summary["splits"]["train"], summary["splits"]["val"]
    assert (train["images"], val["images"]) == (8, 2)
    assert train["objects_per_class"]["car"] == 8 and train["objects_per_class"]["person"] == 4
    assert (val["objects"], val["background_images"]) == (2, 1)  # a_4: car + person; b_4: nothing


def test_crops_pixels_shape_and_csv(trace_dir, tmp_path):
    out = tmp_path / "crops"
    summary = export_crops(trace_dir, out, pad_fraction=0.0, progress=False)
    crop = cv2.cvtColor(cv2.imread(str(out / "crops" / "1" / "a_000002.png")), cv2.COLOR_BGR2RGB)
    assert crop.shape == (20, 20, 3) and np.all(crop == CAR_RGB)
    assert not (out / "crops" / "2").exists()  # the 6 px wide person is below min_box_px=8
    with open(out / "crops.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 9  # the car in 5 frames of a and 4 of b
    row = next(r for r in rows if r["file"] == "crops/1/b_000001.png")
    assert (row["object_id"], row["cls"], row["vehicle_id"], row["frame_index"]) == ("1", "car", "b", "1")
    assert [float(row[k]) for k in ("t_s", "u0", "v0", "u1", "v1", "visible_fraction")] == [
        0.1, *car_box("b", 1), 1.0]
    expected_m = np.linalg.norm(np.subtract(WORLD[1][1], CAMERA_M["b"]))
    assert float(row["distance_m"]) == pytest.approx(expected_m, abs=1e-3)
    assert summary["crops"] == 9 and summary["crops_per_class"]["car"] == 9
    assert summary["objects"] == 1 and summary["objects_seen_by_several_vehicles"] == 1
    assert json.loads((out / "summary.json").read_text()) == summary


def test_crops_padding_clipping_and_resize(trace_dir, tmp_path):
    out = tmp_path / "crops"
    export_crops(trace_dir, out, pad_fraction=0.1, min_visible_fraction=0.1, min_box_px=3, resize_px=16,
                 progress=False)
    assert cv2.imread(str(out / "crops" / "1" / "a_000000.png")).shape == (16, 16, 3)
    out2 = tmp_path / "padded"
    export_crops(trace_dir, out2, pad_fraction=0.1, min_visible_fraction=0.1, min_box_px=3, progress=False)
    crop = cv2.cvtColor(cv2.imread(str(out2 / "crops" / "1" / "a_000000.png")), cv2.COLOR_BGR2RGB)
    assert crop.shape == (24, 24, 3)  # 2 px of padding on each side
    assert np.all(crop[2:-2, 2:-2] == CAR_RGB) and np.all(crop[0] == BACKGROUND_RGB)
    sign = cv2.imread(str(out2 / "crops" / "4" / "a_000000.png"))
    assert sign.shape == (3, 3, 3)  # round(0.3) = 0 px padding; clipped at the image corner anyway


def test_existing_output_refused_unless_overwrite(trace_dir, tmp_path):
    out = tmp_path / "ds"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    with pytest.raises(FileExistsError, match="already exists"):
        export_yolo(trace_dir, out, progress=False)
    with pytest.raises(FileExistsError, match="already exists"):
        export_crops(trace_dir, out, progress=False)
    assert (out / "keep.txt").exists()
    export_yolo(trace_dir, out, overwrite=True, progress=False)
    assert (out / "data.yaml").exists() and not (out / "keep.txt").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_output_inside_trace_refused(trace_dir):
    with pytest.raises(ExportError, match="outside the trace"):
        export_yolo(trace_dir, trace_dir, overwrite=True, progress=False)
    with pytest.raises(ExportError, match="outside the trace"):
        export_crops(trace_dir, trace_dir.parent, overwrite=True, progress=False)
    assert (trace_dir / "trace.json").exists()


@pytest.mark.parametrize("command, extra", [("export-yolo", []), ("export-crops", []),
                                            ("export-crops", ["--resize", "0"])])
def test_cli_refusal_is_one_line_and_exit_2(trace_dir, capsys, command, extra):
    inside = trace_dir / "x" if not extra else trace_dir.parent / "crops-out"
    assert livemap_main(["trace", command, str(trace_dir), str(inside), "--no-progress", *extra]) == 2
    err = capsys.readouterr().err
    expected = (f"livemap: error: {inside}: the output folder must be outside the trace folder {trace_dir}\n"
                if not extra else "livemap: error: resize_px must be a positive size or None, got 0\n")
    assert err == expected
    assert not inside.exists()


def test_missing_trace_raises_trace_error(tmp_path):
    with pytest.raises(TraceError, match="missing"):
        export_yolo(tmp_path / "nope", tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("export", [export_yolo, export_crops])
def test_corrupt_color_png_raises_and_leaves_nothing(trace_dir, tmp_path, export):
    broken = tmp_path / "trace"
    shutil.copytree(trace_dir, broken)
    bad = broken / "vehicles" / "b" / "color" / "000002.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    out = tmp_path / "out"
    with pytest.raises(TraceError, match=re.escape(str(bad))):
        export(broken, out, progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["trace"]
