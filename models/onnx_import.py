"""Rebuild a trainable ``YoloV3Tiny`` from a detector ONNX file that ``models.export`` wrote.

The shipped ``models/detector.onnx`` is all a user (or a new machine) has of a trained detector: the
checkpoints stay where it was trained. This lets it be fine-tuned further (``models.train_detector --weights
models/detector.onnx``) on a user's own data.

What the file holds, and how it is undone:

* Batch norm is folded into the convolutions (``W' = W * gamma / sigma``, ``b' = beta - mu * gamma / sigma``):
  each conv comes back with a batch norm that is the identity in eval mode (mean 0, variance ``1 - eps``,
  scale 1, shift ``b'``), so the torch model computes what the file computes. Fine-tuning, though, runs
  batch norm on batch statistics; ``calibrate_batch_norms`` then measures each conv's output statistics
  on training images and sets ``mean, var = m, v``, ``scale = sqrt(v + eps)``, ``shift = b' + m``: still
  the same function in eval mode, and close to it in training mode from the first step.
* ``models.slimming.pad_channels`` may have widened layers with channels that are exactly zero (weights and
  bias 0, so ``leaky(0) = 0`` everywhere downstream): such channels are dropped again (exactly; ``prune``
  does the surgery), so the model trains at the width it was pruned to. The parameter count is then that of
  the pruned model (``models/CHANGELOG.md``: 419,674 for 1.5 and 1.6), not the padded file's.

The layer list must be ``models.yolo``'s: the exporter names each conv's initializers after its module
(``layers.<k>.conv.weight``, ``layers.<k>.conv.weight_bias`` for a folded bias, ``layers.<k>.conv.bias`` for
a head's own). Anything else is refused with an error naming the file and what is missing.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Iterable

import numpy as np
import torch

from livemap.detection import DetectorMetadata
from livemap.onnx_model import ModelError
from models.info import load_model_file
from models.slimming import prune
from models.yolo import YoloV3Tiny, resolve_widths

log = logging.getLogger("models.onnx_import")

_LIVE_GAMMA = 1.0  # placeholder scales: live channels 1, dead ones 0, so prune() at 0.5 drops exactly the dead


def _initializers(path: Path):
    from onnx import numpy_helper  # train/dev extras only

    proto, props = load_model_file(path)
    meta = DetectorMetadata.from_props(props, path)  # a ModelError naming the file and the key
    return meta, {t.name: numpy_helper.to_array(t) for t in proto.graph.initializer}


def load_exported_detector(path: Path | str) -> tuple[YoloV3Tiny, DetectorMetadata]:
    """The model (in eval mode) and the file's metadata. The model's outputs equal onnxruntime's on the
    file up to float rounding; its widths are the file's without zero padding."""
    path = Path(path)
    meta, tensors = _initializers(path)
    num_classes = len(meta.classes)
    anchors = tuple(tuple((float(w), float(h)) for w, h in head) for head in meta.anchors_px)

    def tensor(name: str) -> np.ndarray:
        if name not in tensors:
            raise ModelError(f"{path}: no initializer {name!r}; not a YOLOv3-tiny written by models.export")
        return tensors[name]

    # widths as stored (padding included), read off each batch-normalised conv's weight
    stored = {k: int(tensor(f"layers.{k}.conv.weight").shape[0]) for k in resolve_widths(None)}
    try:
        model = YoloV3Tiny(num_classes, stored, anchors)
    except ValueError as exc:
        raise ModelError(f"{path}: {exc}") from None
    with torch.no_grad():
        for k, block in model.conv_blocks():
            weight = tensor(f"layers.{k}.conv.weight")
            bias = tensor(f"layers.{k}.conv.{'bias' if block.bn is None else 'weight_bias'}")
            if tuple(weight.shape) != tuple(block.conv.weight.shape) or bias.shape != (weight.shape[0],):
                raise ModelError(f"{path}: layer {k} has weights {list(weight.shape)} and bias {list(bias.shape)}; "
                                 f"a {num_classes}-class YOLOv3-tiny of these widths needs "
                                 f"{list(block.conv.weight.shape)}")
            block.conv.weight.copy_(torch.from_numpy(weight.copy()))
            if block.bn is None:
                block.conv.bias.copy_(torch.from_numpy(bias.copy()))
                continue
            bn = block.bn
            bn.running_mean.zero_()
            bn.running_var.fill_(1.0 - bn.eps)  # sqrt(var + eps) = 1: the identity in eval mode
            bn.bias.copy_(torch.from_numpy(bias.copy()))
            flat = block.conv.weight.reshape(block.conv.out_channels, -1)
            dead = (flat == 0).all(dim=1) & (bn.bias == 0)  # constant zero: leaky(0) = 0 wherever it goes
            bn.weight.copy_(torch.where(dead, 0.0, _LIVE_GAMMA))
    padded = sum(int((model.layers[k].bn.weight == 0).sum()) for k in stored)  # the heads are not in stored
    if padded:
        model, _ = prune(model, 0.5 * _LIVE_GAMMA, min_channels=1)
        with torch.no_grad():  # the kept scales are the placeholder 1: set the identity's again
            for k, block in model.conv_blocks():
                if block.bn is not None:
                    block.bn.weight.fill_(1.0)
        log.info("%s: dropped %d zero padding channels (widths %s)", path.name, padded, list(model.widths.values()))
    return model.eval(), meta


def calibrate_batch_norms(model: YoloV3Tiny, batches: Iterable[torch.Tensor]) -> int:
    """Give every batch norm of an imported model (``load_exported_detector``) the statistics its conv's
    outputs have on ``batches`` (image tensors as the trainer feeds them), keeping the eval-mode function
    ``z -> s * (z - mu) + beta`` (``s`` = scale / sigma; after import ``s`` = 1, ``mu`` = 0): ``mean, var =
    m, v``, ``scale = s * sqrt(v + eps)``, ``shift = beta + s * (m - mu)``. Returns the images seen."""
    blocks = [(k, b) for k, b in model.conv_blocks() if b.bn is not None]
    sums = {k: torch.zeros(b.conv.out_channels, dtype=torch.float64) for k, b in blocks}
    squares = {k: torch.zeros_like(sums[k]) for k in sums}
    count = {k: 0 for k in sums}
    was_training = model.training

    def hook(k):
        def record(_module, _inputs, output):
            z = output.detach().double().transpose(0, 1).reshape(output.shape[1], -1)
            sums[k] += z.sum(dim=1)
            squares[k] += (z * z).sum(dim=1)
            count[k] += z.shape[1]
        return record

    handles = [b.conv.register_forward_hook(hook(k)) for k, b in blocks]
    images = 0
    model.eval()
    try:
        with torch.no_grad():
            for batch in batches:
                model(batch)
                images += int(batch.shape[0])
    finally:
        for handle in handles:
            handle.remove()
        model.train(was_training)
    if not images:
        raise ValueError("calibrate_batch_norms: no images to measure the statistics on")
    with torch.no_grad():
        for k, b in blocks:
            bn = b.bn
            # the current eval-mode map is z -> s * (z - mu) / sigma + beta; rewrite it around (m, v)
            sigma = torch.sqrt(bn.running_var.double() + bn.eps)
            s, beta, mu = bn.weight.double() / sigma, bn.bias.double(), bn.running_mean.double()
            m = sums[k] / count[k]
            v = (squares[k] / count[k] - m * m).clamp_min(0.0)
            new_sigma = torch.sqrt(v + bn.eps)
            bn.running_mean.copy_(m)
            bn.running_var.copy_(v)
            bn.weight.copy_(s * new_sigma)
            bn.bias.copy_(beta + s * (m - mu))
    return images
