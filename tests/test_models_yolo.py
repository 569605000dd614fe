"""YOLOv3-tiny in torch: architecture and counts, darknet cfg/weights import, class slicing, network slimming,
ONNX export into ``OnnxDetector`` and ``model_info``. Small inputs (64..128 px) keep it fast."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")
pytest.importorskip("onnxscript")
pytest.importorskip("onnxruntime")

from livemap.classes import CLASS_NAMES, COCO_IDS
from livemap.detection import Detections, OnnxDetector
from livemap.onnx_model import ModelError
from models.darknet import DarknetError, load_darknet, load_weights, read_cfg, slice_classes
from models.export import export_detector
from models.info import model_info
from models.slimming import bn_l1_penalty, global_threshold, pad_channels, prunable_blocks, prune
from models.yolo import (DEFAULT_ANCHORS, DEFAULT_WIDTHS, DarknetMaxPool, MaxPool, YoloV3Tiny, conv_macs,
                         count_parameters)

# darknet's cfg/yolov3-tiny.cfg, verbatim in content (comments and training keys included: the parser must
# take them).
YOLOV3_TINY_CFG = """\
[net]
# Testing
batch=1
subdivisions=1
# Training
# batch=64
# subdivisions=2
width=416
height=416
channels=3
momentum=0.9
decay=0.0005
angle=0
saturation = 1.5
exposure = 1.5
hue=.1

learning_rate=0.001
burn_in=1000
max_batches = 500200
policy=steps
steps=400000,450000
scales=.1,.1

[convolutional]
batch_normalize=1
filters=16
size=3
stride=1
pad=1
activation=leaky

[maxpool]
size=2
stride=2

[convolutional]
batch_normalize=1
filters=32
size=3
stride=1
pad=1
activation=leaky

[maxpool]
size=2
stride=2

[convolutional]
batch_normalize=1
filters=64
size=3
stride=1
pad=1
activation=leaky

[maxpool]
size=2
stride=2

[convolutional]
batch_normalize=1
filters=128
size=3
stride=1
pad=1
activation=leaky

[maxpool]
size=2
stride=2

[convolutional]
batch_normalize=1
filters=256
size=3
stride=1
pad=1
activation=leaky

[maxpool]
size=2
stride=2

[convolutional]
batch_normalize=1
filters=512
size=3
stride=1
pad=1
activation=leaky

[maxpool]
size=2
stride=1

[convolutional]
batch_normalize=1
filters=1024
size=3
stride=1
pad=1
activation=leaky

###########

[convolutional]
batch_normalize=1
filters=256
size=1
stride=1
pad=1
activation=leaky

[convolutional]
batch_normalize=1
filters=512
size=3
stride=1
pad=1
activation=leaky

[convolutional]
size=1
stride=1
pad=1
filters=255
activation=linear



[yolo]
mask = 3,4,5
anchors = 10,14,  23,27,  37,58,  81,82,  135,169,  344,319
classes=80
num=6
jitter=.3
ignore_thresh = .7
truth_thresh = 1
random=1

[route]
layers = -4

[convolutional]
batch_normalize=1
filters=128
size=1
stride=1
pad=1
activation=leaky

[upsample]
stride=2

[route]
layers = -1, 8

[convolutional]
batch_normalize=1
filters=256
size=3
stride=1
pad=1
activation=leaky

[convolutional]
size=1
stride=1
pad=1
filters=255
activation=linear

[yolo]
mask = 0,1,2
anchors = 10,14,  23,27,  37,58,  81,82,  135,169,  344,319
classes=80
num=6
jitter=.3
ignore_thresh = .7
truth_thresh = 1
random=1
"""


def _line_of(text: str, needle: str, occurrence: int = 1) -> int:
    """1-based line number of the ``occurrence``-th line equal to ``needle``."""
    hits = [n for n, line in enumerate(text.splitlines(), 1) if line == needle]
    return hits[occurrence - 1]


def _cfg(tmp_path: Path, text: str = YOLOV3_TINY_CFG, name: str = "yolov3-tiny.cfg") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _randomise(model: YoloV3Tiny, seed: int = 0) -> YoloV3Tiny:
    """Non-trivial batch-norm statistics and affine terms, so the tests see every tensor matter."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for _, block in model.conv_blocks():
            if block.bn is not None:
                n = block.bn.num_features
                block.bn.weight.copy_(torch.rand(n, generator=gen) + 0.5)
                block.bn.bias.copy_(torch.rand(n, generator=gen) * 0.4 - 0.2)
                block.bn.running_mean.copy_(torch.rand(n, generator=gen) * 0.4 - 0.2)
                block.bn.running_var.copy_(torch.rand(n, generator=gen) * 1.5 + 0.5)
            else:
                block.conv.bias.copy_(torch.rand(block.conv.out_channels, generator=gen) - 0.5)
    return model.eval()


def _write_darknet_weights(path: Path, model: YoloV3Tiny, seed: int = 0, version: tuple[int, int, int] = (0, 2, 5),
                           seen: int = 123456789012, extra_floats: int = 0, drop_bytes: int = 0) -> dict[int, dict]:
    """Random values in darknet's binary layout for ``model``'s shapes; returns them per conv layer."""
    rng = np.random.default_rng(seed)
    major, minor, _ = version
    seen_dtype = "<i8" if major * 10 + minor >= 2 else "<i4"
    chunks = [np.array(version, "<i4").tobytes(), np.array([seen], seen_dtype).tobytes()]
    written: dict[int, dict] = {}
    for i, block in model.conv_blocks():
        out = block.conv.out_channels
        arrays = {}
        if block.bn is not None:
            arrays["bn_bias"] = rng.normal(size=out).astype("<f4")
            arrays["bn_scale"] = rng.normal(size=out).astype("<f4")
            arrays["bn_mean"] = rng.normal(size=out).astype("<f4")
            arrays["bn_var"] = rng.uniform(0.5, 2.0, size=out).astype("<f4")
        else:
            arrays["bias"] = rng.normal(size=out).astype("<f4")
        arrays["weight"] = rng.normal(size=tuple(block.conv.weight.shape)).astype("<f4") * 0.05
        chunks += [a.tobytes() for a in arrays.values()]
        written[i] = arrays
    chunks.append(np.zeros(extra_floats, "<f4").tobytes())
    data = b"".join(chunks)
    path.write_bytes(data[:len(data) - drop_bytes])
    return written


# ---------------------------------------------------------------------------------------------- architecture


def test_counts_match_darknet_and_the_paper():
    coco, ours = YoloV3Tiny(80), YoloV3Tiny(10)
    assert count_parameters(coco) == 8_852_366  # ultralytics' 8.85M
    assert count_parameters(ours) == 8_690_666  # the paper's "8.69M": the 10-class model before pruning
    assert conv_macs(coco, (416, 416)) == 2_782_480_896  # darknet: 5.56 BFLOPs = 2 x multiply-adds
    assert conv_macs(ours, (416, 416)) == 2_727_968_256
    assert conv_macs(ours, (832, 416)) == 2 * conv_macs(ours, (416, 416))
    with pytest.raises(ValueError, match="multiple of 32"):
        conv_macs(ours, (400, 416))


def test_heads_shapes_anchors_and_strides():
    model = YoloV3Tiny(10).eval()
    assert model.strides == (32, 16)
    assert model.anchors == DEFAULT_ANCHORS == (((81, 82), (135, 169), (344, 319)), ((10, 14), (23, 27), (37, 58)))
    with torch.no_grad():
        heads = model(torch.zeros(1, 3, 96, 128))
    assert [tuple(h.shape) for h in heads] == [(1, 45, 3, 4), (1, 45, 6, 8)]


def test_widths_are_parameters_and_checked():
    model = YoloV3Tiny(3, widths={0: 8, 21: 40})
    assert model.widths == {**DEFAULT_WIDTHS, 0: 8, 21: 40}
    assert model.layers[0].conv.out_channels == 8 and model.layers[2].conv.in_channels == 8
    assert model.layers[22].conv.in_channels == 40 and model.layers[22].conv.out_channels == 3 * 8
    assert model.layers[21].conv.in_channels == DEFAULT_WIDTHS[18] + DEFAULT_WIDTHS[8]
    assert YoloV3Tiny(10, widths=list(range(4, 15))).widths == dict(zip(DEFAULT_WIDTHS, range(4, 15)))
    with pytest.raises(ValueError, match=r"names layers \[1\]"):
        YoloV3Tiny(10, widths={1: 8})
    with pytest.raises(ValueError, match="has 3 entries"):
        YoloV3Tiny(10, widths=[1, 2, 3])
    with pytest.raises(ValueError, match="positive"):
        YoloV3Tiny(10, widths={0: 0})


def test_stride_one_maxpool_ignores_cells_outside_the_map_like_darknet():
    x = -1.0 - torch.rand(1, 2, 5, 5)  # all negative: a zero pad would put zeros on the right and bottom
    y = DarknetMaxPool(MaxPool(2, 1))(x)
    padded = torch.nn.functional.pad(x, (0, 1, 0, 1), value=-float("inf"))
    expected = torch.nn.functional.max_pool2d(padded, 2, 1)
    assert y.shape == x.shape and torch.equal(y, expected) and (y < 0).all()


# ---------------------------------------------------------------------------------------------- darknet


def test_cfg_reads_as_yolov3_tiny(tmp_path):
    cfg = read_cfg(_cfg(tmp_path))
    assert cfg.input_size_wh == (416, 416) and cfg.num_classes == 80
    assert cfg.widths == DEFAULT_WIDTHS and cfg.anchors == DEFAULT_ANCHORS
    assert cfg.layers == YoloV3Tiny(80).specs
    assert cfg.lines[0] == _line_of(YOLOV3_TINY_CFG, "[convolutional]")


def test_pruned_cfg_gives_the_narrow_model(tmp_path):
    text = YOLOV3_TINY_CFG.replace("filters=16\n", "filters=12\n").replace("filters=255", "filters=45")
    text = text.replace("classes=80", "classes=10")
    model = read_cfg(_cfg(tmp_path, text)).build()
    assert model.widths[0] == 12 and model.num_classes == 10


@pytest.mark.parametrize("edit, match", [
    (lambda t: t.replace("[upsample]", "[shortcut]"), r":{line}: unknown section \[shortcut\]"),
    (lambda t: t.replace("filters=255", "filters=200", 1), r":{line}: layer 15 is Conv\(filters=200"),
    (lambda t: t.replace("[maxpool]\nsize=2\nstride=1", "[maxpool]\nsize=2\nstride=2"), r":{line}: layer 11 is"),
    (lambda t: t.replace("layers = -1, 8", "layers = -1, 6"), r":{line}: layer 20 is Route"),
    (lambda t: t.replace("activation=leaky", "activation=mish", 1), r":{line}: \[convolutional\] batch_normalize=1"),
    (lambda t: t.replace("pad=1\nfilters=255", "pad=1\ngroups=2\nfilters=255", 1), r":{line}: .*\['groups'\]"),
    (lambda t: t.replace("classes=80", "classes=20", 1), ": the .yolo. sections disagree on classes"),
    (lambda t: t[:t.rindex("[convolutional]")], r": 1 \[yolo\] sections"),
])
def test_cfg_that_is_not_yolov3_tiny_is_refused_naming_file_and_line(tmp_path, edit, match):
    text = edit(YOLOV3_TINY_CFG)
    assert text != YOLOV3_TINY_CFG
    marks = {"shortcut": ("[shortcut]", 1), "layer 15": ("[convolutional]", 10), "layer 11": ("[maxpool]", 6),
             "layer 20": ("[route]", 2), "batch_normalize": ("[convolutional]", 1),
             "groups": ("[convolutional]", 10)}
    line = next((_line_of(text, *mark) for key, mark in marks.items() if key in match), 0)
    path = _cfg(tmp_path, text)
    with pytest.raises(DarknetError, match=re.escape(str(path)) + match.format(line=line)):
        read_cfg(path)


def test_weights_land_in_the_right_tensors(tmp_path):
    cfg_path = _cfg(tmp_path)
    model = read_cfg(cfg_path).build()
    written = _write_darknet_weights(tmp_path / "yolov3-tiny.weights", model)
    header = load_weights(model, tmp_path / "yolov3-tiny.weights")
    assert (header.major, header.minor, header.revision, header.seen) == (0, 2, 5, 123456789012)
    for i in (0, 13, 21):  # first, a 1x1 and the conv after the route
        bn, arrays = model.layers[i].bn, written[i]
        np.testing.assert_array_equal(bn.weight.detach().numpy(), arrays["bn_scale"])
        np.testing.assert_array_equal(bn.bias.detach().numpy(), arrays["bn_bias"])
        np.testing.assert_array_equal(bn.running_mean.numpy(), arrays["bn_mean"])
        np.testing.assert_array_equal(bn.running_var.numpy(), arrays["bn_var"])
        np.testing.assert_array_equal(model.layers[i].conv.weight.detach().numpy(), arrays["weight"])
    for i in (15, 22):
        np.testing.assert_array_equal(model.layers[i].conv.bias.detach().numpy(), written[i]["bias"])
        np.testing.assert_array_equal(model.layers[i].conv.weight.detach().numpy(), written[i]["weight"])


def test_old_weights_header_has_a_32_bit_seen(tmp_path):
    model = YoloV3Tiny(1, widths=[4] * len(DEFAULT_WIDTHS))
    _write_darknet_weights(tmp_path / "old.weights", model, version=(0, 1, 0), seen=64000)
    assert load_weights(model, tmp_path / "old.weights").seen == 64000


@pytest.mark.parametrize("extra_floats, drop_bytes, match", [
    (0, 4, "truncated"), (0, 1, "truncated"), (1, 0, "too long"),
])
def test_weights_of_the_wrong_size_are_refused(tmp_path, extra_floats, drop_bytes, match):
    model = YoloV3Tiny(1, widths=[4] * len(DEFAULT_WIDTHS))
    path = tmp_path / "bad.weights"
    _write_darknet_weights(path, model, extra_floats=extra_floats, drop_bytes=drop_bytes)
    with pytest.raises(DarknetError, match=re.escape(f"{path}: ") + match):
        load_weights(model, path)
    path.write_bytes(b"\0" * 10)
    with pytest.raises(DarknetError, match=re.escape(f"{path}: 10 bytes is too short")):
        load_weights(model, path)


def test_slice_classes_keeps_box_objectness_and_chosen_class_rows(tmp_path):
    cfg_path = _cfg(tmp_path)
    _write_darknet_weights(tmp_path / "w.weights", read_cfg(cfg_path).build(), seed=3)
    coco = load_darknet(cfg_path, tmp_path / "w.weights")
    ours = slice_classes(coco)
    assert ours.num_classes == len(CLASS_NAMES) and not ours.training
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        for big, small in zip(coco(x), ours(x)):
            big = big.view(1, 3, 85, *big.shape[2:])
            expected = torch.cat([big[:, :, :5], big[:, :, [5 + c for c in COCO_IDS]]], dim=2)
            torch.testing.assert_close(small.view(1, 3, 15, *small.shape[2:]), expected, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="distinct indices"):
        slice_classes(coco, [0, 0])


# ---------------------------------------------------------------------------------------------- slimming


def test_bn_l1_penalty_and_global_threshold():
    model = _randomise(YoloV3Tiny(10))
    gammas = torch.cat([b.bn.weight.detach().abs() for _, b in prunable_blocks(model)])
    assert [i for i, _ in prunable_blocks(model)] == list(DEFAULT_WIDTHS)
    penalty = bn_l1_penalty(model)
    torch.testing.assert_close(penalty.detach(), gammas.sum())
    penalty.backward()
    assert torch.equal(model.layers[0].bn.weight.grad, torch.sign(model.layers[0].bn.weight.detach()))
    threshold = global_threshold(model, 0.3)
    assert (gammas < threshold).sum() == int(0.3 * gammas.numel())
    assert global_threshold(model, 0.0) == 0.0
    with pytest.raises(ValueError, match="prune_ratio"):
        global_threshold(model, 1.0)


def test_pruning_channels_with_zero_scale_and_shift_changes_nothing():
    model = _randomise(YoloV3Tiny(10), seed=1)
    gen = torch.Generator().manual_seed(2)
    zeroed = {}
    with torch.no_grad():
        for i, block in prunable_blocks(model):
            n = block.bn.num_features
            idx = torch.randperm(n, generator=gen)[: n // 2]  # half of every layer, layers 8 and 18 included
            block.bn.weight[idx] = 0.0
            block.bn.bias[idx] = 0.0  # BN output 0 -> leaky 0 -> maxpool/upsample/concat 0 -> no contribution
            zeroed[i] = idx
    pruned, kept = prune(model, global_threshold(model, 0.5))
    for i, idx in zeroed.items():
        assert kept[i].numel() == model.widths[i] - idx.numel() == pruned.widths[i]
        assert not set(kept[i].tolist()) & set(idx.tolist())
    assert pruned.layers[21].conv.in_channels == pruned.widths[18] + pruned.widths[8]
    assert count_parameters(pruned) < 0.3 * count_parameters(model)
    assert not pruned.training
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        for before, after in zip(model(x), pruned(x)):
            assert before.shape == after.shape
            torch.testing.assert_close(after, before, rtol=0, atol=1e-4)


def test_prune_keeps_min_channels_per_layer():
    model = _randomise(YoloV3Tiny(2, widths=[8] * len(DEFAULT_WIDTHS)))
    with torch.no_grad():
        model.layers[4].bn.weight.copy_(torch.tensor([0.0, 0.01, 0.9, 0.02, 0.05, 0.03, 0.8, 0.0]))
    pruned, kept = prune(model, threshold=0.7, min_channels=3)
    assert kept[4].tolist() == [2, 4, 6]  # the three largest |gamma|, in channel order
    assert pruned.widths[4] == 3 and pruned.layers[6].conv.in_channels == 3
    with torch.no_grad():
        pruned(torch.rand(1, 3, 64, 64))


def test_prune_keeps_a_fraction_of_every_layer():
    model = _randomise(YoloV3Tiny(2, widths=[16] * len(DEFAULT_WIDTHS)))
    with torch.no_grad():
        for _, block in model.conv_blocks():
            if block.bn is not None:
                block.bn.weight.fill_(0.01)  # every layer below the threshold
        model.layers[4].bn.weight[:10] = 0.9
    pruned, kept = prune(model, threshold=0.5, min_channels=1, min_fraction=0.25)
    assert pruned.widths[4] == 10  # above the threshold: more than the floor
    assert all(w == 4 for i, w in pruned.widths.items() if i != 4)  # the floor: a quarter of 16
    with torch.no_grad():
        pruned(torch.rand(1, 3, 64, 64))
    with pytest.raises(ValueError, match="min_fraction"):
        prune(model, 0.1, min_fraction=1.5)


def test_prune_rounds_widths_up_to_the_channel_multiple_with_the_largest_scales():
    model = _randomise(YoloV3Tiny(2, widths=[16] * len(DEFAULT_WIDTHS)))
    gammas = torch.linspace(0.01, 0.16, 16)[torch.randperm(16, generator=torch.Generator().manual_seed(3))]
    with torch.no_grad():
        model.layers[4].bn.weight.copy_(gammas)
    plain, kept_plain = prune(model, threshold=0.125, min_channels=1)
    rounded, kept = prune(model, threshold=0.125, min_channels=1, channel_multiple=8)
    assert plain.widths[4] == 4 and rounded.widths[4] == 8  # 0.13 to 0.16, then 0.09 to 0.12 added
    assert set(kept_plain[4].tolist()) <= set(kept[4].tolist())
    assert kept[4].tolist() == sorted(torch.topk(gammas, 8).indices.tolist())
    assert all(w % 8 == 0 or w == 16 for w in rounded.widths.values())
    with torch.no_grad():
        rounded(torch.rand(1, 3, 64, 64))
    with pytest.raises(ValueError, match="channel_multiple"):
        prune(model, 0.1, channel_multiple=0)


def test_padding_channels_with_zeros_keeps_the_outputs():
    model = _randomise(YoloV3Tiny(10, widths=[12, 16, 40, 64, 135, 4, 4, 9, 30, 4, 242]), seed=4).eval()
    padded = pad_channels(model, 8).eval()
    assert list(padded.widths.values()) == [16, 16, 40, 64, 136, 8, 8, 16, 32, 8, 248]
    assert padded.layers[21].conv.in_channels == padded.widths[18] + padded.widths[8]
    x = torch.rand(1, 3, 96, 128)
    with torch.no_grad():
        for before, after in zip(model(x), padded(x)):
            torch.testing.assert_close(after, before, rtol=0, atol=1e-4)
    assert pad_channels(padded, 8).widths == padded.widths
    with pytest.raises(ValueError, match="multiple"):
        pad_channels(model, 0)


# ---------------------------------------------------------------------------------------------- export, info


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    model = _randomise(YoloV3Tiny(len(CLASS_NAMES)), seed=4)
    path = tmp_path_factory.mktemp("onnx") / "detector.onnx"
    export_detector(model, path, CLASS_NAMES, (128, 128), version="yolov3-tiny-test-1",
                    training_data_hash="sha256:abc123")
    return model, path


def test_onnx_matches_torch(exported):
    import onnxruntime as ort

    model, path = exported
    x = torch.rand(1, 3, 128, 128)
    with torch.no_grad():
        expected = [h.numpy() for h in model(x)]
    got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"images": x.numpy()})
    assert len(got) == 2
    for g, e in zip(got, expected):
        assert g.shape == e.shape
        np.testing.assert_allclose(g, e, rtol=0, atol=1e-4)


def test_exported_file_loads_in_the_detector_with_its_metadata(exported):
    _, path = exported
    detector = OnnxDetector(path, providers=["CPUExecutionProvider"], conf_threshold=0.01)
    assert detector.meta.as_dict() == {
        "kind": "detector", "classes": list(CLASS_NAMES), "input_size": [128, 128],
        "normalisation": {"scale": 1 / 255, "mean": [0.0, 0.0, 0.0], "std": [1.0, 1.0, 1.0]},
        "anchors": [[list(p) for p in head] for head in DEFAULT_ANCHORS], "strides": [32, 16],
        "version": "yolov3-tiny-test-1"}
    image = np.random.default_rng(0).integers(0, 256, (540, 741, 3), dtype=np.uint8)
    dets = detector.detect(image)
    assert isinstance(dets, Detections) and len(dets) > 0
    assert (dets.boxes_px[:, [0, 2]] >= 0).all() and (dets.boxes_px[:, [0, 2]] <= 740).all()
    assert (dets.boxes_px[:, [1, 3]] >= 0).all() and (dets.boxes_px[:, [1, 3]] <= 539).all()


def test_model_info_reports_metadata_and_parameters(exported):
    model, path = exported
    info = model_info(path)
    assert info["kind"] == "detector" and info["opset"] == 18
    assert info["metadata"]["training_data"] == "sha256:abc123"
    assert info["metadata"]["version"] == "yolov3-tiny-test-1"
    assert info["metadata"]["classes"] == list(CLASS_NAMES)
    assert info["trainable_parameters"] == count_parameters(model) == 8_690_666
    # batch norm folded into the convs: the weights plus one bias per conv output (and a few shape constants)
    folded = sum(b.conv.weight.numel() + b.conv.out_channels for _, b in model.conv_blocks())
    assert folded <= info["parameters"] < folded + 100
    assert info["inputs"] == [{"name": "images", "dtype": "float32", "shape": [1, 3, 128, 128]}]
    assert [o["shape"] for o in info["outputs"]] == [[1, 45, 4, 4], [1, 45, 8, 8]]
    json.dumps(info)  # ready for --json


def test_model_info_refuses_a_file_without_livemap_metadata(tmp_path, exported):
    import onnx

    _, path = exported
    proto = onnx.load(path)
    del proto.metadata_props[:]
    bare = tmp_path / "bare.onnx"
    onnx.save(proto, bare)
    with pytest.raises(ModelError, match=re.escape(f"{bare}: no LiveMap metadata")):
        model_info(bare)
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(ModelError, match="junk.onnx: not an ONNX model"):
        model_info(tmp_path / "junk.onnx")
    with pytest.raises(ModelError, match="does not exist"):
        model_info(tmp_path / "missing.onnx")


def test_export_refuses_inconsistent_arguments(tmp_path):
    model = YoloV3Tiny(2, widths=[4] * len(DEFAULT_WIDTHS))
    with pytest.raises(ValueError, match="3 class names for a model with 2 classes"):
        export_detector(model, tmp_path / "m.onnx", CLASS_NAMES[:3], version="v", training_data_hash="h")
    with pytest.raises(ValueError, match="outside LiveMap's classes"):
        export_detector(model, tmp_path / "m.onnx", ["car", "boat"], version="v", training_data_hash="h")
    with pytest.raises(ValueError, match="divisible"):
        export_detector(model, tmp_path / "m.onnx", ["car", "bus"], (100, 96), version="v", training_data_hash="h")
    assert not list(tmp_path.iterdir())


def test_int8_quantisation_keeps_metadata_and_stays_close(exported, tmp_path):
    """QDQ int8 of the exported detector: it loads as a detector with the same metadata (plus the
    quantisation note), has QuantizeLinear nodes, and its head outputs follow the float model's."""
    import onnx
    import onnxruntime as ort

    from models.quantize import quantize_detector

    _, path = exported
    rng = np.random.default_rng(1)
    images = []
    for i in range(8):
        image = cv2.GaussianBlur(rng.integers(0, 256, (96, 128, 3), dtype=np.uint8), (9, 9), 3)
        images.append(tmp_path / f"calib{i}.png")
        cv2.imwrite(str(images[-1]), image)
    out = quantize_detector(path, tmp_path / "int8.onnx", images)
    proto = onnx.load(out)
    assert any(n.op_type == "QuantizeLinear" for n in proto.graph.node)
    float_det = OnnxDetector(path, providers=["CPUExecutionProvider"])
    int8_det = OnnxDetector(out, providers=["CPUExecutionProvider"])
    assert int8_det.meta.as_dict() == float_det.meta.as_dict()
    assert "int8 QDQ" in int8_det.metadata_props["livemap.quantization"]
    x, _ = float_det.preprocess(cv2.cvtColor(cv2.imread(str(images[0])), cv2.COLOR_BGR2RGB))
    run = lambda p: ort.InferenceSession(str(p), providers=["CPUExecutionProvider"]).run(None, {"images": x})
    for f, q in zip(run(path), run(out)):
        assert np.corrcoef(f.ravel(), q.ravel())[0, 1] > 0.9
