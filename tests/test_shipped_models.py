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


def test_the_vae_encoder_is_shipped_and_its_feature_fits_128_bytes():
    assert VAE.stat().st_size < MAX_FILE_BYTES
    encoder = VaeEncoder(VAE)
    crops = np.random.default_rng(0).integers(0, 256, (3, 50, 50, 3), dtype=np.uint8)
    latent = encoder.extract(list(crops))
    assert latent.shape == (3, encoder.latent_dim) and latent.dtype == np.float32
    assert latent[0].nbytes == encoder.feature_nbytes <= MAX_FEATURE_BYTES


def test_the_shipped_models_are_the_defaults():
    assert Path(default_detector()) == DETECTOR and default_features() == "vae"
