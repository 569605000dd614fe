"""Detector training: the YOLO dataset reader, the YOLOv3 loss, training with checkpoints and resume, and the
pycocotools evaluation, on a tiny synthetic dataset of coloured rectangles written by the tests."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

torch = pytest.importorskip("torch")
pytest.importorskip("pycocotools")

from livemap.classes import CLASS_INDEX
from livemap.detection import Detections
from models import train_detector
from models.dataset import (NO_AUGMENT, Augment, DatasetError, Sample, YoloDataset, collate, load_data_yaml,
                            repeat_factors)
from models.evaluate_detector import (ImageBoxes, coco_map, detection_boxes, evaluate, recall_by_height,
                                      truth_boxes)
from models.loss import YoloLoss
from models.train_detector import data_hash, load_checkpoint, lr_at, train
from models.yolo import YoloV3Tiny

NAMES = ["car", "person"]
COLOURS_RGB = {0: (230, 40, 40), 1: (40, 70, 230)}
BACKGROUND = 60
IMGSZ = 64
SMALL_WIDTHS = [8, 8, 16, 16, 32, 32, 64, 16, 32, 16, 32]  # a narrow YoloV3Tiny: fast on two cores


def write_dataset(root: Path, n_train: int = 8, n_val: int = 4, seed: int = 0, names: list[str] = NAMES) -> Path:
    """64 x 64 (every fourth 64 x 48, to exercise the letterbox) images with one or two non-overlapping
    rectangles (one in each half), labelled in YOLO format; returns data.yaml."""
    rng = np.random.default_rng(seed)
    for split, n in (("train", n_train), ("val", n_val)):
        (root / "images" / split).mkdir(parents=True)
        (root / "labels" / split).mkdir(parents=True)
        for i in range(n):
            w, h = (64, 48) if i % 4 == 0 else (64, 64)
            image = np.full((h, w, 3), BACKGROUND, np.uint8)
            lines = []
            for half in range(int(rng.integers(1, 3))):
                cls = int(rng.integers(0, 2))
                bw, bh = int(rng.integers(12, 26)), int(rng.integers(12, min(h, 40)))
                x0 = half * 32 + int(rng.integers(0, 32 - bw + 1))
                y0 = int(rng.integers(0, h - bh + 1))
                image[y0:y0 + bh, x0:x0 + bw] = COLOURS_RGB[cls]
                lines.append(f"{cls} {(x0 + bw / 2) / w:.6f} {(y0 + bh / 2) / h:.6f} {bw / w:.6f} {bh / h:.6f}")
            cv2.imwrite(str(root / "images" / split / f"img{i:02d}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            (root / "labels" / split / f"img{i:02d}.txt").write_text("\n".join(lines) + "\n")
    data = {"path": str(root), "train": "images/train", "val": "images/val", "nc": len(names), "names": names}
    (root / "data.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    return root / "data.yaml"


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """These models are tiny: a second thread only adds OpenMP contention (ruinous on a loaded machine)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def data_yaml(tmp_path) -> Path:
    return write_dataset(tmp_path / "ds")


def centre_colours(image: np.ndarray, targets: np.ndarray) -> list[tuple[int, tuple[int, ...]]]:
    return [(int(t[0]), tuple(int(v) for v in image[int(t[2]), int(t[1])])) for t in targets]


# ---------------------------------------------------------------------------------------------- dataset


def test_letterboxed_targets_land_on_their_rectangles(data_yaml):
    ds = YoloDataset(data_yaml, "val", IMGSZ)
    image, targets, info = ds.load(0)  # a 64 x 48 image: 8 rows of grey above and below
    assert image.shape == (64, 64, 3) and (info.width_px, info.height_px) == (64, 48)
    assert info.fit.pad_top_px == 8 and (image[:8] == 114).all() and (image[-8:] == 114).all()
    label = np.loadtxt(ds.samples[0].label_path, ndmin=2)
    np.testing.assert_allclose(targets[:, 2], label[:, 2] * 48 + 8, atol=1e-4)
    np.testing.assert_allclose(targets[:, 4], label[:, 4] * 48, atol=1e-4)
    for i in range(len(ds)):
        image, targets, _ = ds.load(i)
        assert all(colour == COLOURS_RGB[cls] for cls, colour in centre_colours(image, targets))
    images, batch_targets, infos = collate([ds[i] for i in range(len(ds))])
    assert images.shape == (len(ds), 3, 64, 64) and images.dtype == torch.float32
    assert 0 <= images.min() <= images.max() <= 1
    assert batch_targets.shape == (ds.num_objects, 6) and len(infos) == len(ds)
    assert sorted(set(batch_targets[:, 0].tolist())) == list(range(len(ds)))


def test_augmentation_moves_boxes_with_the_image_and_is_seeded(data_yaml):
    geometric = Augment(flip_lr=0.5, hsv_h=0.0, hsv_s=0.0, hsv_v=0.0, scale=0.3, translate=0.1)
    ds = YoloDataset(data_yaml, "train", IMGSZ, geometric, seed=3)
    plain = YoloDataset(data_yaml, "train", IMGSZ)
    changed = 0
    for epoch in range(3):
        ds.set_epoch(epoch)
        for i in range(len(ds)):
            image, targets, _ = ds.load(i)
            assert all(colour == COLOURS_RGB[cls] for cls, colour in centre_colours(image, targets))
            assert ((targets[:, 1:3] >= 0) & (targets[:, 1:3] <= IMGSZ)).all()
            changed += not np.array_equal(image, plain.load(i)[0])
    assert changed > len(ds)
    full = YoloDataset(data_yaml, "train", IMGSZ, Augment(), seed=3)
    again = YoloDataset(data_yaml, "train", IMGSZ, Augment(), seed=3)
    full.set_epoch(1), again.set_epoch(1)
    a, b = full.load(2), again.load(2)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    again.set_epoch(2)
    assert not np.array_equal(a[0], again.load(2)[0])


def test_canvas_windows_keep_the_canvas_scale_and_their_boxes(data_yaml):
    """Training on windows of a larger canvas: each item is an input-sized window whose boxes still sit on
    their rectangles, at the canvas's scale (twice the plain letterbox here), different windows per epoch."""
    geometric = Augment(flip_lr=0.5, hsv_h=0.0, hsv_s=0.0, hsv_v=0.0, scale=0.0, translate=0.0)
    ds = YoloDataset(data_yaml, "train", 32, geometric, seed=1, canvas_size=IMGSZ * 2)
    plain = YoloDataset(data_yaml, "train", IMGSZ)
    seen_windows = set()
    for epoch in range(4):
        ds.set_epoch(epoch)
        for i in range(len(ds)):
            image, targets, _ = ds.load(i)
            assert image.shape == (32, 32, 3)
            assert all(colour == COLOURS_RGB[cls] for cls, colour in centre_colours(image, targets))
            assert ((targets[:, 1:3] >= 0) & (targets[:, 1:3] <= 32)).all()
            full_sizes = plain.load(i)[1][:, 3:]
            for w, h in targets[:, 3:]:  # an uncut box is twice its plain size
                if w > 2 * full_sizes[:, 0].min() - 1e-3:
                    assert np.isclose(full_sizes * 2, (w, h), atol=1e-3).all(1).any()
            seen_windows.add((i, image.tobytes()))
    assert len(seen_windows) > len(ds)
    with pytest.raises(ValueError, match="at least the input size"):
        YoloDataset(data_yaml, "train", IMGSZ, geometric, canvas_size=32)
    with pytest.raises(ValueError, match="canvas is for training"):
        YoloDataset(data_yaml, "val", 32, canvas_size=IMGSZ)


@pytest.mark.parametrize("line, why", [
    ("0 0.5 0.5 0.2", "expected 5 fields"),
    ("0 0.5 0.5 0.2 0.2 0.1", "expected 5 fields"),
    ("0 0.5 abc 0.2 0.2", "non-numeric"),
    ("2 0.5 0.5 0.2 0.2", "class '2'"),
    ("-1 0.5 0.5 0.2 0.2", "class '-1'"),
    ("0.5 0.5 0.5 0.2 0.2", "class '0.5'"),
    ("0 1.5 0.5 0.2 0.2", "normalised to [0, 1]"),
    ("0 0.5 0.5 -0.2 0.2", "normalised to [0, 1]"),
    ("0 0.5 0.5 0.2 0", "size must be positive"),
    ("1 0.5 0.5 nan 0.2", "normalised to [0, 1]"),
])
def test_malformed_label_lines_are_refused_with_file_and_line(data_yaml, line, why):
    label = data_yaml.parent / "labels" / "val" / "img01.txt"
    label.write_text("0 0.5 0.5 0.2 0.2\n\n" + line + "\n")  # the blank line still counts
    with pytest.raises(DatasetError, match="expected|non-numeric|class|normalised|positive") as err:
        YoloDataset(data_yaml, "val", IMGSZ)
    assert f"{label}:3:" in str(err.value) and why in str(err.value)


def test_missing_folders_and_keys_name_the_file(data_yaml):
    root = data_yaml.parent
    data = yaml.safe_load(data_yaml.read_text())
    del data["names"]
    bad_yaml = root / "bad.yaml"
    bad_yaml.write_text(yaml.safe_dump(data))
    with pytest.raises(DatasetError, match=f"{bad_yaml}: missing key\\(s\\) names"):
        load_data_yaml(bad_yaml)
    with pytest.raises(DatasetError, match="does not exist"):
        load_data_yaml(root / "nope.yaml")
    shutil.rmtree(root / "labels" / "val")
    with pytest.raises(DatasetError, match=f"{root / 'labels' / 'val'}: label folder does not exist"):
        YoloDataset(data_yaml, "val", IMGSZ)
    shutil.rmtree(root / "images" / "train")
    with pytest.raises(DatasetError, match=f"{root / 'images' / 'train'}: image folder does not exist"):
        YoloDataset(data_yaml, "train", IMGSZ)


def test_data_hash_follows_the_data_not_its_place(data_yaml, tmp_path):
    digest = data_hash(data_yaml)
    moved = tmp_path / "moved"
    shutil.copytree(data_yaml.parent, moved)  # its data.yaml still names the old path, which then goes
    shutil.rmtree(data_yaml.parent)
    assert data_hash(moved / "data.yaml") == digest
    (moved / "labels" / "train" / "img03.txt").write_text("1 0.5 0.5 0.1 0.1\n")
    assert data_hash(moved / "data.yaml") != digest


# ---------------------------------------------------------------------------------------------- loss


def test_a_box_of_an_anchors_shape_goes_to_that_anchor_and_its_cell():
    model = YoloV3Tiny(2, SMALL_WIDTHS)
    loss = YoloLoss(model.anchors, model.strides, 2)
    # (81, 82) is the first anchor of the stride-32 head; (23, 27) the second of the stride-16 head
    targets = torch.tensor([[0, 1, 100.0, 50.0, 81.0, 82.0], [1, 0, 40.0, 70.0, 23.0, 27.0]])
    found = loss.assign(targets, [(13, 13), (26, 26)])
    assert found.head.tolist() == [0, 1] and found.anchor.tolist() == [0, 1]
    assert found.col.tolist() == [3, 2] and found.row.tolist() == [1, 4]
    torch.testing.assert_close(found.txy, torch.tensor([[100 / 32 - 3, 50 / 32 - 1], [40 / 16 - 2, 70 / 16 - 4]]))
    torch.testing.assert_close(found.twh, torch.zeros(2, 2), atol=1e-6, rtol=0)


def test_training_steps_reduce_the_loss(data_yaml):
    torch.manual_seed(0)
    model = YoloV3Tiny(2, SMALL_WIDTHS).train()
    criterion = YoloLoss(model.anchors, model.strides, 2)
    images, targets, _ = collate([YoloDataset(data_yaml, "train", IMGSZ)[i] for i in range(8)])
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(25):
        total, parts = criterion(model(images), targets)
        assert set(parts) == {"xy", "wh", "obj", "cls"} and torch.isclose(total.detach(), sum(parts.values()))
        opt.zero_grad()
        total.backward()
        opt.step()
        losses.append(float(total.detach()))
    assert losses[-1] < 0.5 * losses[0], losses


# ---------------------------------------------------------------------------------------------- training


def test_a_killed_run_resumes_exactly_where_it_stopped(data_yaml, tmp_path, monkeypatch):
    kwargs = dict(epochs=2, batch_size=4, input_size=IMGSZ, lr=2e-3, seed=7, device="cpu", widths=SMALL_WIDTHS,
                  sparsity_l1=1e-4, progress=False)
    straight = train(data_yaml, tmp_path / "straight", **kwargs)

    calls = []

    def killed_in_second_epoch(*args, **kw):  # the process dies after epoch 2's steps, before its checkpoint
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return evaluate(*args, **kw)

    monkeypatch.setattr(train_detector, "evaluate", killed_in_second_epoch)
    with pytest.raises(KeyboardInterrupt):
        train(data_yaml, tmp_path / "split", **kwargs)
    monkeypatch.undo()
    assert load_checkpoint(tmp_path / "split" / "last.pt")[1]["epoch"] == 1
    with pytest.raises(FileExistsError, match="resume"):
        train(data_yaml, tmp_path / "split", **kwargs)
    resumed = train(data_yaml, tmp_path / "split", resume=True, **kwargs)
    assert resumed["start_epoch"] == 1 and straight["data_hash"] == resumed["data_hash"] == data_hash(data_yaml)

    a, ckpt_a = load_checkpoint(tmp_path / "straight" / "last.pt")
    b, ckpt_b = load_checkpoint(tmp_path / "split" / "last.pt")
    assert ckpt_a["epoch"] == ckpt_b["epoch"] == 2 and "optimizer" in ckpt_b
    assert b.widths == YoloV3Tiny(2, SMALL_WIDTHS).widths and ckpt_b["names"] == NAMES
    for key, value in a.state_dict().items():
        torch.testing.assert_close(b.state_dict()[key], value, msg=key)
    _, ckpt_best = load_checkpoint(tmp_path / "split" / "best.pt")
    assert ckpt_best["epoch"] == ckpt_best["best_epoch"] and "optimizer" not in ckpt_best

    records = [json.loads(line) for line in (tmp_path / "split" / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in records] == [1, 2]
    for r in records:
        assert {"loss", "xy", "wh", "obj", "cls", "l1", "lr", "val_map50", "val_map50_95", "wall_s"} <= set(r)
        assert 0.0 <= r["val_map50_95"] <= r["val_map50"] <= 1.0


def test_a_run_stopped_after_an_epoch_keeps_its_schedule_and_resumes_to_the_same_weights(data_yaml, tmp_path):
    kwargs = dict(epochs=2, batch_size=4, input_size=IMGSZ, lr=2e-3, seed=7, device="cpu", widths=SMALL_WIDTHS,
                  progress=False)
    straight = tmp_path / "straight"
    train(data_yaml, straight, **kwargs)
    stopped = tmp_path / "stopped"
    train(data_yaml, stopped, stop_after=1, **kwargs)
    first = [json.loads(line) for line in (straight / "metrics.jsonl").read_text().splitlines()][0]
    [only] = [json.loads(line) for line in (stopped / "metrics.jsonl").read_text().splitlines()]
    assert only["epoch"] == 1 and only["lr"] == first["lr"] and only["loss"] == first["loss"]
    assert load_checkpoint(stopped / "last.pt")[1]["epoch"] == 1
    train(data_yaml, stopped, resume=True, **kwargs)
    a, b = load_checkpoint(straight / "last.pt")[0], load_checkpoint(stopped / "last.pt")[0]
    for key, value in a.state_dict().items():
        torch.testing.assert_close(b.state_dict()[key], value, msg=key)
    with pytest.raises(ValueError, match="stop_after 3 must be within 1..2"):
        train(data_yaml, tmp_path / "bad", stop_after=3, **kwargs)


def test_lr_schedule_warms_up_then_decays():
    lrs = [lr_at(step, 100, 10, 1.0) for step in range(100)]
    assert lrs[0] == pytest.approx(0.1) and lrs[9] == pytest.approx(1.0)
    assert all(x >= y for x, y in zip(lrs[9:], lrs[10:])) and lrs[-1] == pytest.approx(0.01, abs=1e-3)


# ---------------------------------------------------------------------------------------------- evaluation


def test_perfect_predictions_score_one(data_yaml):
    ds = YoloDataset(data_yaml, "val", IMGSZ)
    truth = [truth_boxes(s.labels, *cv2.imread(str(s.image_path)).shape[1::-1]) for s in ds.samples]
    assert coco_map(truth, truth, 2) == (1.0, 1.0)
    per_class = {}
    coco_map(truth, truth, 2, per_class)
    assert per_class == {0: 1.0, 1: 1.0}
    # through the runtime's inclusive-bounds Detections, as evaluate() sees them
    ids = {CLASS_INDEX[n]: i for i, n in enumerate(NAMES)}
    dets = []
    for t in truth:
        x, y, w, h = t.boxes_xywh.T
        d = Detections(np.stack([x, y, x + w - 1, y + h - 1], 1), [CLASS_INDEX[NAMES[c]] for c in t.classes],
                       np.linspace(0.9, 0.8, len(x)))
        dets.append(detection_boxes(d, ids, t.width_px, t.height_px))
    assert coco_map(truth, dets, 2) == pytest.approx((1.0, 1.0))
    wrong_class = [type(t)(t.width_px, t.height_px, t.boxes_xywh, 1 - t.classes, t.scores) for t in truth]
    per_class = {}
    assert coco_map(truth, wrong_class, 2, per_class) == (0.0, 0.0) and per_class == {0: 0.0, 1: 0.0}


def test_map_by_box_area_tells_found_small_boxes_from_missed_large_ones():
    boxes = np.array([[10.0, 10.0, 10.0, 10.0], [200.0, 100.0, 120.0, 120.0]])  # 100 px^2 and 14,400 px^2
    truth = [ImageBoxes(640, 480, boxes, np.array([0, 1]), np.ones(2))]
    found_small_only = [ImageBoxes(640, 480, boxes[:1], np.array([0]), np.array([0.9]))]
    per_area = {}
    map50, _ = coco_map(truth, found_small_only, 2, per_area_ap50=per_area)
    assert per_area == pytest.approx({"small": 1.0, "large": 0.0})  # no medium ground truth: left out
    assert map50 == pytest.approx(0.5)


def test_recall_by_height_counts_same_class_overlaps_above_the_threshold_once():
    truth = [ImageBoxes(640, 480, np.array([[10.0, 10.0, 8.0, 10.0], [100.0, 100.0, 40.0, 20.0],
                                            [300.0, 100.0, 60.0, 80.0], [400.0, 100.0, 60.0, 80.0]]),
                        np.array([0, 0, 1, 1]), np.ones(4))]
    dets = [ImageBoxes(640, 480, np.array([[10.0, 10.0, 8.0, 10.0],  # the small box, found
                                           [100.0, 100.0, 40.0, 20.0],  # the 20 px one, but too faint
                                           [300.0, 100.0, 60.0, 80.0],  # the first tall one, wrong class
                                           [402.0, 102.0, 60.0, 80.0],  # the second tall one
                                           [401.0, 101.0, 60.0, 80.0]]),  # and again: one match only
                       np.array([0, 0, 0, 1, 1]), np.array([0.9, 0.3, 0.9, 0.8, 0.7]))]
    recall = recall_by_height(truth, dets, conf_threshold=0.45)
    assert recall == {"<16": {"objects": 1, "recall": 1.0}, "16-32": {"objects": 1, "recall": 0.0},
                      "32-64": {"objects": 0, "recall": None}, ">=64": {"objects": 2, "recall": 0.5}}
    assert recall_by_height(truth, dets, conf_threshold=0.2)["16-32"]["recall"] == 1.0


def test_evaluate_command_refuses_a_recall_threshold_outside_0_1(capsys):
    from models import evaluate_detector

    with pytest.raises(SystemExit):
        evaluate_detector.main(["--model", "m.onnx", "--data", "d.yaml", "--recall-at", "45"])
    assert "--recall-at must be in [0, 1], got 45" in capsys.readouterr().err


def test_training_learns_the_rectangles_and_its_onnx_export_scores_the_same(tmp_path):
    data = write_dataset(tmp_path / "ds", n_train=16, n_val=4, seed=2)
    train(data, tmp_path / "run", epochs=25, batch_size=8, input_size=IMGSZ, lr=3e-3, seed=2, device="cpu",
          widths=SMALL_WIDTHS, augment=NO_AUGMENT, progress=False)
    model, checkpoint = load_checkpoint(tmp_path / "run" / "last.pt")
    # on the images it trained on, through the runtime's decoding: the loss and the decoder agree
    result = evaluate(model, data, "train", IMGSZ)
    assert result["map50"] > 0.7 and 0.0 < result["map50_95"] <= result["map50"]
    for module in ("onnx", "onnxscript", "onnxruntime"):
        pytest.importorskip(module)
    export = pytest.importorskip("models.export")
    onnx_path = export.export_detector(model, tmp_path / "m.onnx", NAMES, (IMGSZ, IMGSZ), version="test",
                                       training_data_hash=checkpoint["data_hash"])
    from_onnx = evaluate(onnx_path, data, "train")
    assert from_onnx["input_size"] == [IMGSZ, IMGSZ] and from_onnx["providers"] == ["CPUExecutionProvider"]
    assert from_onnx["map50"] == pytest.approx(result["map50"], abs=0.01)
    assert from_onnx["map50_95"] == pytest.approx(result["map50_95"], abs=0.01)


def test_evaluate_a_torch_model_on_a_dataset_of_its_own_classes(tmp_path):
    data = write_dataset(tmp_path / "ds", names=["red box", "blue box"])
    torch.manual_seed(0)
    model = YoloV3Tiny(2, SMALL_WIDTHS).train()
    result = evaluate(model, data, "val", IMGSZ, recall_conf_threshold=0.001)
    assert result["images"] == 4 and result["objects"] > 0 and result["detections"] > 0
    assert 0.0 <= result["map50_95"] <= result["map50"] <= 1.0 and result["latency_ms_median"] > 0
    assert sum(band["objects"] for band in result["recall_by_height"].values()) == result["objects"]
    assert set(result["ap50_by_area"]) <= {"small", "medium", "large"}
    assert model.training  # evaluation runs in eval mode and gives the model back as it was


def train_both_ways(data_yaml, tmp_path, option: str, epochs: int, seed: int):
    """The same small run without and with a trainer option: both models, and the checkpoint of the second."""
    kwargs = dict(epochs=epochs, batch_size=4, input_size=IMGSZ, lr=2e-3, seed=seed, device="cpu",
                  widths=SMALL_WIDTHS, progress=False)
    train(data_yaml, tmp_path / "without", **kwargs)
    train(data_yaml, tmp_path / "with", **kwargs, **{option: True})
    a, _ = load_checkpoint(tmp_path / "without" / "last.pt")
    b, ckpt = load_checkpoint(tmp_path / "with" / "last.pt")
    assert ckpt["settings"][option] is True
    return a, b, ckpt, kwargs


def test_cached_images_train_the_same_weights_and_stay_unchanged(data_yaml, tmp_path):
    a, b, _, kwargs = train_both_ways(data_yaml, tmp_path, "cache_images", epochs=2, seed=3)
    for key, value in a.state_dict().items():
        assert torch.equal(b.state_dict()[key], value), key  # the same images, bit for bit

    data = YoloDataset(data_yaml, "train", IMGSZ, Augment(), seed=1, cache_images=True)
    first = [data[i][0] for i in range(len(data))]
    assert len(data._cache) == len(data)
    assert all(not image.flags.writeable for image, *_ in data._cache.values())
    again = [data[i][0] for i in range(len(data))]  # same epoch: the same draws, now from memory
    assert all(torch.equal(x, y) for x, y in zip(first, again))
    with pytest.raises(ValueError, match="workers=0"):
        train(data_yaml, tmp_path / "workers", cache_images=True, workers=1, **kwargs)


def test_channels_last_training_is_the_same_model(data_yaml, tmp_path):
    """NHWC changes only the order of float sums: one epoch lands where the NCHW one does, to rounding."""
    a, b, ckpt, _ = train_both_ways(data_yaml, tmp_path, "channels_last", epochs=1, seed=5)
    assert all(v.is_contiguous() for v in ckpt["model"].values())  # checkpoints do not depend on the layout
    x = torch.rand(2, 3, IMGSZ, IMGSZ)
    for out_a, out_b in zip(a(x), b(x)):
        torch.testing.assert_close(out_b, out_a, rtol=1e-3, atol=1e-3)


def test_repeat_factors_favour_images_of_rare_classes():
    def sample(*classes):
        labels = np.array([[c, 0.5, 0.5, 0.1, 0.1] for c in classes], np.float32).reshape(-1, 5)
        return Sample(Path("i.png"), Path("i.txt"), labels)

    # class 0 in 8 of 10 images, class 1 in 2, class 2 in none, two background images
    samples = [sample(0, 0)] * 6 + [sample(0, 1, 1)] * 2 + [sample()] * 2
    weights = repeat_factors(samples, 3, threshold=0.5)
    rare = np.sqrt(0.5 / 0.2)
    np.testing.assert_allclose(weights, [1.0] * 6 + [rare] * 2 + [1.0] * 2)  # common: 1; an absent class: none
    with pytest.raises(ValueError, match="repeat threshold"):
        repeat_factors(samples, 3, threshold=0.0)


def test_repeat_factor_sampling_trains_and_is_recorded(data_yaml, tmp_path, monkeypatch):
    """The weighted draw replaces the shuffle with as many images per epoch; without it the loader is the
    plain shuffle the shipped detector was trained with."""
    loaders = []
    real_loader = train_detector.DataLoader

    def spy(dataset, **kwargs):
        loaders.append((dataset, kwargs))
        return real_loader(dataset, **kwargs)

    monkeypatch.setattr(train_detector, "DataLoader", spy)
    kwargs = dict(epochs=1, batch_size=4, input_size=IMGSZ, lr=2e-3, seed=2, device="cpu", widths=SMALL_WIDTHS,
                  progress=False)
    train(data_yaml, tmp_path / "plain", **kwargs)
    train(data_yaml, tmp_path / "repeat", **kwargs, repeat_threshold=1.0)
    (_, plain), (dataset, weighted) = loaders
    assert plain.get("shuffle") is True and "sampler" not in plain
    sampler = weighted["sampler"]
    assert isinstance(sampler, torch.utils.data.WeightedRandomSampler) and sampler.replacement
    assert sampler.num_samples == len(dataset)
    np.testing.assert_allclose(sampler.weights.numpy(), repeat_factors(dataset.samples, len(NAMES), 1.0))
    _, ckpt = load_checkpoint(tmp_path / "repeat" / "last.pt")
    assert ckpt["settings"]["repeat_threshold"] == 1.0


def test_the_command_line_trains_without_progress_bars(data_yaml, tmp_path, capsys):
    out = tmp_path / "run"
    assert train_detector.main(["--data", str(data_yaml), "--out", str(out), "--epochs", "1", "--batch", "4",
                                "--imgsz", str(IMGSZ), "--device", "cpu", "--widths",
                                ",".join(map(str, SMALL_WIDTHS)), "--no-progress"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["epochs"] == 1 and (out / "last.pt").exists()
    assert "batch/s" not in captured.err and "s/batch" not in captured.err  # no tqdm bar


def test_a_run_cut_within_an_epoch_resumes_at_its_step_to_the_same_weights(tmp_path, monkeypatch):
    data = write_dataset(tmp_path / "ds", n_train=12)  # batch 4: three steps per epoch
    whole = train(data, tmp_path / "whole", 2, 4, IMGSZ, widths=SMALL_WIDTHS, progress=False)

    real_save = train_detector.save_checkpoint
    saves = []

    def save_then_stop(path, checkpoint):
        real_save(path, checkpoint)
        saves.append(checkpoint.get("step_in_epoch", 0))
        if checkpoint.get("step_in_epoch") == 2 and checkpoint["epoch"] == 1:  # epoch 2, after its second step
            raise KeyboardInterrupt

    monkeypatch.setattr(train_detector, "save_checkpoint", save_then_stop)
    with pytest.raises(KeyboardInterrupt):
        train(data, tmp_path / "cut", 2, 4, IMGSZ, widths=SMALL_WIDTHS, progress=False, checkpoint_steps=1)
    assert saves == [1, 2, 0, 0, 1, 2]  # epoch 1: steps 1, 2, its end (last and best); epoch 2: steps 1, 2
    monkeypatch.setattr(train_detector, "save_checkpoint", real_save)
    loaded = []
    real_load = YoloDataset.load
    monkeypatch.setattr(YoloDataset, "load", lambda self, i: loaded.append(i) or real_load(self, i))
    train(data, tmp_path / "cut", 2, 4, IMGSZ, widths=SMALL_WIDTHS, progress=False, resume=True, checkpoint_steps=1)
    assert len(loaded) == 4  # the third step's four images: the two steps passed over loaded nothing

    a, _ = load_checkpoint(tmp_path / "whole" / "last.pt")
    b, ckpt = load_checkpoint(tmp_path / "cut" / "last.pt")
    assert ckpt["epoch"] == 2 and ckpt.get("step_in_epoch", 0) == 0
    for (name, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.equal(x, y), name
    whole_metrics = [json.loads(ln) for ln in (tmp_path / "whole" / "metrics.jsonl").read_text().splitlines()]
    cut_metrics = [json.loads(ln) for ln in (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()]
    assert [m["loss"] for m in cut_metrics] == pytest.approx([m["loss"] for m in whole_metrics], rel=1e-6)
    assert whole["best_epoch"] is not None


def test_frozen_layers_stay_bit_identical_after_a_step_and_the_rest_learns(data_yaml, tmp_path):
    train(data_yaml, tmp_path / "init", 1, 4, IMGSZ, widths=SMALL_WIDTHS, progress=False)
    init = tmp_path / "init" / "last.pt"
    train(data_yaml, tmp_path / "frozen", 1, 8, IMGSZ, lr=1e-2, init_weights=init, freeze=3, sparsity_l1=1e-3,
          progress=False)
    _, before = load_checkpoint(init)
    _, after = load_checkpoint(tmp_path / "frozen" / "last.pt")
    # layers 0 (conv), 1 (max-pool) and 2 (conv): weights, batch-norm scales, shifts and running statistics
    frozen = [k for k in before["model"] if k.split(".")[1] in ("0", "1", "2")]
    assert {k.split(".")[1] for k in frozen} == {"0", "2"} and any("running_mean" in k for k in frozen)
    for key in frozen:
        assert torch.equal(after["model"][key], before["model"][key]), key
    assert not torch.equal(after["model"]["layers.4.conv.weight"], before["model"]["layers.4.conv.weight"])
    assert not torch.equal(after["model"]["layers.4.bn.running_mean"], before["model"]["layers.4.bn.running_mean"])
    assert after["settings"]["freeze"] == 3
    with pytest.raises(ValueError, match="freeze must be in 0..24"):
        train(data_yaml, tmp_path / "too-many", 1, 4, IMGSZ, init_weights=init, freeze=25, progress=False)


# ---------------------------------------------------------------------------------------------- proximal sparsity


def test_the_proximal_step_is_the_soft_threshold():
    from models.slimming import soft_threshold_

    scales = [torch.tensor([3.0, -0.5, 0.25, -0.125, 0.0, 1.0]), torch.tensor([[-2.0, 0.375]])]
    soft_threshold_(scales, 0.25)
    assert scales[0].tolist() == [2.75, -0.25, 0.0, 0.0, 0.0, 0.75]
    assert scales[1].tolist() == [[-1.75, 0.125]]
    soft_threshold_(scales, 0.0)  # a zero threshold changes nothing
    assert scales[0].tolist() == [2.75, -0.25, 0.0, 0.0, 0.0, 0.75]
    with pytest.raises(ValueError, match="threshold must be >= 0"):
        soft_threshold_(scales, -0.1)


def _zero_task_loss(model, criterion, images, targets, **_):
    """The task loss off: a zero loss that still reaches every parameter (all gradients exactly zero)."""
    return 0.0 * sum(h.sum() for h in model(images)), {}


def test_without_the_task_loss_proximal_sparsity_shrinks_each_scale_by_lr_times_lambda_to_zero(
        data_yaml, tmp_path, monkeypatch):
    from models.slimming import prunable_blocks

    train(data_yaml, tmp_path / "init", 1, 4, IMGSZ, widths=SMALL_WIDTHS, progress=False)
    init = tmp_path / "init" / "last.pt"
    model, checkpoint = load_checkpoint(init)
    pattern = torch.tensor([0.25, -0.5, 1.0, 2.0, -3.0, 0.0, 0.625, 4.0])  # dyadic: every step below is exact
    start = {}
    for i, block in prunable_blocks(model):
        start[i] = pattern.repeat(block.bn.weight.numel() // 8 + 1)[:block.bn.weight.numel()]
        checkpoint["model"][f"layers.{i}.bn.weight"] = start[i].clone()
    torch.save(checkpoint, tmp_path / "start.pt")
    monkeypatch.setattr(train_detector, "step_loss", _zero_task_loss)
    shrink = 0.5 * 0.25  # lr_gamma times lambda, per step
    kwargs = dict(batch_size=2, input_size=IMGSZ, lr=1e-2, init_weights=tmp_path / "start.pt", sparsity_l1=0.25,
                  sparsity_gamma_lr=0.5, freeze=1, progress=False)  # 8 images: 4 steps an epoch
    train(data_yaml, tmp_path / "prox", 1, **kwargs)
    for epochs, steps in ((1, 4), (3, 12)):  # then resumed: 8 steps more, the zeros stay zero
        if epochs > 1:
            train(data_yaml, tmp_path / "prox", epochs, resume=True, **kwargs)
        _, after = load_checkpoint(tmp_path / "prox" / "last.pt")
        assert after["settings"]["sparsity_gamma_lr"] == 0.5
        for i, gamma in start.items():
            got = after["model"][f"layers.{i}.bn.weight"]
            if i == 0:  # the frozen layer keeps its scales
                assert torch.equal(got, gamma)
                continue
            assert torch.equal(got, gamma.sign() * (gamma.abs() - steps * shrink).clamp_min(0.0)), (i, steps)
        assert sum(int((after["model"][f"layers.{i}.bn.weight"] == 0).sum()) for i in start if i) > 0
    with pytest.raises(ValueError, match="trained with sparsity_gamma_lr 0.5, not None"):
        train(data_yaml, tmp_path / "prox", 4, resume=True, **{**kwargs, "sparsity_gamma_lr": None})
    with pytest.raises(ValueError, match="sparsity_gamma_lr needs"):
        train(data_yaml, tmp_path / "no-lambda", 1, **{**kwargs, "sparsity_l1": 0.0})


def test_with_the_option_off_a_seeded_run_trains_the_weights_it_trained_before(data_yaml, tmp_path, monkeypatch):
    kwargs = dict(epochs=1, batch_size=4, input_size=IMGSZ, lr=2e-3, seed=3, widths=SMALL_WIDTHS, sparsity_l1=1e-3,
                  progress=False)
    train(data_yaml, tmp_path / "now", **kwargs)

    def make_optimizer_before(model, name, lr, weight_decay, exclude=()):  # before the proximal option, verbatim
        assert not exclude
        decay = [p for n, p in model.named_parameters() if n.endswith("conv.weight")]
        rest = [p for n, p in model.named_parameters() if not n.endswith("conv.weight")]
        groups = [{"params": decay, "weight_decay": weight_decay}, {"params": rest, "weight_decay": 0.0}]
        return torch.optim.AdamW(groups, lr=lr, betas=(0.937, 0.999))

    monkeypatch.setattr(train_detector, "make_optimizer", make_optimizer_before)
    monkeypatch.setattr(train_detector, "_sparsity_tools", None)  # the default path never reaches it
    train(data_yaml, tmp_path / "before", **kwargs)
    _, now = load_checkpoint(tmp_path / "now" / "last.pt")
    _, before = load_checkpoint(tmp_path / "before" / "last.pt")
    assert now["model"].keys() == before["model"].keys()
    for key in now["model"]:
        assert torch.equal(now["model"][key], before["model"][key]), key
    assert now["settings"]["sparsity_gamma_lr"] is None and "gamma_optimizer" not in now
