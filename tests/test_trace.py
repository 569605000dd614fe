import json

import cv2
import numpy as np
import pytest

from livemap.geometry import Intrinsics
from livemap.trace import (
    ObjectTruth,
    TraceError,
    TraceWriter,
    depth_m_to_mm,
    depth_mm_to_m,
    open_trace,
)

INTR = Intrinsics.from_horizontal_fov(64, 48, 60.0)


def make_trace(path, frames=3):
    rng = np.random.default_rng(0)
    objs = [ObjectTruth(1, "car", (10.0, 2.0, 0.75), (4.6, 1.8, 1.5), 0.3),
            ObjectTruth(2, "person", (12.0, -1.0, 0.9), (0.3, 0.5, 1.8), -1.0)]
    images = []
    with TraceWriter(path, {"scenario": "test", "fps": 10.0}) as writer:
        writer.add_vehicle("cav_0", INTR, object_id=7)
        for k in range(frames):
            writer.add_step(k, k / 10.0, objs)
            color = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
            depth = rng.uniform(0.3, 60.0, (48, 64)).astype(np.float32)
            depth[0, :5] = 0.0
            images.append((color, depth))
            writer.add_frame("cav_0", k, k / 10.0, color, depth, np.eye(4),
                             [{"id": 1, "bbox": [3, 4, 20, 30], "visible_fraction": 0.8, "pixels": 100}])
    return images


def test_round_trip(tmp_path):
    images = make_trace(tmp_path / "t")
    trace = open_trace(tmp_path / "t")
    assert trace.vehicles == ["cav_0"] and trace.vehicle_object_ids["cav_0"] == 7
    frames = list(trace.frames("cav_0"))
    assert len(frames) == 3
    for frame, (color, depth) in zip(frames, images):
        assert np.array_equal(frame.color, color)
        assert np.array_equal(depth_m_to_mm(frame.depth_m), depth_m_to_mm(depth))  # lossless at 1 mm
        assert frame.depth_m.dtype == np.float32 and frame.depth_m[0, 0] == 0.0
        assert frame.intrinsics == INTR and frame.cam_to_world.shape == (4, 4)
        by_id = {o.id: o for o in frame.objects}
        assert by_id[1].bbox == (3, 4, 20, 30) and by_id[1].visible_fraction == 0.8
        assert by_id[2].bbox is None and by_id[2].cls == "person"
    assert frames[1].frame_id == "cav_0:1" and frames[1].t_s == pytest.approx(0.1)


def test_depth_conversion_marks_out_of_range_invalid():
    mm = depth_m_to_mm(np.array([0.0, -1.0, np.nan, 0.0004, 1.2344, 65.535, 70.0]))
    assert mm.tolist() == [0, 0, 0, 0, 1234, 65535, 0]
    assert depth_mm_to_m(np.array([1500], np.uint16))[0] == pytest.approx(1.5)


def test_missing_and_corrupt_files_are_named(tmp_path):
    make_trace(tmp_path / "t")
    root = tmp_path / "t"
    color = root / "vehicles/cav_0/color/000001.png"
    color.write_bytes(b"not a png")
    with pytest.raises(TraceError, match=str(color)):
        list(open_trace(root).frames("cav_0"))
    depth = root / "vehicles/cav_0/depth/000002.png"
    depth.unlink()
    frames = open_trace(root).frames("cav_0", load_images=False)
    assert len(list(frames)) == 3  # metadata alone does not need the images
    cv2.imwrite(str(color), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(TraceError, match="colour image must be"):
        list(open_trace(root).frames("cav_0"))


def test_wrong_depth_type_is_named(tmp_path):
    make_trace(tmp_path / "t", frames=1)
    depth = tmp_path / "t/vehicles/cav_0/depth/000000.png"
    cv2.imwrite(str(depth), np.zeros((48, 64), np.uint8))
    with pytest.raises(TraceError, match=f"{depth}.*uint16"):
        list(open_trace(tmp_path / "t").frames("cav_0"))


def test_bad_metadata(tmp_path):
    with pytest.raises(TraceError, match="missing"):
        open_trace(tmp_path / "nothing")
    make_trace(tmp_path / "t", frames=1)
    meta = tmp_path / "t/trace.json"
    meta.write_text("{broken")
    with pytest.raises(TraceError, match="trace.json: not valid JSON"):
        open_trace(tmp_path / "t")
    meta.write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(TraceError, match="not a LiveMap trace"):
        open_trace(tmp_path / "t")


def test_corrupt_frame_line_is_named(tmp_path):
    make_trace(tmp_path / "t")
    frames_file = tmp_path / "t/vehicles/cav_0/frames.jsonl"
    lines = frames_file.read_text().splitlines()
    lines[1] = lines[1][:20]
    frames_file.write_text("\n".join(lines) + "\n")
    with pytest.raises(TraceError, match="frames.jsonl:2"):
        list(open_trace(tmp_path / "t").frames("cav_0", load_images=False))


def test_bad_ground_truth_is_named(tmp_path):
    make_trace(tmp_path / "t", frames=1)
    objects = tmp_path / "t/objects.jsonl"
    row = json.loads(objects.read_text())
    row["objects"][0]["cls"] = "spaceship"
    objects.write_text(json.dumps(row) + "\n")
    with pytest.raises(TraceError, match="objects.jsonl:1.*spaceship"):
        open_trace(tmp_path / "t").steps()


def test_failed_write_leaves_nothing(tmp_path):
    with pytest.raises(RuntimeError):
        with TraceWriter(tmp_path / "t", {}) as writer:
            writer.add_vehicle("cav_0", INTR)
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_existing_trace_is_not_replaced_without_overwrite(tmp_path):
    make_trace(tmp_path / "t", frames=1)
    with pytest.raises(FileExistsError, match="already exists"):
        TraceWriter(tmp_path / "t", {})
    make_trace_over = TraceWriter(tmp_path / "t", {"scenario": "new"}, overwrite=True)
    make_trace_over.close()
    assert open_trace(tmp_path / "t").meta["scenario"] == "new"
