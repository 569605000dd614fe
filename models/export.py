"""Export a ``YoloV3Tiny`` to the self-describing ONNX file ``livemap.detection.OnnxDetector`` runs.

The graph (torch's default dynamo exporter, opset 18, batch 1, fixed input size, batch norm folded into the
convs) outputs the raw head maps. The metadata is checked with the detector's own parser before anything is
written, so an exported file always loads. Besides the detector keys it records ``livemap.training_data``
(a hash of the training set) and ``livemap.parameters`` (the torch model's trainable parameter count).

``python -m models.export --checkpoint RUN/last.pt --out models/detector.onnx --version 1.7 [--pad-channels 16]``
exports a ``models.train_detector`` checkpoint (``export_checkpoint``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Mapping, Sequence

import onnx
import torch

from livemap.detection import DETECTOR_KIND, DetectorMetadata
from models.dataset import INPUT_SCALE
from models.slimming import pad_channels as pad_to_multiple
from models.train_detector import load_checkpoint
from models.yolo import YoloV3Tiny, count_parameters

OPSET = 18
INPUT_NAME = "images"
# What models.dataset trains on, so an exported model is told the normalisation it learned with.
UNIT_NORMALISATION: dict = {"scale": INPUT_SCALE, "mean": [0.0, 0.0, 0.0], "std": [1.0, 1.0, 1.0]}


def detector_metadata(model: YoloV3Tiny, classes: Sequence[str], input_size_wh: tuple[int, int], version: str,
                      training_data_hash: str, normalisation: Mapping = UNIT_NORMALISATION) -> dict[str, str]:
    """The ``metadata_props`` of the exported file (string values, JSON where structured)."""
    return {
        "livemap.kind": DETECTOR_KIND,
        "livemap.classes": json.dumps(list(classes)),
        "livemap.input_size": json.dumps([int(v) for v in input_size_wh]),
        "livemap.normalisation": json.dumps(dict(normalisation)),
        "livemap.anchors": json.dumps([[list(p) for p in head] for head in model.anchors]),
        "livemap.strides": json.dumps(list(model.strides)),
        "livemap.version": version,
        "livemap.training_data": training_data_hash,
        "livemap.parameters": str(count_parameters(model)),
    }


def export_detector(model: YoloV3Tiny, path: Path | str, classes: Sequence[str],
                    input_size_wh: tuple[int, int] = (416, 416), *, version: str, training_data_hash: str,
                    normalisation: Mapping = UNIT_NORMALISATION) -> Path:
    """Write ``model`` (evaluated in eval mode; its mode is restored) as a LiveMap detector ONNX file.

    ``classes`` are the model's class names in output order (a subset of ``livemap.classes.CLASS_NAMES``).
    """
    path = Path(path)
    if len(classes) != model.num_classes:
        raise ValueError(f"{len(classes)} class names for a model with {model.num_classes} classes")
    if not training_data_hash.strip():
        raise ValueError("training_data_hash is empty; record which data the model was trained on")
    props = detector_metadata(model, classes, input_size_wh, version, training_data_hash, normalisation)
    try:
        DetectorMetadata.from_props(props, path)
    except ValueError as exc:  # livemap's ModelError names the path and the key
        raise ValueError(f"cannot export: {exc}") from None

    width, height = input_size_wh
    was_training = model.training
    model.eval()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            raw = Path(tmp) / "model.onnx"
            torch.onnx.export(model, (torch.zeros(1, 3, height, width),), raw, opset_version=OPSET, dynamo=True,
                              external_data=False, input_names=[INPUT_NAME],
                              output_names=[f"head_stride{s}" for s in model.strides], verbose=False)
            proto = onnx.load(raw)
    finally:
        model.train(was_training)

    for node in proto.graph.node:  # the exporter's per-node stack traces would ship this machine's paths
        del node.metadata_props[:]
    del proto.metadata_props[:]
    onnx.helper.set_model_props(proto, props)
    onnx.checker.check_model(proto)
    return save_onnx_atomic(proto, path)


def save_onnx_atomic(proto: "onnx.ModelProto", path: Path) -> Path:
    """Write ``proto`` to ``path`` through a temporary file renamed into place: a reader (a daemon loading
    the shipped model) never sees half a model."""
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    onnx.save(proto, partial)
    os.replace(partial, path)
    return path


def export_checkpoint(checkpoint: Path | str, path: Path | str, *, version: str, pad_channels: int = 1) -> Path:
    """Export a ``models.train_detector`` checkpoint at its recorded input size, with its data's hash; widths
    padded by exact-zero channels to a multiple of ``pad_channels`` (``models.slimming.pad_channels``)."""
    model, ckpt = load_checkpoint(checkpoint)
    if pad_channels > 1:
        model = pad_to_multiple(model, pad_channels)
    return export_detector(model, path, ckpt["names"], tuple(ckpt["input_size"]), version=version,
                           training_data_hash=ckpt["data_hash"])


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m models.export", description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True, type=Path, help="a models.train_detector .pt checkpoint")
    parser.add_argument("--out", required=True, type=Path, help="the .onnx file to write")
    parser.add_argument("--version", required=True, help="livemap.version of the exported file")
    parser.add_argument("--pad-channels", type=int, default=1,
                        help="pad widths with exact-zero channels to a multiple of this (16 suits AVX-512 CPUs; "
                             "models/MODEL_CARD.md)")
    args = parser.parse_args(argv)
    if not args.checkpoint.is_file():
        parser.error(f"--checkpoint {args.checkpoint}: file does not exist")
    if args.pad_channels < 1:
        parser.error(f"--pad-channels {args.pad_channels} must be at least 1")
    print(f"wrote {export_checkpoint(args.checkpoint, args.out, version=args.version, pad_channels=args.pad_channels)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
