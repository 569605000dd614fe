"""The detection stage: ONNX decoding on planted predictions, model refusal, provider fallback, the oracle."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from livemap.classes import CLASS_INDEX, CLASS_NAMES
from livemap.detection import Detections, OnnxDetector, OracleDetector, frame_rng, letterbox
from livemap.onnx_model import ModelError, ModelNotFoundError
from livemap.geometry import Intrinsics
from livemap.trace import Frame, ObjectTruth
from tests.onnx_fixtures import DROP, TINY_ANCHORS, Plant, detector_model, head_maps, write_model

W_IMG, H_IMG = 741, 540  # a non-square camera image, letterboxed into 416 x 416
META_KEYS = ["livemap.kind", "livemap.classes", "livemap.input_size", "livemap.normalisation", "livemap.anchors",
             "livemap.strides", "livemap.version"]


def _model_file(tmp_path: Path, name: str = "det.onnx", **kwargs) -> Path:
    return write_model(tmp_path / name, detector_model(**kwargs))


def _detector(tmp_path: Path, **kwargs) -> OnnxDetector:
    return OnnxDetector(_model_file(tmp_path, **kwargs), providers=("CPUExecutionProvider",))


def _expected_image_box(cx: float, cy: float, w: float, h: float) -> np.ndarray:
    """Inverse letterbox of an input-pixel box (edge coordinates) into inclusive image pixels, worked by hand."""
    ratio = min(416 / W_IMG, 416 / H_IMG)
    new_w, new_h = round(W_IMG * ratio), round(H_IMG * ratio)  # 416 x 303
    pad_x, pad_y = (416 - new_w) // 2, (416 - new_h) // 2  # 0, 56
    sx, sy = new_w / W_IMG, new_h / H_IMG
    e = np.array([(cx - w / 2 - pad_x) / sx, (cy - h / 2 - pad_y) / sy, (cx + w / 2 - pad_x) / sx,
                  (cy + h / 2 - pad_y) / sy])
    e[[0, 2]] = e[[0, 2]].clip(0, W_IMG)
    e[[1, 3]] = e[[1, 3]].clip(0, H_IMG)
    return e - np.array([0, 0, 1, 1])


def _image(value=(0, 0, 0)) -> np.ndarray:
    return np.full((H_IMG, W_IMG, 3), value, np.uint8)


# ---------------------------------------------------------------------------------------------- decoding


def test_planted_detections_decode_at_place_and_class_after_letterbox(tmp_path):
    plants = [Plant(head=0, anchor=1, cx_px=200.5, cy_px=150.3, w_px=120, h_px=90, cls=CLASS_INDEX["car"]),
              Plant(head=1, anchor=0, cx_px=330.7, cy_px=260.2, w_px=14, h_px=30, cls=CLASS_INDEX["person"],
                    obj_logit=2.0)]
    det = _detector(tmp_path, plants=plants)
    dets = det.detect(_image())
    assert len(dets) == 2
    assert dets.class_names == ["car", "person"]  # sorted by confidence
    assert dets.confidences[1] == pytest.approx(1 / (1 + np.exp(-2.0)) / (1 + np.exp(-8.0)), rel=1e-4)
    for i, p in enumerate(plants):
        np.testing.assert_allclose(dets.boxes_px[i], _expected_image_box(p.cx_px, p.cy_px, p.w_px, p.h_px), atol=1.0)
    assert (dets.truth_ids == -1).all()
    assert set(det.last_timings_ms) == {"preprocess_ms", "inference_ms", "postprocess_ms"}
    assert all(v >= 0 for v in det.last_timings_ms.values())
    assert det.counters["frames"] == 1 and det.counters["detections"] == 2


def test_box_in_padding_is_dropped_and_boxes_are_clipped(tmp_path):
    plants = [Plant(0, 0, 100.0, 20.0, 60, 20, 0),  # wholly in the top grey band (rows 0..55)
              Plant(0, 2, 400.0, 200.0, 100, 100, 1)]  # sticks out on the right
    dets = _detector(tmp_path, plants=plants).detect(_image())
    assert dets.class_names == ["bicycle"]
    assert dets.boxes_px[0, 2] == pytest.approx(W_IMG - 1)


def test_model_class_subset_maps_onto_livemap_classes(tmp_path):
    plants = [Plant(0, 0, 100, 200, 80, 80, cls=0), Plant(0, 0, 300, 200, 80, 80, cls=1, obj_logit=6.0)]
    dets = _detector(tmp_path, classes=["truck", "person"], plants=plants).detect(_image())
    assert list(dets.class_ids) == [CLASS_INDEX["truck"], CLASS_INDEX["person"]]


def test_nms_removes_same_class_duplicates_and_keeps_other_classes(tmp_path):
    car, bus = CLASS_INDEX["car"], CLASS_INDEX["bus"]
    plants = [Plant(0, 1, 200, 200, 120, 120, car, obj_logit=8.0),
              Plant(0, 1, 233, 200, 120, 120, car, obj_logit=5.0),  # next cell, IoU ~0.6: a duplicate
              Plant(1, 2, 205, 205, 110, 110, car, obj_logit=4.0),  # the other head's duplicate
              Plant(0, 2, 200, 200, 118, 118, bus, obj_logit=6.0),  # overlaps, other class: kept
              Plant(0, 1, 330, 330, 60, 60, car, obj_logit=3.0)]  # same class, apart: kept
    dets = _detector(tmp_path, plants=plants).detect(_image())
    assert dets.class_names == ["car", "bus", "car"]
    assert dets.confidences[0] == pytest.approx(1 / (1 + np.exp(-8.0)) / (1 + np.exp(-8.0)), rel=1e-4)


def test_nms_class_groups_suppress_across_confusable_classes_only(tmp_path):
    car, bus, person = CLASS_INDEX["car"], CLASS_INDEX["bus"], CLASS_INDEX["person"]
    plants = [Plant(0, 1, 200, 200, 120, 120, car, obj_logit=8.0),
              Plant(0, 2, 200, 200, 118, 118, bus, obj_logit=6.0),  # the same object read as a bus
              Plant(0, 0, 205, 205, 110, 110, person, obj_logit=5.0)]  # overlaps, another group: kept
    path = _model_file(tmp_path, plants=plants)
    grouped = OnnxDetector(path, providers=("CPUExecutionProvider",), nms_class_groups=[["car", "truck", "bus"]])
    assert grouped.detect(_image()).class_names == ["car", "person"]
    assert grouped.describe()["nms_class_groups"] == [["car", "truck", "bus"]]
    per_class = OnnxDetector(path, providers=("CPUExecutionProvider",))
    assert per_class.detect(_image()).class_names == ["car", "bus", "person"]
    with pytest.raises(ValueError, match="'lorry'"):
        OnnxDetector(path, providers=("CPUExecutionProvider",), nms_class_groups=[["car", "lorry"]])


def test_confidence_threshold_and_max_detections(tmp_path):
    plants = [Plant(0, 0, 50 + 64 * i, 200, 40, 40, 2, obj_logit=6.0) for i in range(5)]
    plants.append(Plant(0, 0, 200, 330, 40, 40, 2, obj_logit=-2.0))  # sigmoid(-2) ~ 0.12 < 0.25
    path = _model_file(tmp_path, plants=plants)
    assert len(OnnxDetector(path, providers=("CPUExecutionProvider",)).detect(_image())) == 5
    assert len(OnnxDetector(path, providers=("CPUExecutionProvider",), conf_threshold=0.1).detect(_image())) == 6
    assert len(OnnxDetector(path, providers=("CPUExecutionProvider",), max_detections=3).detect(_image())) == 3


def test_input_is_rgb_and_normalised_as_the_metadata_says(tmp_path):
    """Objectness and class 0 follow the normalised red channel only: red fires, blue and grey padding do not."""
    norm = {"scale": 1 / 255, "mean": [0.5, 0.5, 0.5], "std": [0.25, 0.25, 0.25]}  # red 255 -> +2, 0 -> -2
    weights = []
    for head in TINY_ANCHORS:
        w = np.zeros((len(head) * 15, 3), np.float32)
        w[4::15, 0] = 10.0  # objectness: -12 + 10 * 2 = +8 on full red
        w[5::15, 0] = 10.0  # class 0
        weights.append(w)
    det = _detector(tmp_path, normalisation=norm, conv_weights=weights)
    assert len(det.detect(_image((255, 0, 0)))) > 0
    assert len(det.detect(_image((0, 0, 255)))) == 0
    x, lb = det.preprocess(_image((255, 0, 0)))
    assert x.shape == (1, 3, 416, 416) and x.dtype == np.float32
    assert x[0, 0, 0, 0] == pytest.approx((114 / 255 - 0.5) / 0.25, abs=1e-5)  # grey padding row
    assert x[0, 0, 208, 208] == pytest.approx(2.0) and x[0, 2, 208, 208] == pytest.approx(-2.0)
    assert (lb.pad_left_px, lb.pad_top_px) == (0, 56)


def test_letterbox_keeps_aspect_and_centres_on_grey():
    img = np.full((50, 100, 3), 200, np.uint8)
    out, lb = letterbox(img, (64, 64))
    assert out.shape == (64, 64, 3)
    assert (lb.pad_left_px, lb.pad_top_px) == (0, 16) and lb.scale_x == pytest.approx(0.64)
    assert (out[:16] == 114).all() and (out[48:] == 114).all() and (out[16:48] == 200).all()


def test_nonfinite_predictions_are_dropped_and_counted(tmp_path):
    classes, size, strides = CLASS_NAMES, (416, 416), (32, 16)
    good = Plant(0, 0, 100, 100, 80, 80, 3)
    maps = head_maps(classes, size, strides, TINY_ANCHORS, [good, Plant(0, 1, 300, 300, 80, 80, 4)])
    maps[0][0, 15 + 0, 9, 9] = np.nan  # anchor 1's tx at the second plant: a whole prediction lost
    maps[1][0, 4, 0, 0] = np.inf
    maps[1][0, 2, 5, 5] = -np.inf
    maps[1][0, 15 + 2, 7, 7], maps[1][0, 15 + 4, 7, 7] = 1e4, 8.0  # exp(tw) overflows on a confident one
    det = _detector(tmp_path, maps=maps)
    dets = det.detect(_image())
    assert dets.class_names == ["motorcycle"]
    assert det.counters["nonfinite_predictions"] == 4


@pytest.mark.parametrize("image", [
    np.zeros((540, 741, 3), np.float32), np.zeros((540, 741), np.uint8), np.zeros((540, 741, 4), np.uint8),
    np.zeros((0, 741, 3), np.uint8), [[0, 0, 0]], None])
def test_bad_images_raise_a_clear_value_error(tmp_path, image):
    det = _detector(tmp_path)
    with pytest.raises(ValueError, match="colour image must be"):
        det.detect(image)
    assert det.counters["bad_images"] == 1


def test_non_contiguous_image_and_detect_frame(tmp_path):
    det = _detector(tmp_path, plants=[Plant(0, 1, 200, 200, 100, 100, 2)])
    big = np.zeros((H_IMG, W_IMG * 2, 3), np.uint8)
    assert len(det.detect(big[:, ::2])) == 1
    frame = Frame("v0", 0, 0.0, _image(), np.zeros((H_IMG, W_IMG), np.float32),
                  Intrinsics(500, 500, 370, 270, W_IMG, H_IMG), np.eye(4))
    assert len(det.detect_frame(frame)) == 1


def test_describe_reports_metadata_and_providers(tmp_path):
    info = _detector(tmp_path, classes=["car", "bus"]).describe()
    assert info["providers"] == ["CPUExecutionProvider"]
    assert info["metadata"]["classes"] == ["car", "bus"] and info["metadata"]["strides"] == [32, 16]
    assert info["metadata"]["input_size"] == [416, 416] and info["metadata"]["version"] == "test-1"
    assert set(info["metadata_props"]) == set(META_KEYS)


# ---------------------------------------------------------------------------------------------- refusal


@pytest.mark.parametrize("key", META_KEYS)
def test_missing_metadata_key_is_refused_by_name(tmp_path, key):
    path = _model_file(tmp_path, metadata_overrides={key: DROP})
    with pytest.raises(ModelError, match=key) as err:
        OnnxDetector(path, providers=("CPUExecutionProvider",))
    assert str(path) in str(err.value)


@pytest.mark.parametrize("key, value", [
    ("livemap.kind", "classifier"),
    ("livemap.classes", ["car", "boat"]),
    ("livemap.classes", "car, bus"),  # not JSON
    ("livemap.classes", []),
    ("livemap.input_size", [416]),
    ("livemap.input_size", [400, 416]),  # not divisible by 32
    ("livemap.normalisation", {"scale": 1 / 255, "mean": [0, 0, 0]}),
    ("livemap.normalisation", {"scale": 1 / 255, "mean": [0, 0, 0], "std": [1, 0, 1]}),
    ("livemap.anchors", [[[10, 14], [23, 27], [37, 58]]]),  # one head for two strides
    ("livemap.anchors", [[[10, -1]], [[1, 1]]]),
    ("livemap.strides", [32, 0]),
    ("livemap.version", " "),
])
def test_bad_metadata_value_is_refused_by_name(tmp_path, key, value):
    path = _model_file(tmp_path, metadata_overrides={key: value})
    with pytest.raises(ModelError, match=key):
        OnnxDetector(path, providers=("CPUExecutionProvider",))


def test_input_shape_must_match_input_size(tmp_path):
    path = _model_file(tmp_path, graph_input_wh=(320, 320))
    with pytest.raises(ModelError, match="livemap.input_size"):
        OnnxDetector(path, providers=("CPUExecutionProvider",))


def test_outputs_must_match_the_heads(tmp_path):
    with pytest.raises(ModelError, match="output 'head0'.*needs \\(1, 45, 13, 13\\)"):
        OnnxDetector(_model_file(tmp_path, "a.onnx", extra_channels=1), providers=("CPUExecutionProvider",))
    with pytest.raises(ModelError, match="1 outputs for 2 heads"):
        OnnxDetector(_model_file(tmp_path, "b.onnx", n_outputs=1), providers=("CPUExecutionProvider",))
    with pytest.raises(ModelError, match="output 'head0'"):  # classes say 2, the graph has 10
        OnnxDetector(_model_file(tmp_path, "c.onnx", metadata_overrides={"livemap.classes": ["car", "bus"]}),
                     providers=("CPUExecutionProvider",))


def test_missing_file_and_non_onnx_files(tmp_path):
    with pytest.raises(ModelNotFoundError, match="does not exist") as err:
        OnnxDetector(tmp_path / "nope.onnx")
    assert isinstance(err.value, FileNotFoundError) and isinstance(err.value, ModelError)
    with pytest.raises(ModelError, match="not a model file"):
        OnnxDetector(tmp_path)
    for name, data in (("text.onnx", b"this is not a model\n"), ("empty.onnx", b""),
                       ("noise.onnx", np.random.default_rng(0).bytes(4096))):
        (tmp_path / name).write_bytes(data)
        with pytest.raises(ModelError, match=name):
            OnnxDetector(tmp_path / name, providers=("CPUExecutionProvider",))


# ---------------------------------------------------------------------------------------------- providers


def test_provider_fallback_logs_one_line_and_uses_the_cpu(tmp_path, caplog):
    path = _model_file(tmp_path)
    with caplog.at_level(logging.INFO, logger="livemap.detection"):
        det = OnnxDetector(path, providers=("NoSuchExecutionProvider", "CPUExecutionProvider"))
    records = [r for r in caplog.records if r.name == "livemap.detection"]
    assert len(records) == 1 and records[0].levelno == logging.WARNING
    assert "NoSuchExecutionProvider" in records[0].getMessage() and "CPUExecutionProvider" in records[0].getMessage()
    assert det.providers == ("CPUExecutionProvider",)

    caplog.clear()
    with caplog.at_level(logging.INFO, logger="livemap.detection"):
        det = OnnxDetector(path, providers=("NoSuchExecutionProvider",))  # the CPU is the last resort anyway
    records = [r for r in caplog.records if r.name == "livemap.detection"]
    assert len(records) == 1 and det.providers == ("CPUExecutionProvider",)

    caplog.clear()
    with caplog.at_level(logging.INFO, logger="livemap.detection"):
        OnnxDetector(path, providers=("CPUExecutionProvider",))
    records = [r for r in caplog.records if r.name == "livemap.detection"]
    assert len(records) == 1 and records[0].levelno == logging.INFO


def test_default_providers_always_include_the_cpu(tmp_path, caplog):
    with caplog.at_level(logging.INFO, logger="livemap.detection"):
        det = OnnxDetector(_model_file(tmp_path))
    assert "CPUExecutionProvider" in det.providers
    records = [r for r in caplog.records if r.name == "livemap.detection"]
    # the default preference falls back quietly: a CPU-only machine lacking the GPU providers is no fault
    assert len(records) == 1 and records[0].levelno == logging.INFO


# ---------------------------------------------------------------------------------------------- Detections


def test_detections_container():
    empty = Detections.empty()
    assert len(empty) == 0 and empty.boxes_px.shape == (0, 4) and empty.truth_ids.dtype == np.int64
    d = Detections([[1, 2, 3, 4]], [2], [0.5])
    assert d.boxes_px.dtype == np.float32 and d.class_ids.dtype == np.int32 and list(d.truth_ids) == [-1]
    with pytest.raises(ValueError):
        d.boxes_px[0, 0] = 7  # read-only
    with pytest.raises(ValueError, match="class_ids"):
        Detections([[1, 2, 3, 4]], [2, 3], [0.5])
    with pytest.raises(ValueError, match="CLASS_NAMES"):
        Detections([[1, 2, 3, 4]], [10], [0.5])
    with pytest.raises(ValueError, match="boxes_px"):
        Detections([[1, 2, 3]], [2], [0.5])


# ---------------------------------------------------------------------------------------------- oracle


INTR = Intrinsics(fx=500.0, fy=500.0, cx=319.5, cy=239.5, width=640, height=480)


def _frame(objects, vehicle_id: str = "veh0", index: int = 3, with_images: bool = False) -> Frame:
    cam = np.eye(4)
    cam[:3, 3] = [100.0, 200.0, 1.5]
    color = np.zeros((480, 640, 3), np.uint8) if with_images else np.zeros((0, 0, 3), np.uint8)
    depth = np.zeros((480, 640), np.float32) if with_images else np.zeros((0, 0), np.float32)
    return Frame(vehicle_id, index, 0.6, color, depth, INTR, cam, tuple(objects))


def _obj(obj_id: int, cls: str = "car", offset_m: float = 10.0, bbox=(100, 100, 200, 180), visible: float = 0.9):
    return ObjectTruth(obj_id, cls, (100.0 + offset_m, 200.0, 1.0), (4.5, 1.8, 1.5), 0.0, bbox, visible)


SCENE = [
    _obj(1, "car"),
    _obj(2, "person", bbox=(300, 200, 320, 260), visible=0.31),
    _obj(3, "truck", bbox=None, visible=0.0),  # not seen by this camera
    _obj(4, "bus", visible=0.29),  # too occluded
    _obj(5, "bicycle", bbox=(400, 100, 404, 180)),  # 5 px wide
    _obj(6, "stop sign", offset_m=50.5),  # too far
    _obj(7, "traffic light", bbox=(0, 0, 639, 479), visible=1.0, offset_m=49.0),
]


def test_oracle_filters_and_labels_from_ground_truth():
    dets = OracleDetector().detect_frame(_frame(SCENE))
    assert list(dets.truth_ids) == [7, 1, 2]  # by confidence
    assert dets.class_names == ["traffic light", "car", "person"]
    np.testing.assert_allclose(dets.confidences, [1.0, 0.9, 0.31], rtol=1e-6)
    np.testing.assert_array_equal(dets.boxes_px, [[0, 0, 639, 479], [100, 100, 200, 180], [300, 200, 320, 260]])


def test_oracle_confidence_floor_and_settings():
    dets = OracleDetector(min_visible_fraction=0.0).detect_frame(_frame([_obj(1, visible=0.01)]))
    assert dets.confidences[0] == pytest.approx(0.05)
    assert len(OracleDetector(min_box_px=5).detect_frame(_frame(SCENE))) == 4
    assert len(OracleDetector(max_range_m=float("inf")).detect_frame(_frame(SCENE))) == 4
    with pytest.raises(ValueError, match="miss_rate"):
        OracleDetector(miss_rate=1.5)
    with pytest.raises(ValueError, match="box_noise_px"):
        OracleDetector(box_noise_px=-1)


def test_oracle_is_seeded_by_frame_identity():
    objects = [_obj(i, bbox=(10 * i, 20, 10 * i + 40, 80)) for i in range(1, 30)]
    noisy = dict(box_noise_px=3.0, miss_rate=0.3, false_positive_rate=2.0, seed=5)
    a = OracleDetector(**noisy).detect_frame(_frame(objects))
    b = OracleDetector(**noisy).detect_frame(_frame(objects, with_images=True))  # images play no part
    for name in ("boxes_px", "class_ids", "confidences", "truth_ids"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    for other in (_frame(objects, index=4), _frame(objects, vehicle_id="veh1")):
        c = OracleDetector(**noisy).detect_frame(other)
        assert len(c) != len(a) or not np.array_equal(c.boxes_px, a.boxes_px)
    d = OracleDetector(**{**noisy, "seed": 6}).detect_frame(_frame(objects))
    assert len(d) != len(a) or not np.array_equal(d.boxes_px, a.boxes_px)


def test_oracle_seed_is_stable_across_processes():
    """No ``hash()``: another interpreter with another hash seed draws the same numbers."""
    here = frame_rng(5, "veh0", 3).random(3)
    code = "from livemap.detection import frame_rng; print(repr(frame_rng(5, 'veh0', 3).random(3).tolist()))"
    env = {**os.environ, "PYTHONHASHSEED": "12345", "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    assert eval(out) == here.tolist()


def test_oracle_noise_misses_and_false_positives_stay_in_the_image():
    objects = [_obj(1, bbox=(0, 0, 30, 30)), _obj(2, bbox=(600, 440, 639, 479)), _obj(3, bbox=(300, 0, 340, 479))]
    oracle = OracleDetector(box_noise_px=25.0, false_positive_rate=3.0, seed=1)
    n_fp = 0
    for index in range(50):
        dets = oracle.detect_frame(_frame(objects, index=index))
        b = dets.boxes_px
        assert (b[:, [0, 2]] >= 0).all() and (b[:, [0, 2]] <= 639).all()
        assert (b[:, [1, 3]] >= 0).all() and (b[:, [1, 3]] <= 479).all()
        assert (b[:, 2] >= b[:, 0]).all() and (b[:, 3] >= b[:, 1]).all()
        assert sorted(t for t in dets.truth_ids if t >= 0) == [1, 2, 3]
        fp = dets.truth_ids == -1
        n_fp += int(fp.sum())
        assert (dets.confidences[fp] <= 0.5).all()
    assert 100 <= n_fp <= 200  # Poisson(3) per frame over 50 frames
    gone = OracleDetector(miss_rate=1.0).detect_frame(_frame(objects))
    assert len(gone) == 0


def test_session_options_cap_the_threads_of_a_model(tmp_path):
    from livemap.onnx_model import session_options

    assert session_options(1).intra_op_num_threads == 1
    assert session_options(0).intra_op_num_threads == 0  # onnxruntime's default
    assert session_options().get_session_config_entry("session.intra_op.allow_spinning") == "0"
    with pytest.raises(RuntimeError):  # not set: onnxruntime's default (spinning)
        session_options(allow_spinning=True).get_session_config_entry("session.intra_op.allow_spinning")
    with pytest.raises(ValueError, match="intra_op_threads"):
        session_options(-1)
    det = OnnxDetector(_model_file(tmp_path), providers=("CPUExecutionProvider",), session_options=session_options(1))
    assert det.session.get_session_options().intra_op_num_threads == 1
