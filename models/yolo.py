"""YOLOv3-tiny (darknet's ``yolov3-tiny.cfg``) in torch, with every channel width a constructor argument.

The network is a list of darknet layers (``LAYERS``: conv, maxpool, route, upsample, yolo) so that layer
``k`` here is layer ``k`` of the cfg: the darknet importer (``models.darknet``) and network slimming
(``models.slimming``) walk the same list. A pruned model is the same class with smaller ``widths``.

Counts for the default widths (``count_parameters``, ``conv_macs``; see ``tests/test_models_yolo.py``):

* 80 classes: 8,852,366 trainable parameters (conv weights and biases, batch-norm scales and shifts; the
  batch-norm running statistics add 6,368 buffers). Ultralytics reports the same 8.85M.
* 10 classes: 8,690,666, the paper's "8.69M" (it counts the model after the class cut, before pruning).
* Convolution multiply-adds at 416 x 416: 2,782,480,896 for 80 classes (darknet's site gives 5.56 billion
  FLOPs, two per multiply-add), 2,727,968,256 for 10 classes.

Darknet's last maxpool (size 2, stride 1) keeps the 13 x 13 map 13 x 13 by letting the window run off the
right and bottom edges, where it ignores the missing cells (pads with -inf). ``DarknetMaxPool`` does exactly
that with a padded ``max_pool2d`` (its padding is -inf) and a slice, plain ONNX MaxPool + Slice; a zero pad
(ultralytics' ``ZeroPad2d((0, 1, 0, 1))``) would differ there wherever the activations are negative, which
leaky ReLU allows.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence, Union

import torch
import torch.nn.functional as F
from torch import nn

Anchors = tuple[tuple[tuple[float, float], ...], ...]  # per head, per anchor (w, h) in input pixels

# darknet yolov3-tiny.cfg: one anchor list, the stride-32 head uses mask 3,4,5 and the stride-16 head 0,1,2.
DARKNET_ANCHORS: tuple[tuple[int, int], ...] = ((10, 14), (23, 27), (37, 58), (81, 82), (135, 169), (344, 319))
DARKNET_MASKS: tuple[tuple[int, ...], ...] = ((3, 4, 5), (0, 1, 2))
DEFAULT_ANCHORS: Anchors = tuple(tuple((float(DARKNET_ANCHORS[i][0]), float(DARKNET_ANCHORS[i][1])) for i in m)
                                 for m in DARKNET_MASKS)
LEAKY_SLOPE = 0.1
IN_CHANNELS = 3
MAX_STRIDE = 32  # input sides must be multiples of it


@dataclass(frozen=True)
class Conv:
    """A darknet [convolutional] layer: batch norm + leaky ReLU, or (a head) bias + linear."""

    filters: int
    size: int
    batch_normalize: bool = True


@dataclass(frozen=True)
class MaxPool:
    size: int
    stride: int


@dataclass(frozen=True)
class Route:
    """Concatenate earlier layers' outputs (absolute layer indices, in channel order)."""

    layers: tuple[int, ...]


@dataclass(frozen=True)
class Upsample:
    stride: int


@dataclass(frozen=True)
class Yolo:
    """A detection head: the previous layer's output is one of the model's outputs, in layer order."""


Layer = Union[Conv, MaxPool, Route, Upsample, Yolo]

# Output widths of the batch-normalised convs, by darknet layer index (the heads' widths follow the classes).
DEFAULT_WIDTHS: dict[int, int] = {0: 16, 2: 32, 4: 64, 6: 128, 8: 256, 10: 512, 12: 1024, 13: 256, 14: 512,
                                  18: 128, 21: 256}
HEAD_CONVS: tuple[int, ...] = (15, 22)  # the 1x1 linear convs, one per head, in head order


def darknet_layers(num_classes: int, widths: Mapping[int, int], num_anchors: Sequence[int] = (3, 3)) -> list[Layer]:
    """The yolov3-tiny layer list with the given widths (``widths`` must name every key of DEFAULT_WIDTHS)."""
    w = widths
    head_filters = [a * (5 + num_classes) for a in num_anchors]
    return [
        Conv(w[0], 3), MaxPool(2, 2),                     # 0, 1
        Conv(w[2], 3), MaxPool(2, 2),                     # 2, 3
        Conv(w[4], 3), MaxPool(2, 2),                     # 4, 5
        Conv(w[6], 3), MaxPool(2, 2),                     # 6, 7
        Conv(w[8], 3), MaxPool(2, 2),                     # 8, 9
        Conv(w[10], 3), MaxPool(2, 1),                    # 10, 11
        Conv(w[12], 3), Conv(w[13], 1), Conv(w[14], 3),   # 12, 13, 14
        Conv(head_filters[0], 1, batch_normalize=False),  # 15
        Yolo(),                                           # 16
        Route((13,)),                                     # 17
        Conv(w[18], 1), Upsample(2),                      # 18, 19
        Route((19, 8)),                                   # 20
        Conv(w[21], 3),                                   # 21
        Conv(head_filters[1], 1, batch_normalize=False),  # 22
        Yolo(),                                           # 23
    ]


def resolve_widths(widths: Mapping[int, int] | Sequence[int] | None) -> dict[int, int]:
    """Widths as a full ``{layer index: channels}``: a mapping overrides darknet's defaults (unknown layer
    indices refused), a sequence gives all eleven in layer order."""
    if widths is None:
        return dict(DEFAULT_WIDTHS)
    if isinstance(widths, Mapping):
        unknown = sorted(set(widths) - set(DEFAULT_WIDTHS))
        if unknown:
            raise ValueError(f"widths names layers {unknown}; the batch-normalised convs are {list(DEFAULT_WIDTHS)}")
        resolved = {**DEFAULT_WIDTHS, **{int(k): v for k, v in widths.items()}}
    else:
        if len(widths) != len(DEFAULT_WIDTHS):
            raise ValueError(f"widths has {len(widths)} entries; yolov3-tiny has {len(DEFAULT_WIDTHS)} "
                             f"batch-normalised convs (layers {list(DEFAULT_WIDTHS)})")
        resolved = dict(zip(DEFAULT_WIDTHS, widths))
    bad = {k: v for k, v in resolved.items() if isinstance(v, bool) or not isinstance(v, int) or v < 1}
    if bad:
        raise ValueError(f"widths must be positive integers, got {bad}")
    return resolved


class ConvBlock(nn.Module):
    """Conv2d ('same' padding) + BatchNorm2d + LeakyReLU(0.1), or Conv2d with bias for a head."""

    def __init__(self, in_channels: int, spec: Conv):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, spec.filters, spec.size, padding=spec.size // 2,
                              bias=not spec.batch_normalize)
        self.bn = nn.BatchNorm2d(spec.filters) if spec.batch_normalize else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv(x)
        return F.leaky_relu(self.bn(x), LEAKY_SLOPE) if self.bn is not None else x


class DarknetMaxPool(nn.Module):
    """Darknet's maxpool; stride 1 keeps the size, windows starting ``(size - 1) // 2`` cells before each
    output cell and ignoring cells outside the map (see the module doc)."""

    def __init__(self, spec: MaxPool):
        super().__init__()
        self.size, self.stride = spec.size, spec.stride

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.stride != 1:
            return F.max_pool2d(x, self.size, self.stride)
        h, w = x.shape[-2:]
        pad = self.size // 2  # torch pads both sides with -inf; drop the outputs darknet does not have
        start = pad - (self.size - 1) // 2
        return F.max_pool2d(x, self.size, 1, padding=pad)[..., start:start + h, start:start + w]


class YoloV3Tiny(nn.Module):
    """YOLOv3-tiny returning the raw head maps, stride 32 first: ``(1, A * (5 + C), H / s, W / s)`` each,
    channels tx, ty, tw, th, objectness, classes per anchor (what ``livemap.detection.OnnxDetector`` decodes).

    ``widths`` (see ``resolve_widths``) sets the batch-normalised convs' output channels; ``anchors`` are per
    head ``(w, h)`` in input pixels.
    """

    def __init__(self, num_classes: int = 10, widths: Mapping[int, int] | Sequence[int] | None = None,
                 anchors: Anchors = DEFAULT_ANCHORS):
        super().__init__()
        if isinstance(num_classes, bool) or not isinstance(num_classes, int) or num_classes < 1:
            raise ValueError(f"num_classes must be a positive integer, got {num_classes!r}")
        anchors = tuple(tuple((float(w), float(h)) for w, h in head) for head in anchors)
        if len(anchors) != len(HEAD_CONVS) or not all(anchors):
            raise ValueError(f"anchors must give {len(HEAD_CONVS)} non-empty per-head lists, got {anchors}")
        self.num_classes = num_classes
        self.widths = resolve_widths(widths)
        self.anchors: Anchors = anchors
        self.specs: tuple[Layer, ...] = tuple(darknet_layers(num_classes, self.widths, [len(a) for a in anchors]))
        self.strides: tuple[int, ...] = tuple(s for s, spec in zip(layer_strides(self.specs), self.specs)
                                              if isinstance(spec, Yolo))

        channels: list[int] = []  # output channels of each layer so far
        modules: list[nn.Module] = []
        for spec in self.specs:
            prev = channels[-1] if channels else IN_CHANNELS
            if isinstance(spec, Conv):
                modules.append(ConvBlock(prev, spec))
                channels.append(spec.filters)
            elif isinstance(spec, MaxPool):
                modules.append(DarknetMaxPool(spec))
                channels.append(prev)
            elif isinstance(spec, Upsample):
                modules.append(nn.Upsample(scale_factor=spec.stride, mode="nearest"))
                channels.append(prev)
            elif isinstance(spec, Route):
                modules.append(nn.Identity())
                channels.append(sum(channels[i] for i in spec.layers))
            else:
                modules.append(nn.Identity())
                channels.append(prev)
        self.layers = nn.ModuleList(modules)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        outputs: list[torch.Tensor] = []
        heads: list[torch.Tensor] = []
        for spec, module in zip(self.specs, self.layers):
            if isinstance(spec, Route):
                x = torch.cat([outputs[i] for i in spec.layers], dim=1)
            elif isinstance(spec, Yolo):
                heads.append(x)
            else:
                x = module(x)
            outputs.append(x)
        return tuple(heads)

    def conv_blocks(self) -> list[tuple[int, ConvBlock]]:
        """``(layer index, block)`` of every conv in darknet order (the order of a ``.weights`` file)."""
        return [(i, m) for i, m in enumerate(self.layers) if isinstance(m, ConvBlock)]


def count_parameters(model: nn.Module) -> int:
    """Trainable parameters (what papers and ultralytics report; batch-norm running stats are buffers)."""
    return sum(p.numel() for p in model.parameters())


def layer_strides(specs: Sequence[Layer]) -> list[int]:
    """Each layer's output stride (input pixels per output cell): the maxpools divide, upsampling multiplies."""
    strides: list[int] = []
    for spec in specs:
        prev = strides[-1] if strides else 1
        if isinstance(spec, MaxPool):
            prev *= spec.stride
        elif isinstance(spec, Upsample):
            prev //= spec.stride
        elif isinstance(spec, Route):
            prev = strides[spec.layers[0]]
        strides.append(prev)
    return strides


def conv_macs(model: YoloV3Tiny, input_size_wh: tuple[int, int] = (416, 416)) -> int:
    """Multiply-adds of all convolutions for one image (``out_h * out_w * out_c * in_c * k * k`` summed);
    darknet's "BFLOPs" is twice this. Pooling, batch norm and activations are left out (they are tiny)."""
    w, h = input_size_wh
    if w % MAX_STRIDE or h % MAX_STRIDE:
        raise ValueError(f"input size {input_size_wh} must be a multiple of {MAX_STRIDE} on both sides")
    strides = layer_strides(model.specs)
    return sum((h // s) * (w // s) * block.conv.out_channels * block.conv.in_channels * block.conv.kernel_size[0]
               * block.conv.kernel_size[1] for i, block in model.conv_blocks() for s in [strides[i]])
