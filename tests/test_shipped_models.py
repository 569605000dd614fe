"""The models shipped in ``models/`` (built by ``make models``, described in ``models/MODEL_CARD.md``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from livemap.classes import CLASS_NAMES
from livemap.detection import OnnxDetector
from livemap.features import VaeEncoder
from models.info import model_info
from models.yolo import YoloV3Tiny, count_parameters
from tools.evaluate import default_detector, default_features

MODELS = Path(__file__).resolve().parents[1] / "models"
DETECTOR, VAE = MODELS / "detector.onnx", MODELS / "vae_encoder.onnx"
REAL_DETECTOR = MODELS / "detector-real.onnx"  # for real cameras, from the COCO weights (models/coco_chain.sh)
REAL_TARGET_FRACTION = 0.15  # the chain's slimming budget (models.slim --target-fraction)
MAX_FILE_BYTES = 10 * 1024 * 1024
MAX_PARAMETER_FRACTION = 0.063  # the paper's 0.54M of 8.69M
MAX_FEATURE_BYTES = 128


def test_the_pruned_detector_is_shipped_small_and_self_describing():
    assert DETECTOR.stat().st_size < MAX_FILE_BYTES
    detector = OnnxDetector(DETECTOR, providers=("CPUExecutionProvider",))
    assert list(detector.meta.classes) == list(CLASS_NAMES)
    info = model_info(DETECTOR)
    assert len(info["metadata"]["training_data"]) == 64  # a sha256 of the training set
    unpruned = count_parameters(YoloV3Tiny(len(CLASS_NAMES)))
    assert info["trainable_parameters"] / unpruned <= MAX_PARAMETER_FRACTION
    assert info["parameters"] / unpruned <= MAX_PARAMETER_FRACTION  # what the file holds, too
    dets = detector.detect(np.full((540, 741, 3), 114, np.uint8))
    assert len(dets) <= detector.max_detections


def test_the_shipped_detector_reads_back_as_a_trainable_model_computing_the_same():
    pytest.importorskip("onnx")
    import onnxruntime as ort
    import torch

    from models.onnx_import import load_exported_detector

    model, meta = load_exported_detector(DETECTOR)
    info = model_info(DETECTOR)
    # the zero padding comes off: fewer parameters than the file holds
    assert count_parameters(model) < info["parameters"] and list(meta.classes) == list(CLASS_NAMES)
    width, height = meta.input_size_wh
    x = torch.rand(1, 3, height, width, generator=torch.Generator().manual_seed(0))
    session = ort.InferenceSession(str(DETECTOR), providers=["CPUExecutionProvider"])
    with torch.no_grad():
        for got, want in zip(model(x), session.run(None, {session.get_inputs()[0].name: x.numpy()})):
            np.testing.assert_allclose(got.numpy(), want, atol=1e-3, rtol=1e-4)


def test_the_real_camera_detector_is_shipped_within_its_budget_and_reads_back_computing_the_same():
    pytest.importorskip("onnx")
    import onnxruntime as ort
    import torch

    from models.onnx_import import load_exported_detector

    assert REAL_DETECTOR.stat().st_size < MAX_FILE_BYTES
    info = model_info(REAL_DETECTOR)
    assert info["metadata"]["version"] == "2.1" and len(info["metadata"]["training_data"]) == 64
    unpruned = count_parameters(YoloV3Tiny(len(CLASS_NAMES)))
    model, meta = load_exported_detector(REAL_DETECTOR)  # the export's zero padding comes off
    assert count_parameters(model) <= REAL_TARGET_FRACTION * unpruned
    assert list(meta.classes) == list(CLASS_NAMES) and meta.input_size_wh == (640, 480)
    x = torch.rand(1, 3, 480, 640, generator=torch.Generator().manual_seed(1))
    session = ort.InferenceSession(str(REAL_DETECTOR), providers=["CPUExecutionProvider"])
    with torch.no_grad():
        for got, want in zip(model(x), session.run(None, {session.get_inputs()[0].name: x.numpy()})):
            np.testing.assert_allclose(got.numpy(), want, atol=1e-3, rtol=1e-4)


def test_the_vae_encoder_is_shipped_and_its_feature_fits_128_bytes():
    assert VAE.stat().st_size < MAX_FILE_BYTES
    encoder = VaeEncoder(VAE)
    crops = np.random.default_rng(0).integers(0, 256, (3, 50, 50, 3), dtype=np.uint8)
    latent = encoder.extract(list(crops))
    assert latent.shape == (3, encoder.latent_dim) and latent.dtype == np.float32
    assert latent[0].nbytes == encoder.feature_nbytes <= MAX_FEATURE_BYTES


def test_the_shipped_models_are_the_defaults():
    assert Path(default_detector()) == DETECTOR and default_features() == "vae"
