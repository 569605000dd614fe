"""Feature extraction: crops, the ONNX VAE encoder, the ORB baseline and the latent distance."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
from onnx import numpy_helper

from livemap.onnx_model import ModelError
from livemap.features import (
    OrbExtractor,
    VaeEncoder,
    as_float16,
    box_bounds_px,
    crop_boxes,
    crop_boxes_flagged,
    latent_sq_distances,
    orb_distance,
    orb_distance_matrix,
    resize_crop,
)
from tests.onnx_encoder_fixture import NORMALISATION, build_encoder


def textured(seed: int, height: int = 120, width: int = 160) -> np.ndarray:
    """A crop with structure at several scales (blurred blocks of noise), so ORB finds corners."""
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, size=(height // 8 + 1, width // 8 + 1, 3), dtype=np.uint8)
    image = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_NEAREST)
    noise = rng.integers(0, 40, size=image.shape, dtype=np.uint8)
    return cv2.GaussianBlur(cv2.add(image, noise), (3, 3), 0)


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("encoders")


@pytest.fixture(scope="module")
def encoder_path(model_dir) -> Path:
    return build_encoder(model_dir / "encoder.onnx")


@pytest.fixture(scope="module")
def encoder(encoder_path) -> VaeEncoder:
    return VaeEncoder(encoder_path)


# --------------------------------------------------------------------------------------------- crops


def _image(height: int = 20, width: int = 30) -> np.ndarray:
    values = np.arange(height * width * 3, dtype=np.int64).reshape(height, width, 3)
    return (values % 251).astype(np.uint8)


def test_integer_box_crops_exactly_its_inclusive_pixels():
    img = _image()
    (crop,) = crop_boxes(img, [[2, 3, 5, 7]])
    np.testing.assert_array_equal(crop, img[3:8, 2:6])
    assert crop.shape == (5, 4, 3)


def test_fractional_box_rounds_outwards():
    img = _image()
    (crop,) = crop_boxes(img, np.array([[2.2, 3.7, 4.1, 6.5]]))
    np.testing.assert_array_equal(crop, img[3:8, 2:6])  # cols floor(2.2)..ceil(4.1), rows 3..ceil(6.5)
    (same,) = crop_boxes(img, [[2.0, 3.0, 4.0000001, 7.0]])
    np.testing.assert_array_equal(same, img[3:8, 2:6])


def test_boxes_are_clipped_to_the_image():
    img = _image(20, 30)
    boxes = [[-5, -4.5, 3, 2], [27.5, 18, 100, 50], [-1e300, -1e300, 1e300, 1e300]]
    left_top, right_bottom, whole = crop_boxes(img, boxes)
    np.testing.assert_array_equal(left_top, img[0:3, 0:4])
    np.testing.assert_array_equal(right_bottom, img[18:20, 27:30])
    np.testing.assert_array_equal(whole, img)


def test_empty_boxes_give_flagged_1x1_zero_crops():
    img = _image(20, 30) + 1  # no zero pixels, so a zero crop cannot be a real one
    boxes = [[40, 0, 50, 5], [5, 5, 3, 8], [np.nan, 0, 4, 4], [0, 0, np.inf, 4], [-9, -9, -1, -1], [1, 1, 1, 1]]
    crops, empty = crop_boxes_flagged(img, boxes)
    assert empty.tolist() == [True, True, True, True, True, False]
    for crop in crops[:5]:
        assert crop.shape == (1, 1, 3) and crop.dtype == np.uint8 and not crop.any()
    np.testing.assert_array_equal(crops[5], img[1:2, 1:2])


def test_no_boxes_and_bad_inputs():
    img = _image()
    assert crop_boxes(img, []) == []
    crops, empty = crop_boxes_flagged(img, np.zeros((0, 4)))
    assert crops == [] and empty.shape == (0,)
    with pytest.raises(ValueError, match="boxes"):
        crop_boxes(img, [[1, 2, 3]])
    with pytest.raises(ValueError, match="HxWx3"):
        crop_boxes(img[..., 0], [[1, 2, 3, 4]])


def test_crops_are_copies_and_bounds_are_shared():
    img = _image()
    (crop,) = crop_boxes(img, [[0, 0, 4, 4]])
    crop[:] = 0
    assert img[0:5, 0:5].any()
    bounds, empty = box_bounds_px([[2.5, 3, 5, 7.2], [50, 50, 60, 60]], 30, 20)
    assert bounds.dtype == np.int64
    assert bounds.tolist() == [[2, 3, 6, 9], [0, 0, 0, 0]] and empty.tolist() == [False, True]


def test_resize_rule_per_axis():
    rng = np.random.default_rng(3)
    for shape in [(50, 50), (100, 200), (20, 30), (80, 20), (20, 80)]:
        crop = rng.integers(0, 256, size=(*shape, 3), dtype=np.uint8)
        assert resize_crop(crop, 50, 50).shape == (50, 50, 3)
    crop = rng.integers(0, 256, size=(100, 200, 3), dtype=np.uint8)
    np.testing.assert_array_equal(resize_crop(crop, 50, 50), cv2.resize(crop, (50, 50), interpolation=cv2.INTER_AREA))
    small = crop[:20, :30]
    expected = cv2.resize(small, (50, 50), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_array_equal(resize_crop(small, 50, 50), expected)
    tall = crop[:90, :20]  # shrinks in height, grows in width: INTER_AREA on rows first, then INTER_LINEAR
    rows_first = cv2.resize(tall, (20, 50), interpolation=cv2.INTER_AREA)
    expected = cv2.resize(rows_first, (50, 50), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_array_equal(resize_crop(tall, 50, 50), expected)


# ------------------------------------------------------------------------------------- VAE encoder


def _reference_features(path: Path, crop_50: np.ndarray) -> np.ndarray:
    """The fixture graph in numpy: normalise, 10x10 average pool, flatten (CHW), Gemm."""
    inits = {t.name: numpy_helper.to_array(t) for t in onnx.load(path).graph.initializer}
    x = (crop_50.astype(np.float64) * NORMALISATION["scale"] - NORMALISATION["mean"]) / NORMALISATION["std"]
    pooled = x.reshape(5, 10, 5, 10, 3).mean(axis=(1, 3))  # (5, 5, 3)
    return pooled.transpose(2, 0, 1).reshape(-1) @ inits["weight"] + inits["bias"]


def test_encoder_reads_metadata_and_matches_a_numpy_reference(encoder, encoder_path):
    assert encoder.latent_dim == 25 and encoder.feature_nbytes == 100
    assert (encoder.input_height_px, encoder.input_width_px) == (50, 50)
    assert encoder.version == "test-fixture-1" and "CPUExecutionProvider" in encoder.providers
    crop = textured(1, 50, 50)
    (feature,) = encoder.extract([crop])
    assert feature.dtype == np.float32 and feature.shape == (25,)
    np.testing.assert_allclose(feature, _reference_features(encoder_path, crop), rtol=1e-4, atol=1e-4)


def test_same_crop_same_feature_different_crops_differ(encoder, encoder_path):
    a, b = textured(1, 40, 70), textured(2, 40, 70)
    fa1, fb = encoder.extract([a, b])
    (fa2,) = VaeEncoder(encoder_path).extract([a.copy()])
    np.testing.assert_array_equal(fa1, fa2)
    assert np.linalg.norm(fa1 - fb) > 0.1


def test_feature_depends_on_the_crop_only(encoder):
    """The vehicle (y = 1, 2) ships the crop and the edge extracts from it: the frame must not matter."""
    obj = textured(5, 30, 40)
    frame_a = np.zeros((100, 120, 3), np.uint8)
    frame_b = textured(6, 200, 300)
    frame_a[10:40, 20:60] = obj
    frame_b[150:180, 200:240] = obj
    (crop_a,) = crop_boxes(frame_a, [[20, 10, 59, 39]])
    (crop_b,) = crop_boxes(frame_b, [[200, 150, 239, 179]])
    np.testing.assert_array_equal(encoder.extract([crop_a]), encoder.extract([crop_b]))


def test_batching_matches_one_by_one(encoder_path):
    crops = [textured(s, 20 + 7 * s, 30 + 5 * s) for s in range(10)]
    small_batches = VaeEncoder(encoder_path, batch_size=3)
    together = VaeEncoder(encoder_path).extract(crops)
    chunked = small_batches.extract(crops)
    single = np.stack([small_batches.extract([c])[0] for c in crops])
    np.testing.assert_allclose(chunked, together, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(single, together, rtol=1e-6, atol=1e-6)
    assert small_batches.counters["batches"] == 4 + 10 and small_batches.counters["crops"] == 20


def test_zero_crops(encoder):
    out = encoder.extract([])
    assert out.shape == (0, 25) and out.dtype == np.float32


def test_bad_crops_are_refused(encoder):
    with pytest.raises(ValueError, match="crop 1"):
        encoder.extract([textured(1, 10, 10), np.zeros((10, 10), np.uint8)])
    with pytest.raises(ValueError, match="uint8"):
        encoder.extract([np.zeros((10, 10, 3), np.float32)])


def test_nonfinite_outputs_become_nan_rows_and_are_counted(model_dir):
    enc = VaeEncoder(build_encoder(model_dir / "nonfinite.onnx", nonfinite_on_black=True))
    bright = np.full((30, 30, 3), 200, np.uint8)
    out = enc.extract([bright, np.zeros((30, 30, 3), np.uint8), bright])
    assert np.isfinite(out[[0, 2]]).all() and np.isnan(out[1]).all()
    assert enc.counters["nonfinite_features"] == 1
    # NaN rows flow through the distance without raising: "no feature" is inf.
    dist = latent_sq_distances(out, out[None, [0, 1]])
    assert np.isinf(dist[1]).all() and np.isfinite(dist[[0, 2]]).all()


def test_unavailable_provider_falls_back_to_cpu(encoder_path):
    enc = VaeEncoder(encoder_path, providers=["NoSuchExecutionProvider"])
    assert enc.providers == ["CPUExecutionProvider"]


def test_float16_for_shipping():
    features = np.array([[0.5] * 25, [1e6] + [0.0] * 24], np.float32)
    half = as_float16(features)
    assert half.dtype == np.float16 and half[0].nbytes == 50
    assert np.isfinite(half[0]).all() and np.isnan(half[1]).all()


@pytest.mark.parametrize("key", ["livemap.kind", "livemap.input_size", "livemap.latent_dim",
                                 "livemap.normalisation", "livemap.version"])
def test_missing_metadata_key_is_refused_naming_file_and_key(model_dir, key):
    path = build_encoder(model_dir / f"missing-{key}.onnx", metadata={key: None})
    with pytest.raises(ModelError, match=key) as info:
        VaeEncoder(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize("key, value", [
    ("livemap.kind", "detector"),
    ("livemap.input_size", "[50]"),
    ("livemap.input_size", "not json"),
    ("livemap.latent_dim", "25.0"),
    ("livemap.latent_dim", "true"),
    ("livemap.normalisation", json.dumps({"scale": 1.0, "mean": [0, 0, 0]})),
    ("livemap.normalisation", json.dumps({"scale": 1.0, "mean": [0, 0, 0], "std": [1, 0, 1]})),
    ("livemap.version", " "),
])
def test_bad_metadata_value_is_refused(model_dir, key, value):
    path = build_encoder(model_dir / "bad-value.onnx", metadata={key: value})
    with pytest.raises(ModelError, match=key):
        VaeEncoder(path)


@pytest.mark.parametrize("kwargs, match", [
    ({"model_input_size": (40, 40)}, "input"),
    ({"model_channels": 1}, "input"),
    ({"dynamic_batch": False}, "dynamic N"),
    ({"model_latent_dim": 24}, "livemap.latent_dim"),
    ({"latent_dim": 24, "model_latent_dim": 25}, "livemap.latent_dim"),
])
def test_wrong_model_shapes_are_refused(model_dir, kwargs, match):
    path = build_encoder(model_dir / "bad-shape.onnx", **kwargs)
    with pytest.raises(ModelError, match=match):
        VaeEncoder(path)


def test_missing_and_non_onnx_files_are_refused(tmp_path):
    with pytest.raises(ModelError, match="does not exist"):
        VaeEncoder(tmp_path / "nope.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"this is not a protobuf\x00\xff" * 10)
    with pytest.raises(ModelError, match="junk.onnx"):
        VaeEncoder(junk)
    assert issubclass(ModelError, ValueError)


# ------------------------------------------------------------------------------------ ORB baseline


def test_orb_on_a_textured_crop_gives_descriptors():
    (desc,) = OrbExtractor().extract([textured(1)])
    assert desc.dtype == np.uint8 and desc.ndim == 2 and desc.shape[1] == 32
    # Measured with OpenCV 5.1.0: 57 of the 64 asked for (the keypoints that fall in the mirrored padding are
    # dropped); another count means ORB's settings, the padding rule or OpenCV changed.
    assert len(desc) == 57


def test_orb_identical_crops_are_close_unrelated_far():
    orb = OrbExtractor()
    a, a2, b = orb.extract([textured(1), textured(1), textured(2)])
    assert orb_distance(a, a2) == pytest.approx(0.0, abs=1e-9)
    # Measured with OpenCV 5.1.0: 0.3098 (unrelated textures; cross-checking keeps the better matches, so
    # under random bits' 0.5).
    assert orb_distance(a, b) == pytest.approx(0.3098, abs=0.02)


def test_orb_distance_is_the_mean_hamming_distance_of_cross_checked_matches_over_256_bits():
    zeros, ones = np.zeros(32, np.uint8), np.full(32, 255, np.uint8)
    eight_bits, sixteen_off = zeros.copy(), ones.copy()
    eight_bits[0] = 255  # 8 bits from zeros
    sixteen_off[:2] = 0  # 16 bits from ones
    # Each descriptor's nearest in the other set is the one it is near, both ways: matches at 8 and 16 bits.
    assert orb_distance(np.stack([zeros, ones]), np.stack([sixteen_off, eight_bits])) == (8 + 16) / 2 / 256
    assert orb_distance(zeros[None], ones[None]) == 1.0
    assert orb_distance(zeros[None], eight_bits[None]) == 8 / 256
    # Nothing to compare: as far as it gets.
    assert orb_distance(np.zeros((0, 32), np.uint8), ones[None]) == 1.0
    # The matrix form: the min over each object's views (an object without views: inf).
    got = orb_distance_matrix([eight_bits[None]], [[ones[None], zeros[None]], []])
    assert got.tolist() == [[8 / 256, math.inf]]


def test_orb_small_crops_are_upscaled_and_padded():
    crop = textured(4, 24, 40)
    padded = OrbExtractor().describe(crop)
    upscale_only = OrbExtractor(pad_border=False).describe(crop)
    assert len(padded) > 0
    assert len(upscale_only) <= len(padded)  # ORB skips a 31 px border: a 64 px side leaves ~nothing
    grey, h, w = OrbExtractor().prepare(crop)
    assert (h, w) == (64, 107) and grey.shape == (64 + 62, 107 + 62)


def test_orb_empty_tiny_and_flat_crops():
    orb = OrbExtractor()
    tiny, flat, one = orb.extract([textured(3, 3, 2), np.full((80, 80, 3), 128, np.uint8),
                                   np.zeros((1, 1, 3), np.uint8)])
    for desc in (tiny, flat, one):
        assert desc.dtype == np.uint8 and desc.shape[1] == 32
    assert len(flat) == 0 and len(one) == 0
    assert orb_distance(flat, textured_desc := orb.describe(textured(1))) == 1.0
    assert orb_distance(np.zeros((0, 32), np.uint8), np.zeros((0, 32), np.uint8)) == 1.0
    assert orb_distance([], textured_desc) == 1.0


def test_orb_distance_refuses_bad_descriptors():
    with pytest.raises(ValueError, match="desc_a"):
        orb_distance(np.zeros((3, 16), np.uint8), np.zeros((3, 32), np.uint8))
    with pytest.raises(ValueError, match="desc_b"):
        orb_distance(np.zeros((3, 32), np.uint8), np.zeros((3, 32), np.float32))


def test_orb_distance_matrix_is_min_over_views():
    orb = OrbExtractor()
    a, b, c = orb.extract([textured(1), textured(2), textured(3)])
    matrix = orb_distance_matrix([a, b], [[b, a], [c], []])
    assert matrix.shape == (2, 3)
    assert matrix[0, 0] == pytest.approx(0.0) and matrix[1, 0] == pytest.approx(0.0)
    assert matrix[0, 1] == pytest.approx(orb_distance(a, c))
    assert np.isinf(matrix[:, 2]).all()


# ---------------------------------------------------------------------------------- latent distance


def _naive_sq_distances(query, bank, mask):
    n, m = len(query), len(bank)
    out = np.full((n, m), np.inf)
    for i in range(n):
        if not np.isfinite(query[i]).all():
            continue
        for j in range(m):
            for k in range(bank.shape[1]):
                view = bank[j, k]
                if (mask is None or mask[j, k]) and np.isfinite(view).all():
                    out[i, j] = min(out[i, j], float(np.sum((query[i].astype(np.float64) - view) ** 2)))
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_latent_sq_distances_match_a_naive_loop(seed):
    rng = np.random.default_rng(seed)
    n, m, k, d = 13, 17, 8, 25
    query = rng.normal(size=(n, d)).astype(np.float32)
    bank = rng.normal(size=(m, k, d)).astype(np.float32)
    bank[3, :2] = query[5]  # an exact match
    mask = rng.random((m, k)) < 0.6
    mask[3, 0] = True
    mask[7] = False  # an object with no stored view
    bank[2, 1, 4] = np.nan
    bank[4, :] = np.nan  # every view invalid
    bank[9, 3, 0] = np.inf
    query[6, 2] = np.nan
    query[8, 0] = -np.inf
    got = latent_sq_distances(query, bank, mask)
    want = _naive_sq_distances(query, bank.astype(np.float64), mask)
    assert got.shape == (n, m) and got.dtype == np.float64
    np.testing.assert_array_equal(np.isinf(got), np.isinf(want))
    finite = np.isfinite(want)
    np.testing.assert_allclose(got[finite], want[finite], rtol=1e-9, atol=1e-9)
    assert np.isinf(got[:, 7]).all() and np.isinf(got[:, 4]).all()
    assert np.isinf(got[6]).all() and np.isinf(got[8]).all()
    assert 0.0 <= got[5, 3] < 1e-9
    assert (got >= 0).all()


def test_latent_sq_distances_without_mask_and_edge_shapes():
    rng = np.random.default_rng(7)
    query = rng.normal(size=(4, 25)) * 100.0  # large norms: the expansion's cancellation must clamp at 0
    bank = np.repeat(query[:, None, :], 3, axis=1)
    got = latent_sq_distances(query, bank)
    np.testing.assert_allclose(got, _naive_sq_distances(query, bank, None), rtol=1e-9, atol=1e-6)
    assert (np.diag(got) >= 0).all() and np.diag(got).max() < 1e-6
    assert latent_sq_distances(np.zeros((0, 25)), bank).shape == (0, 4)
    assert latent_sq_distances(query, np.zeros((0, 8, 25))).shape == (4, 0)
    assert np.isinf(latent_sq_distances(query, np.zeros((2, 0, 25)))).all()


def test_latent_sq_distances_refuses_bad_shapes():
    with pytest.raises(ValueError, match="query"):
        latent_sq_distances(np.zeros(25), np.zeros((2, 8, 25)))
    with pytest.raises(ValueError, match="bank"):
        latent_sq_distances(np.zeros((1, 25)), np.zeros((2, 25)))
    with pytest.raises(ValueError, match="D="):
        latent_sq_distances(np.zeros((1, 24)), np.zeros((2, 8, 25)))
    with pytest.raises(ValueError, match="mask"):
        latent_sq_distances(np.zeros((1, 25)), np.zeros((2, 8, 25)), np.ones((8, 2), bool))
