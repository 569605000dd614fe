"""Darknet interop: read a yolov3-tiny ``.cfg``, load a ``.weights`` file, cut COCO's 80 classes to ours.

Only the sections yolov3-tiny uses are understood ([net], [convolutional], [maxpool], [route], [upsample],
[yolo]); a cfg is accepted when it is yolov3-tiny with any class count, anchors and (pruned) widths, so it
maps onto ``models.yolo.YoloV3Tiny`` layer for layer. Every error names the file, and for a cfg the line.

``.weights`` layout (darknet ``parser.c``, little-endian): int32 major, minor, revision; ``seen`` images as
int64 when ``major * 10 + minor >= 2`` (and both < 1000), else int32; then float32, for each conv in layer
order: batch-norm shifts (darknet's "biases"), scales, running means, running variances (with
batch_normalize), or the conv biases (without), then the weights ``(out, in, k, k)`` in C order.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from livemap.classes import COCO_IDS
from models.yolo import (DEFAULT_WIDTHS, HEAD_CONVS, IN_CHANNELS, Anchors, Conv, Layer, MaxPool, Route, Upsample,
                         Yolo, YoloV3Tiny, darknet_layers)

SECTION_ALIASES: dict[str, str] = {"net": "net", "network": "net", "convolutional": "convolutional",
                                   "conv": "convolutional", "maxpool": "maxpool", "max": "maxpool",
                                   "route": "route", "upsample": "upsample", "yolo": "yolo"}
# Keys a layer section may have; [net] and [yolo] also carry training-only keys, which are ignored.
LAYER_KEYS: dict[str, frozenset[str]] = {
    "convolutional": frozenset({"batch_normalize", "filters", "size", "stride", "pad", "activation"}),
    "maxpool": frozenset({"size", "stride"}),
    "route": frozenset({"layers"}),
    "upsample": frozenset({"stride"}),
}
HEADER_INT32S = 3
COCO_CLASSES = 80


class DarknetError(ValueError):
    """A darknet cfg or weights file that is malformed or not yolov3-tiny; the message names the file."""


@dataclass(frozen=True)
class Section:
    name: str  # canonical name (SECTION_ALIASES' values)
    options: dict[str, str]
    line: int  # 1-based line of the ``[name]`` header


@dataclass(frozen=True)
class DarknetCfg:
    """A parsed and checked yolov3-tiny cfg: what ``YoloV3Tiny`` needs, plus the input size of [net]."""

    path: Path
    input_size_wh: tuple[int, int]
    num_classes: int
    widths: dict[int, int]
    anchors: Anchors
    layers: tuple[Layer, ...]
    lines: tuple[int, ...]  # cfg line of each layer's section

    def build(self) -> YoloV3Tiny:
        return YoloV3Tiny(self.num_classes, self.widths, self.anchors)


@dataclass(frozen=True)
class WeightsHeader:
    major: int
    minor: int
    revision: int
    seen: int  # images seen in training


# ---------------------------------------------------------------------------------------------- cfg


def parse_sections(path: Path | str) -> list[Section]:
    """The sections of a cfg file, in order (darknet syntax: ``[name]``, ``key=value``, ``#``/``;`` comments)."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DarknetError(f"{path}: cannot read darknet cfg ({exc})") from None
    sections: list[Section] = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("["):
            if not line.endswith("]"):
                raise DarknetError(f"{path}:{number}: malformed section header {line!r}")
            name = line[1:-1].strip().lower()
            if name not in SECTION_ALIASES:
                raise DarknetError(f"{path}:{number}: unknown section [{name}]; yolov3-tiny uses only "
                                   "[net], [convolutional], [maxpool], [route], [upsample], [yolo]")
            sections.append(Section(SECTION_ALIASES[name], {}, number))
            continue
        key, sep, value = line.partition("=")
        key = key.strip()
        if not sep or not key:
            raise DarknetError(f"{path}:{number}: expected key=value, got {line!r}")
        if not sections:
            raise DarknetError(f"{path}:{number}: {key!r} before the first section")
        if key in sections[-1].options:
            raise DarknetError(f"{path}:{number}: {key!r} given twice in [{sections[-1].name}]")
        sections[-1].options[key] = value.strip()
    if not sections or sections[0].name != "net":
        raise DarknetError(f"{path}: a darknet cfg starts with a [net] section")
    return sections


class _Options:
    """Typed reads of one section's options, with errors naming the file and the line."""

    def __init__(self, path: Path, section: Section):
        self.path, self.section = path, section

    def error(self, why: str) -> DarknetError:
        return DarknetError(f"{self.path}:{self.section.line}: [{self.section.name}] {why}")

    def numbers(self, key: str, default: int | None = None, cast: type = int) -> list:
        """A comma-separated list (``cast`` each), ``[default]`` when absent; absent without a default: error."""
        value = self.section.options.get(key)
        if value is None:
            if default is None:
                raise self.error(f"needs {key!r}")
            return [default]
        try:
            return [cast(v) for v in value.split(",") if v.strip()]
        except ValueError:
            raise self.error(f"{key}={value!r} is not a list of {cast.__name__}s") from None

    def integer(self, key: str, default: int | None = None) -> int:
        values = self.numbers(key, default)
        if len(values) != 1:
            raise self.error(f"{key} must be one integer, got {self.section.options[key]!r}")
        return values[0]


def read_cfg(path: Path | str) -> DarknetCfg:
    """Parse a darknet cfg and check that it is yolov3-tiny (any classes, anchors and widths)."""
    path = Path(path)
    sections = parse_sections(path)
    net = _Options(path, sections[0])
    width, height = net.integer("width"), net.integer("height")
    channels = net.integer("channels", IN_CHANNELS)
    if channels != IN_CHANNELS:
        raise net.error(f"channels={channels}; LiveMap's detector takes {IN_CHANNELS} (RGB)")

    layers: list[Layer] = []
    lines: list[int] = []
    heads: list[tuple[int, tuple[tuple[float, float], ...]]] = []  # (classes, anchors) per [yolo]
    for section in sections[1:]:
        opts = _Options(path, section)
        if section.name == "net":
            raise opts.error("only the first section may be [net]")
        unknown = sorted(set(section.options) - LAYER_KEYS.get(section.name, set(section.options)))
        if unknown:
            raise opts.error(f"has options {unknown} that yolov3-tiny does not use")
        layers.append(_layer(opts, len(layers), heads))
        lines.append(section.line)

    if len(heads) != len(HEAD_CONVS):
        raise DarknetError(f"{path}: {len(heads)} [yolo] sections; yolov3-tiny has {len(HEAD_CONVS)}")
    classes = {c for c, _ in heads}
    if len(classes) != 1:
        raise DarknetError(f"{path}: the [yolo] sections disagree on classes ({sorted(classes)})")
    num_classes = classes.pop()
    anchors: Anchors = tuple(a for _, a in heads)
    widths = {i: layers[i].filters for i in DEFAULT_WIDTHS  # type: ignore[union-attr]
              if i < len(layers) and isinstance(layers[i], Conv)}
    expected = darknet_layers(num_classes, {**DEFAULT_WIDTHS, **widths}, [len(a) for a in anchors])
    for i, (got, want) in enumerate(zip(layers, expected)):
        if got != want:
            raise DarknetError(f"{path}:{lines[i]}: layer {i} is {got}; yolov3-tiny has {want} there")
    if len(layers) != len(expected):
        raise DarknetError(f"{path}: {len(layers)} layers; yolov3-tiny has {len(expected)}")
    return DarknetCfg(path, (width, height), num_classes, widths, anchors, tuple(layers), tuple(lines))


def _layer(opts: _Options, index: int, heads: list[tuple[int, tuple[tuple[float, float], ...]]]) -> Layer:
    """One layer from its section (``index``: its darknet layer index); a [yolo] appends to ``heads``."""
    name = opts.section.name
    if name == "convolutional":
        bn = opts.integer("batch_normalize", 0)
        activation = opts.section.options.get("activation", "logistic")
        if (bn, activation) not in ((1, "leaky"), (0, "linear")):
            raise opts.error(f"batch_normalize={bn} with activation={activation}; yolov3-tiny has leaky convs "
                             "with batch norm and linear heads without")
        if opts.integer("stride", 1) != 1 or opts.integer("pad", 0) != 1:
            raise opts.error("yolov3-tiny's convs have stride=1 and pad=1")
        filters, size = opts.integer("filters", 1), opts.integer("size", 1)
        if filters < 1 or size < 1 or size % 2 == 0:
            raise opts.error(f"filters={filters}, size={size}: need filters >= 1 and an odd size")
        return Conv(filters, size, bool(bn))
    if name == "maxpool":
        stride = opts.integer("stride", 1)
        return MaxPool(opts.integer("size", stride), stride)
    if name == "upsample":
        return Upsample(opts.integer("stride", 2))
    if name == "route":
        refs = [r + index if r < 0 else r for r in opts.numbers("layers")]
        if not refs or not all(0 <= r < index for r in refs):
            raise opts.error(f"layers={opts.section.options['layers']!r} must name earlier layers")
        return Route(tuple(refs))
    # yolo
    mask, values = opts.numbers("mask"), opts.numbers("anchors", cast=float)
    num, classes = opts.integer("num", len(values) // 2), opts.integer("classes")
    if len(values) != 2 * num or not all(0 <= m < num for m in mask) or classes < 1:
        raise opts.error(f"needs classes >= 1, num={num} anchors as w,h pairs and mask indices below num")
    pairs = [(values[2 * m], values[2 * m + 1]) for m in mask]
    heads.append((classes, tuple(pairs)))
    return Yolo()


# ---------------------------------------------------------------------------------------------- weights


def load_weights(model: YoloV3Tiny, path: Path | str) -> WeightsHeader:
    """Load a darknet ``.weights`` file into ``model`` (which must match the cfg it was trained with)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DarknetError(f"{path}: cannot read darknet weights ({exc})") from None
    if len(data) < 4 * HEADER_INT32S:
        raise DarknetError(f"{path}: {len(data)} bytes is too short for a darknet weights header")
    major, minor, revision = (int(v) for v in np.frombuffer(data, "<i4", HEADER_INT32S))
    wide_seen = major * 10 + minor >= 2 and major < 1000 and minor < 1000
    seen_dtype = "<i8" if wide_seen else "<i4"
    offset = 4 * HEADER_INT32S + np.dtype(seen_dtype).itemsize
    if len(data) < offset:
        raise DarknetError(f"{path}: truncated in the header ({len(data)} bytes)")
    seen = int(np.frombuffer(data, seen_dtype, 1, 4 * HEADER_INT32S)[0])

    targets = _weight_tensors(model)
    needed = sum(t.numel() for t in targets)
    have, rest = divmod(len(data) - offset, 4)
    if have != needed or rest:
        what = "truncated" if have < needed else "too long"
        raise DarknetError(f"{path}: {what}: {len(data) - offset} bytes of parameters after the header, the model "
                           f"(yolov3-tiny, {model.num_classes} classes, widths {list(model.widths.values())}) needs "
                           f"{4 * needed}; is it the weights of this cfg?")
    values = torch.from_numpy(np.frombuffer(data, "<f4", needed, offset).astype(np.float32))
    with torch.no_grad():
        for target, chunk in zip(targets, torch.split(values, [t.numel() for t in targets])):
            target.copy_(chunk.view_as(target))
    return WeightsHeader(major, minor, revision, seen)


def _weight_tensors(model: YoloV3Tiny) -> list[torch.Tensor]:
    """The model's tensors in the order a darknet weights file stores them."""
    tensors: list[torch.Tensor] = []
    for _, block in model.conv_blocks():
        if block.bn is not None:
            tensors += [block.bn.bias, block.bn.weight, block.bn.running_mean, block.bn.running_var]
        else:
            tensors.append(block.conv.bias)
        tensors.append(block.conv.weight)
    return tensors


def load_darknet(cfg_path: Path | str, weights_path: Path | str) -> YoloV3Tiny:
    """A model built from a cfg with its weights loaded, in eval mode."""
    model = read_cfg(cfg_path).build()
    load_weights(model, weights_path)
    return model.eval()


# ---------------------------------------------------------------------------------------------- classes


def slice_classes(model: YoloV3Tiny, class_ids: Sequence[int] = COCO_IDS) -> YoloV3Tiny:
    """A copy of ``model`` predicting only ``class_ids`` (indices into its classes, in the new order):
    each head keeps, per anchor, tx, ty, tw, th, objectness and the chosen class rows. The default takes
    COCO's 80 to LiveMap's ten (``livemap.classes.COCO_IDS``)."""
    ids = [int(c) for c in class_ids]
    if not ids or len(set(ids)) != len(ids) or not all(0 <= c < model.num_classes for c in ids):
        raise ValueError(f"class_ids must be distinct indices below the model's {model.num_classes} classes, "
                         f"got {ids}")
    old_out = 5 + model.num_classes
    state = model.state_dict()
    for i, anchors in zip(HEAD_CONVS, model.anchors):
        keep = [0, 1, 2, 3, 4] + [5 + c for c in ids]  # tx, ty, tw, th, objectness, classes
        rows = torch.tensor([a * old_out + k for a in range(len(anchors)) for k in keep])
        for name in ("weight", "bias"):
            key = f"layers.{i}.conv.{name}"
            state[key] = state[key][rows]
    new = YoloV3Tiny(len(ids), model.widths, model.anchors)
    new.load_state_dict(state)
    return new.train(model.training)
