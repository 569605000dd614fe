"""Static int8 quantisation (QDQ) of a LiveMap detector, calibrated on trace images.

``python -m models.quantize --model models/detector.onnx --calib DATA.yaml [--split train --images 200]
--out models/detector_int8.onnx``

onnxruntime's ``quantize_static`` does the work (``QuantFormat.QDQ``, int8 weights per channel, uint8
activations, MinMax calibration); the calibration images go through the detector's own letterbox and
normalisation (``OnnxDetector.preprocess``), so the ranges are those the runtime will feed. The result keeps
the source's ``livemap.*`` metadata (with ``livemap.quantization`` added) and is loaded by
``OnnxDetector`` like any detector. Accuracy and latency of both files are what ``models.evaluate_detector``
and ``bench/bench_detector.py`` report.
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
from pathlib import Path
from typing import Sequence

import numpy as np
import onnx

from livemap.detection import OnnxDetector
from models.dataset import load_data_yaml, read_image_rgb, split_images
from models.export import save_onnx_atomic

log = logging.getLogger("models.quantize")


class _Calibration:
    """onnxruntime's ``CalibrationDataReader`` protocol over a list of images."""

    def __init__(self, detector: OnnxDetector, images: Sequence[Path]):
        self.detector, self.images, self.index = detector, list(images), 0
        self.input_name = detector.session.get_inputs()[0].name

    def get_next(self):
        if self.index >= len(self.images):
            return None
        x, _ = self.detector.preprocess(read_image_rgb(self.images[self.index]))
        self.index += 1
        return {self.input_name: x}

    def rewind(self) -> None:
        self.index = 0


def calibration_images(data_yaml: Path, split: str, count: int, seed: int = 0) -> list[Path]:
    images = split_images(load_data_yaml(data_yaml), split)
    order = np.random.default_rng(seed).permutation(len(images))[:count]
    return [images[i] for i in sorted(order)]


def quantize_detector(model_path: Path, out_path: Path, images: Sequence[Path]) -> Path:
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    if not images:
        raise ValueError("no calibration images")
    detector = OnnxDetector(model_path, providers=("CPUExecutionProvider",))
    props = dict(detector.metadata_props)
    with tempfile.TemporaryDirectory() as tmp:
        prepared = Path(tmp) / "prepared.onnx"
        quant_pre_process(str(model_path), str(prepared), skip_symbolic_shape=True)
        raw = Path(tmp) / "int8.onnx"
        quantize_static(str(prepared), str(raw), _Calibration(detector, images), quant_format=QuantFormat.QDQ,
                        per_channel=True, weight_type=QuantType.QInt8, activation_type=QuantType.QUInt8,
                        calibrate_method=CalibrationMethod.MinMax)
        proto = onnx.load(raw)
    del proto.metadata_props[:]
    onnx.helper.set_model_props(proto, props | {
        "livemap.quantization": f"int8 QDQ (onnxruntime quantize_static, MinMax, {len(images)} images)"})
    save_onnx_atomic(proto, out_path)
    OnnxDetector(out_path, providers=("CPUExecutionProvider",))  # it loads, metadata and shapes checked
    return out_path


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m models.quantize", description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True, type=Path, help="a LiveMap detector .onnx (float)")
    parser.add_argument("--calib", required=True, type=Path, help="data.yaml whose images calibrate")
    parser.add_argument("--split", default="train")
    parser.add_argument("--images", type=int, default=200, help="calibration images (a seeded sample)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", required=True, type=Path)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.images < 1:
        parser.error("--images must be at least 1")
    images = calibration_images(args.calib, args.split, args.images, args.seed)
    quantize_detector(args.model, args.out, images)
    print(f"wrote {args.out} ({args.out.stat().st_size:,} bytes, calibrated on {len(images)} images)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
