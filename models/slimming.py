"""Network slimming (Liu et al., ICCV 2017), the paper's pruning: sparsity training, channel pruning, fine-tune.

1. Train with ``loss + lambda * bn_l1_penalty(model)``: an L1 penalty on the batch-norm scales (gamma) drives
   the scales of unneeded channels towards zero. Under Adam(W) that term barely works: Adam divides each
   gradient by its running size, so the penalty moves a scale by about the learning rate whatever lambda is
   (measured: 4 epochs at lr 1e-4 from the COCO model left mean |gamma| at 2.497 of 2.504, none below 0.05).
   The proximal alternative (``soft_threshold_``, ``models.train_detector``'s ``sparsity_gamma_lr``) updates
   the scales by plain SGD on the task loss and then shrinks each by ``lr * lambda`` (ISTA): exact L1,
   independent of the adaptive optimizer that trains the other weights.
2. ``global_threshold`` picks one threshold over all prunable layers from the sorted ``|gamma|``, and
   ``prune`` removes the channels below it: a new, narrower ``YoloV3Tiny`` gets the kept weights.
3. Fine-tune, and repeat 1-3 while the accuracy allows.

Prunable: every conv with batch norm (the heads' outputs are the predictions and stay). A removed channel
carried ``leaky(gamma * x_hat + beta)``, about ``leaky(beta)`` once gamma is near zero; it is dropped, not
folded into the next layer (fine-tuning recovers the small shift), so pruning is exact when gamma and beta of
every removed channel are zero. The channel bookkeeping follows darknet's routes: the concatenation before
layer 21 holds the upsampled layer 18 then layer 8, so layer 21 keeps the input channels of both.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from models.yolo import HEAD_CONVS, IN_CHANNELS, Conv, ConvBlock, Route, YoloV3Tiny

IMAGE = -1  # the source index of the network input's channels


def prunable_blocks(model: YoloV3Tiny) -> list[tuple[int, ConvBlock]]:
    """``(layer index, block)`` of every conv whose output channels may be pruned (those with batch norm)."""
    return [(i, b) for i, b in model.conv_blocks() if b.bn is not None and i not in HEAD_CONVS]


def bn_l1_penalty(model: YoloV3Tiny) -> torch.Tensor:
    """Sum of ``|gamma|`` over the prunable batch norms (differentiable; scale it by lambda in the loss)."""
    return torch.stack([b.bn.weight.abs().sum() for _, b in prunable_blocks(model)]).sum()  # type: ignore[union-attr]


def bn_scales(model: YoloV3Tiny) -> list[torch.nn.Parameter]:
    """The prunable batch norms' scale parameters (gamma), in layer order."""
    return [b.bn.weight for _, b in prunable_blocks(model)]  # type: ignore[union-attr]


def soft_threshold_(params: list[torch.Tensor], threshold: float) -> None:
    """The L1 proximal step in place: ``p <- sign(p) * max(|p| - threshold, 0)``; zero stays zero."""
    if not threshold >= 0:
        raise ValueError(f"threshold must be >= 0, got {threshold}")
    with torch.no_grad():
        for p in params:
            p.copy_(p.sign() * (p.abs() - threshold).clamp_min(0.0))


def abs_gammas(model: YoloV3Tiny) -> dict[int, torch.Tensor]:
    return {i: b.bn.weight.detach().abs() for i, b in prunable_blocks(model)}  # type: ignore[union-attr]


def global_threshold(model: YoloV3Tiny, prune_ratio: float) -> float:
    """The ``|gamma|`` below which ``prune_ratio`` of all prunable channels lie (ties may prune fewer)."""
    if not 0.0 <= prune_ratio < 1.0:
        raise ValueError(f"prune_ratio must be in [0, 1), got {prune_ratio}")
    ordered = torch.sort(torch.cat(list(abs_gammas(model).values()))).values
    return float(ordered[int(prune_ratio * ordered.numel())]) if prune_ratio > 0 else 0.0


def input_sources(model: YoloV3Tiny) -> dict[int, list[tuple[int, int]]]:
    """For each conv (by layer index), where its input channels come from, in order: ``(source conv layer or
    IMAGE, channels)``. Pooling and upsampling pass channels through; a route concatenates its layers'."""
    sources: list[list[tuple[int, int]]] = []  # per layer: the provenance of its output channels
    inputs: dict[int, list[tuple[int, int]]] = {}
    for i, spec in enumerate(model.specs):
        prev = sources[-1] if sources else [(IMAGE, IN_CHANNELS)]
        if isinstance(spec, Conv):
            inputs[i] = prev
            sources.append([(i, spec.filters)])
        elif isinstance(spec, Route):
            sources.append([seg for j in spec.layers for seg in sources[j]])
        else:
            sources.append(prev)
    return inputs


def prune(model: YoloV3Tiny, threshold: float, min_channels: int = 4, channel_multiple: int = 1,
          min_fraction: float = 0.0) -> tuple[YoloV3Tiny, dict[int, torch.Tensor]]:
    """A new model without the channels whose ``|gamma| < threshold``; each prunable layer keeps at least
    ``min_channels`` and ``min_fraction`` of its channels, and a multiple of ``channel_multiple`` (or all it
    has), adding its largest remaining scales. Returns it and, per prunable layer index, the kept channel
    indices (in channel order).

    ``min_fraction`` keeps one global threshold from emptying a whole path: at 5% of the parameters it left
    the stride-32 branch (the head with the large anchors: buses, near trucks) 4 channels wide, and the
    pruned model stopped finding buses (``models/CHANGELOG.md``).

    ``channel_multiple`` 8 suits CPU runtimes: onnxruntime computes convolutions in blocks of 8 or 16
    channels (NCHWc), and a width off the block pays for padding and layout reorders (measured in
    ``models/CHANGELOG.md``)."""
    if min_channels < 1 or channel_multiple < 1:
        raise ValueError(f"min_channels and channel_multiple must be at least 1, got {min_channels}, "
                         f"{channel_multiple}")
    if not 0.0 <= min_fraction <= 1.0:
        raise ValueError(f"min_fraction must be within [0, 1], got {min_fraction}")
    kept: dict[int, torch.Tensor] = {}
    for i, gamma in abs_gammas(model).items():
        floor = max(min_channels, math.ceil(min_fraction * gamma.numel() - 1e-9))  # 0.15 * 20 is 3.0000000000000004
        count = max(int((gamma >= threshold).sum()), min(floor, gamma.numel()))
        count = min(-(-count // channel_multiple) * channel_multiple, gamma.numel())
        # the ``count`` largest scales: exactly the channels at or above the threshold when nothing is added
        kept[i] = torch.sort(torch.topk(gamma, count).indices).values
    return keep_channels(model, kept), kept


def prune_to_widths(model: YoloV3Tiny, widths: Sequence[int]) -> tuple[YoloV3Tiny, dict[int, torch.Tensor]]:
    """A new model of these widths (one per prunable layer, at most its channels): each layer keeps its
    ``widths[k]`` largest ``|gamma|``. For a width allocation chosen by hand (latency, a path kept wide),
    where one global threshold would spend the budget elsewhere (``models/CHANGELOG.md``)."""
    scales = abs_gammas(model)
    if len(widths) != len(scales):
        raise ValueError(f"need {len(scales)} widths, one per prunable layer; got {len(widths)}")
    kept: dict[int, torch.Tensor] = {}
    for (i, gamma), width in zip(scales.items(), widths):
        if not 1 <= width <= gamma.numel():
            raise ValueError(f"width {width} of layer {i}: must be within 1..{gamma.numel()}")
        kept[i] = torch.sort(torch.topk(gamma, int(width)).indices).values
    return keep_channels(model, kept), kept


def keep_channels(model: YoloV3Tiny, kept: dict[int, torch.Tensor]) -> YoloV3Tiny:
    """Channel surgery: a new model keeping, per prunable layer index, the ``kept`` output channels (in channel
    order) and the matching input channels of every layer that reads them."""
    new = YoloV3Tiny(model.num_classes, {i: int(k.numel()) for i, k in kept.items()}, model.anchors)
    sources = input_sources(model)

    def kept_of(layer: int, channels: int) -> torch.Tensor:
        return kept[layer] if layer in kept else torch.arange(channels)

    with torch.no_grad():
        for (i, old), (_, dst) in zip(model.conv_blocks(), new.conv_blocks()):
            offsets = torch.cumsum(torch.tensor([0] + [n for _, n in sources[i]]), 0)
            in_idx = torch.cat([kept_of(src, n) + offsets[k] for k, (src, n) in enumerate(sources[i])])
            out_idx = kept_of(i, old.conv.out_channels)
            dst.conv.weight.copy_(old.conv.weight[out_idx][:, in_idx])
            if old.conv.bias is not None:
                dst.conv.bias.copy_(old.conv.bias[out_idx])
            if old.bn is not None:
                for name in ("weight", "bias", "running_mean", "running_var"):
                    getattr(dst.bn, name).copy_(getattr(old.bn, name)[out_idx])
                dst.bn.num_batches_tracked.copy_(old.bn.num_batches_tracked)
    return new.train(model.training)


def pad_channels(model: YoloV3Tiny, multiple: int) -> YoloV3Tiny:
    """The same function with every prunable layer widened to a multiple of ``multiple`` by channels that are
    exactly zero (zero weights in and out, batch-norm scale and shift 0), so ``leaky(0) = 0`` flows through
    pooling, upsampling and the route unchanged. For CPU runtimes that compute convolutions in blocks of 8
    or 16 channels (onnxruntime's NCHWc): a width off the block costs padding and layout reorders at run
    time, which this pays once in the file instead (``models/CHANGELOG.md`` measures it)."""
    if multiple < 1:
        raise ValueError(f"multiple must be at least 1, got {multiple}")
    widths = {i: -(-b.conv.out_channels // multiple) * multiple for i, b in prunable_blocks(model)}
    new = YoloV3Tiny(model.num_classes, widths, model.anchors)
    old_sources, new_sources = input_sources(model), input_sources(new)
    with torch.no_grad():
        for (i, old), (_, dst) in zip(model.conv_blocks(), new.conv_blocks()):
            out = old.conv.out_channels
            old_at = torch.cumsum(torch.tensor([0] + [n for _, n in old_sources[i]]), 0).tolist()
            new_at = torch.cumsum(torch.tensor([0] + [n for _, n in new_sources[i]]), 0).tolist()
            dst.conv.weight.zero_()
            for k, (_, n) in enumerate(old_sources[i]):  # each source's channels, then its zero padding
                dst.conv.weight[:out, new_at[k]:new_at[k] + n] = old.conv.weight[:, old_at[k]:old_at[k] + n]
            if old.conv.bias is not None:
                dst.conv.bias.zero_()
                dst.conv.bias[:out] = old.conv.bias
            if old.bn is not None:
                dst.bn.weight.zero_()
                dst.bn.bias.zero_()
                dst.bn.running_mean.zero_()
                dst.bn.running_var.fill_(1.0)
                for name in ("weight", "bias", "running_mean", "running_var"):
                    getattr(dst.bn, name)[:out] = getattr(old.bn, name)
                dst.bn.num_batches_tracked.copy_(old.bn.num_batches_tracked)
    return new.train(model.training)
