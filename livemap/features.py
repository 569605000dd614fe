"""Feature extraction, the data-plane stage between projection and matching (paper, "Feature Extraction").

Three pieces, each a pure function of its inputs so that the stage gives the same result on the vehicle
and on the edge (docs/design.md, "The partition table"):

* :func:`crop_boxes` cuts each detected box out of the colour image. That exact crop is what a vehicle
  ships at partition points 1 and 2 and what the edge extracts from, so every extractor below depends on
  the crop's pixels only, never on the frame it came from.
* :class:`VaeEncoder` runs the shipped VAE encoder (ONNX, onnxruntime; no torch) and returns the
  encoder's mean as the object's feature: ``latent_dim`` float32 values (the paper: 25, i.e. 100 bytes
  per object; :func:`as_float16` halves that to 50 bytes for shipping).
* :class:`OrbExtractor` and :func:`orb_distance` are the paper's baseline (ORB descriptors, brute-force
  Hamming matching): 32 bytes per keypoint, up to ``n_features`` keypoints per object.

:func:`latent_sq_distances` is the feature term of the matcher's location-aware distance (paper, eq.
"matching"): the minimum over an object's stored multi-view features of the squared L2 distance.

"No feature" is a row of NaN everywhere (an encoder output that was not finite, a box that was empty);
distances involving it are ``inf``, so the matcher can tell "cannot compare" from "far".

Crop rounding rule (the one rule, used everywhere)
--------------------------------------------------
A box is ``(u0, v0, u1, v1)`` in pixels with *inclusive* bounds, the centre of pixel column ``i`` at
``u = i`` (``livemap.geometry``; the trace's ``bbox`` is in this form). Fractional bounds round outwards:
the crop holds columns ``floor(u0) .. ceil(u1)`` and rows ``floor(v0) .. ceil(v1)``, so an integer box
crops exactly its pixels and a fractional one never loses a pixel it touches. The range is then clipped
to the image. A box with nothing left (outside the image, ``u1 < u0`` after rounding, non-finite
coordinates) gives a 1x1 crop of zeros and is flagged empty; callers store NaN features for it.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from livemap.onnx_model import GPU_PROVIDERS, ModelError, metadata_json, metadata_normalisation, open_session

_log = logging.getLogger("livemap.features")
ORB_DESCRIPTOR_BYTES = 32  # ORB's rBRIEF descriptor: 256 bits
ORB_DESCRIPTOR_BITS = 8 * ORB_DESCRIPTOR_BYTES

REQUIRED_METADATA_KEYS = (
    "livemap.kind",
    "livemap.input_size",
    "livemap.latent_dim",
    "livemap.normalisation",
    "livemap.version",
)
ENCODER_KIND = "vae_encoder"
DEFAULT_PROVIDERS = GPU_PROVIDERS


# --------------------------------------------------------------------------------------------- crops


def box_bounds_px(boxes_px: Any, width_px: int, height_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Integer, clipped, half-open pixel ranges of boxes under the module's one rounding rule.

    Returns ``(bounds, empty)``: ``bounds`` is ``(N, 4)`` int64 ``[col0, row0, col_end, row_end)``
    (slice bounds, ``end`` exclusive) and ``empty`` is ``(N,)`` bool, True where nothing is left after
    clipping (its bounds are then all 0). Public so that depth patches use the same rule as colour crops.
    """
    boxes = np.asarray(boxes_px, dtype=np.float64)
    if boxes.size == 0:
        boxes = boxes.reshape(0, 4)
    if boxes.ndim != 2 or boxes.shape[1] != 4:
        raise ValueError(f"boxes must be (N, 4) u0, v0, u1, v1 in pixels, got shape {boxes.shape}")
    if width_px < 1 or height_px < 1:
        raise ValueError(f"image must be at least 1x1 pixels, got {width_px}x{height_px}")
    finite = np.isfinite(boxes).all(axis=1)
    safe = np.where(finite[:, None], boxes, 0.0)
    limits = np.array([width_px, height_px], dtype=np.float64)
    # Clip in float before the integer cast so that huge coordinates cannot overflow int64.
    lo = np.clip(np.floor(safe[:, 0:2]), 0.0, limits)
    end = np.clip(np.ceil(safe[:, 2:4]) + 1.0, 0.0, limits)
    bounds = np.concatenate([lo, end], axis=1).astype(np.int64)
    empty = ~finite | (bounds[:, 2] <= bounds[:, 0]) | (bounds[:, 3] <= bounds[:, 1])
    bounds[empty] = 0
    return bounds, empty


def crop_boxes_flagged(color_rgb: np.ndarray, boxes_px: Any) -> tuple[list[np.ndarray], np.ndarray]:
    """:func:`crop_boxes` plus the ``(N,)`` bool mask of boxes that were empty after clipping."""
    image = np.asarray(color_rgb)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"colour image must be HxWx3 RGB, got shape {image.shape}")
    height_px, width_px = image.shape[:2]
    bounds, empty = box_bounds_px(boxes_px, width_px, height_px)
    crops: list[np.ndarray] = []
    for (c0, r0, c1, r1), is_empty in zip(bounds.tolist(), empty.tolist()):
        if is_empty:
            crops.append(np.zeros((1, 1, 3), dtype=image.dtype))
        else:
            # A copy: crops are shipped and outlive the frame buffer they were cut from.
            crops.append(image[r0:r1, c0:c1].copy())
    return crops, empty


def crop_boxes(color_rgb: np.ndarray, boxes_px: Any) -> list[np.ndarray]:
    """The pixel region of each box (module docstring: inclusive bounds, outward rounding, clipped).

    ``color_rgb`` is HxWx3 RGB, ``boxes_px`` ``(N, 4)`` ``u0, v0, u1, v1``. Each crop is an owned copy.
    Empty boxes give a 1x1 crop of zeros; use :func:`crop_boxes_flagged` to learn which.
    """
    return crop_boxes_flagged(color_rgb, boxes_px)[0]


def _check_crop(crop: Any, index: int) -> np.ndarray:
    array = np.asarray(crop)
    if array.ndim != 3 or array.shape[2] != 3 or array.shape[0] < 1 or array.shape[1] < 1:
        raise ValueError(f"crop {index}: must be HxWx3 RGB with H, W >= 1, got shape {array.shape}")
    if array.dtype != np.uint8:
        raise ValueError(f"crop {index}: must be uint8, got {array.dtype}")
    return array


def resize_crop(crop: np.ndarray, height_px: int, width_px: int) -> np.ndarray:
    """Resize a crop to ``height_px x width_px`` with the module's one rule, per axis.

    An axis that shrinks (or keeps its size) is resampled with ``cv2.INTER_AREA`` (averages, no aliasing),
    an axis that grows with ``cv2.INTER_LINEAR`` (INTER_AREA would replicate pixels). When both axes go
    the same way this is a single ``cv2.resize``; when they differ (a thin pedestrian: wider, shorter) the
    shrinking axis is resampled first, then the growing one.
    """
    h, w = crop.shape[:2]
    if (h, w) == (height_px, width_px):
        return crop
    shrink_h, shrink_w = h >= height_px, w >= width_px
    if shrink_h and shrink_w:
        return cv2.resize(crop, (width_px, height_px), interpolation=cv2.INTER_AREA)
    if not shrink_h and not shrink_w:
        return cv2.resize(crop, (width_px, height_px), interpolation=cv2.INTER_LINEAR)
    if shrink_h:
        crop = cv2.resize(crop, (w, height_px), interpolation=cv2.INTER_AREA)
        return cv2.resize(crop, (width_px, height_px), interpolation=cv2.INTER_LINEAR)
    crop = cv2.resize(crop, (width_px, h), interpolation=cv2.INTER_AREA)
    return cv2.resize(crop, (width_px, height_px), interpolation=cv2.INTER_LINEAR)


# ------------------------------------------------------------------------------------- VAE encoder


def _is_dynamic(dim: Any) -> bool:
    return not isinstance(dim, int) or dim < 0  # onnxruntime reports symbolic dims as str (or None)


class VaeEncoder:
    """The shipped VAE encoder: batched crops in, the encoder's mean (``N x latent_dim`` float32) out.

    The model file must carry LiveMap metadata (``metadata_props``), so that a wrong or stale file is
    refused at start rather than producing silently meaningless features:

    * ``livemap.kind``: ``"vae_encoder"``
    * ``livemap.input_size``: JSON ``[width, height]`` in pixels, as for the detector (the paper: ``[50, 50]``)
    * ``livemap.latent_dim``: JSON int (the paper: 25)
    * ``livemap.normalisation``: JSON ``{"scale": s, "mean": [3], "std": [3]}``; the network sees
      ``(rgb * scale - mean) / std`` per channel, RGB order, NCHW
    * ``livemap.version``: a non-empty string, recorded with the features' provenance

    The one input must be float ``(N, 3, height, width)`` with a dynamic ``N``; the first output is
    the mean, ``(N, latent_dim)``. A one-crop probe at load checks the shapes the model really produces.
    Any failure is a :class:`ModelError` naming the file (and the metadata key). Crops are resized with
    :func:`resize_crop`.

    Features are float32, ``latent_dim * 4`` bytes per object (:attr:`feature_nbytes`); :func:`as_float16`
    halves that for shipping, but is lossy: partition invariance then needs every partition point to round
    (the edge too), so the default wire format is float32.

    A row whose output is not finite becomes NaN ("no feature") and is counted in
    ``counters["nonfinite_features"]``. Features are deterministic for a given crop, model and execution
    provider; CPU and GPU providers may differ in the last bits.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        providers: Sequence[Any] | None = None,
        *,
        batch_size: int = 64,
        session_options: Any = None,
    ) -> None:

        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.path = Path(path)
        self.batch_size = int(batch_size)
        self.counters: dict[str, int] = {"crops": 0, "batches": 0, "nonfinite_features": 0}
        self._session, props = open_session(self.path, DEFAULT_PROVIDERS if providers is None else providers,
                                            _log, session_options)
        self.providers: list[str] = self._session.get_providers()
        self._read_metadata(props)
        self._check_signature()
        self._run(np.zeros((1, 3, self.input_height_px, self.input_width_px), dtype=np.float32))

    # -- loading

    def _read_metadata(self, meta: dict[str, str]) -> None:
        path = self.path
        for key in REQUIRED_METADATA_KEYS:
            if key not in meta:
                raise ModelError(f"{path}: metadata key {key} is missing "
                                 f"(required: {', '.join(REQUIRED_METADATA_KEYS)})")
        if meta["livemap.kind"] != ENCODER_KIND:
            raise ModelError(f"{path}: metadata livemap.kind is {meta['livemap.kind']!r}, expected {ENCODER_KIND!r}")

        size = metadata_json(path, meta, "livemap.input_size")
        if not (isinstance(size, list) and len(size) == 2
                and all(isinstance(s, int) and not isinstance(s, bool) and 1 <= s <= 4096 for s in size)):
            raise ModelError(f"{path}: metadata livemap.input_size must be JSON [width, height] of positive "
                             f"ints, got {size!r}")
        self.input_width_px, self.input_height_px = size

        latent = metadata_json(path, meta, "livemap.latent_dim")
        if not (isinstance(latent, int) and not isinstance(latent, bool) and 1 <= latent <= 65536):
            raise ModelError(f"{path}: metadata livemap.latent_dim must be a positive JSON int, got {latent!r}")
        self.latent_dim: int = latent

        scale, mean, std_rgb = metadata_normalisation(path, meta)
        self.normalisation: dict[str, Any] = {"scale": scale, "mean": list(mean), "std": list(std_rgb)}
        std = np.asarray(std_rgb, dtype=np.float64)
        # (x * scale - mean) / std == x * gain + offset, per RGB channel, folded once.
        self._gain = (scale / std).astype(np.float32)
        self._offset = (-np.asarray(mean, dtype=np.float64) / std).astype(np.float32)

        version = meta["livemap.version"]
        if not version.strip():
            raise ModelError(f"{path}: metadata livemap.version is empty")
        self.version: str = version

    def _check_signature(self) -> None:
        inputs, outputs = self._session.get_inputs(), self._session.get_outputs()
        if len(inputs) != 1:
            raise ModelError(f"{self.path}: encoder must have one input, has {len(inputs)}")
        inp, out = inputs[0], outputs[0]
        shape = list(inp.shape)
        expected = f"(N, 3, {self.input_height_px}, {self.input_width_px})"
        if (inp.type != "tensor(float)" or len(shape) != 4 or not _is_dynamic(shape[0])
                or shape[1:] != [3, self.input_height_px, self.input_width_px]):
            raise ModelError(f"{self.path}: input {inp.name!r} must be float {expected} with a dynamic N, "
                             f"got {inp.type} {shape}")
        oshape = list(out.shape)
        if out.type != "tensor(float)" or len(oshape) != 2 or oshape[1] != self.latent_dim:
            raise ModelError(f"{self.path}: output {out.name!r} must be float (N, {self.latent_dim}) "
                             f"(livemap.latent_dim), got {out.type} {oshape}")
        self._input_name, self._output_name = inp.name, out.name

    def _run(self, batch: np.ndarray) -> np.ndarray:
        try:
            (result,) = self._session.run([self._output_name], {self._input_name: batch})
        except Exception as exc:
            raise ModelError(f"{self.path}: inference failed on a batch of {len(batch)}: {exc}") from None
        if result.shape != (len(batch), self.latent_dim):
            raise ModelError(f"{self.path}: output has shape {result.shape}, expected "
                             f"({len(batch)}, {self.latent_dim}) (livemap.latent_dim)")
        return np.asarray(result, dtype=np.float32)

    # -- inference

    @property
    def feature_nbytes(self) -> int:
        """Bytes of one object's feature as float32 (the paper: 25 x 4 = 100)."""
        return self.latent_dim * 4

    def preprocess(self, crops: Sequence[np.ndarray], *, first_index: int = 0) -> np.ndarray:
        """Crops (HxWx3 uint8 RGB) -> the network's float32 ``(N, 3, H, W)`` input."""
        n = len(crops)
        h, w = self.input_height_px, self.input_width_px
        resized = np.empty((n, h, w, 3), dtype=np.uint8)
        for i, crop in enumerate(crops):
            resized[i] = resize_crop(_check_crop(crop, first_index + i), h, w)
        normalised = resized.astype(np.float32) * self._gain + self._offset
        return np.ascontiguousarray(normalised.transpose(0, 3, 1, 2))

    def extract(self, crops: Sequence[np.ndarray]) -> np.ndarray:
        """Features of the crops, ``(N, latent_dim)`` float32, in chunks of ``batch_size``.

        Zero crops give shape ``(0, latent_dim)``. Non-finite rows are NaN and counted.
        """
        features = np.empty((len(crops), self.latent_dim), dtype=np.float32)
        for start in range(0, len(crops), self.batch_size):
            chunk = crops[start:start + self.batch_size]
            features[start:start + len(chunk)] = self._run(self.preprocess(chunk, first_index=start))
            self.counters["batches"] += 1
        bad = ~np.isfinite(features).all(axis=1)
        if bad.any():
            features[bad] = np.nan
            self.counters["nonfinite_features"] += int(bad.sum())
        self.counters["crops"] += len(crops)
        return features


def as_float16(features: np.ndarray) -> np.ndarray:
    """Features as float16 for shipping (25 values x 2 = 50 bytes per object); lossy (see VaeEncoder).

    A row that overflows float16 (|value| > 65504) becomes NaN, like any other non-finite feature.
    """
    values = np.asarray(features, dtype=np.float32)
    with np.errstate(over="ignore"):
        half = values.astype(np.float16)
    if half.ndim >= 1 and half.size:
        bad = ~np.isfinite(half).all(axis=-1)
        half[bad] = np.nan
    return half


# ------------------------------------------------------------------------------------ ORB baseline


def _empty_descriptors() -> np.ndarray:
    return np.zeros((0, ORB_DESCRIPTOR_BYTES), dtype=np.uint8)


class OrbExtractor:
    """The paper's baseline extractor: ORB keypoint descriptors per crop (``cv2.ORB_create``).

    ORB ignores a border of ``edge_threshold_px`` (31) pixels and its descriptor samples a 31 px patch,
    so on a small crop it finds nothing: measured on a textured 64x64 crop, plain ORB gives 0 keypoints
    (100x100: 19). Two steps, both functions of the crop only, make the baseline usable on the paper's
    small objects: (1) a crop whose smaller side is under ``min_crop_px`` is upscaled (INTER_LINEAR, the
    aspect ratio kept) so that side is ``min_crop_px``; (2) with ``pad_border`` (default) the crop is
    mirror-padded (``BORDER_REFLECT_101``) by ``edge_threshold_px`` so keypoints can lie anywhere in it;
    keypoints whose centre falls in the padding are dropped. ``pad_border=False`` gives upscale-only ORB.

    Each result is a uint8 ``(K, 32)`` array (K <= ``n_features``, possibly 0): 32 bytes per keypoint.
    """

    def __init__(
        self,
        n_features: int = 64,
        min_crop_px: int = 64,
        *,
        edge_threshold_px: int = 31,
        pad_border: bool = True,
    ) -> None:
        if n_features < 1:
            raise ValueError(f"n_features must be >= 1, got {n_features}")
        if min_crop_px < 1:
            raise ValueError(f"min_crop_px must be >= 1, got {min_crop_px}")
        if edge_threshold_px < 1:
            raise ValueError(f"edge_threshold_px must be >= 1, got {edge_threshold_px}")
        self.n_features = int(n_features)
        self.min_crop_px = int(min_crop_px)
        self.edge_threshold_px = int(edge_threshold_px)
        self.pad_border = bool(pad_border)
        self._orb = cv2.ORB_create(nfeatures=self.n_features, edgeThreshold=self.edge_threshold_px,
                                   patchSize=31)

    def prepare(self, crop: np.ndarray) -> tuple[np.ndarray, int, int]:
        """The grey image ORB runs on, and the crop's (height, width) inside it (after upscaling)."""
        grey = cv2.cvtColor(crop, cv2.COLOR_RGB2GRAY)
        h, w = grey.shape
        if min(h, w) < self.min_crop_px:
            scale = self.min_crop_px / min(h, w)
            # ceil keeps both sides >= min_crop_px; the epsilon stops 64.0000001 becoming 65.
            h = max(self.min_crop_px, math.ceil(h * scale - 1e-9))
            w = max(self.min_crop_px, math.ceil(w * scale - 1e-9))
            grey = cv2.resize(grey, (w, h), interpolation=cv2.INTER_LINEAR)
        if self.pad_border:
            # REFLECT_101 needs the image to be larger than the pad; tiny upscales (min_crop_px small) fall
            # back to replicating the edge pixels.
            mode = cv2.BORDER_REFLECT_101 if min(h, w) > self.edge_threshold_px else cv2.BORDER_REPLICATE
            p = self.edge_threshold_px
            grey = cv2.copyMakeBorder(grey, p, p, p, p, mode)
        return grey, h, w

    def describe(self, crop: np.ndarray) -> np.ndarray:
        """ORB descriptors of one crop, uint8 ``(K, 32)``."""
        grey, h, w = self.prepare(_check_crop(crop, 0))
        keypoints, descriptors = self._orb.detectAndCompute(grey, None)
        if descriptors is None or not keypoints:
            return _empty_descriptors()
        if self.pad_border:
            p = self.edge_threshold_px
            inside = [i for i, kp in enumerate(keypoints)
                      if p <= kp.pt[0] < p + w and p <= kp.pt[1] < p + h]
            descriptors = descriptors[inside]
        return np.ascontiguousarray(descriptors, dtype=np.uint8).reshape(-1, ORB_DESCRIPTOR_BYTES)

    def extract(self, crops: Sequence[np.ndarray]) -> list[np.ndarray]:
        """ORB descriptors of each crop (a list, since K varies per crop)."""
        result = []
        for i, crop in enumerate(crops):
            _check_crop(crop, i)
            result.append(self.describe(crop))
        return result


def _check_descriptors(desc: Any, name: str) -> np.ndarray:
    array = np.asarray(desc)
    if array.size == 0:
        return _empty_descriptors()
    if array.ndim != 2 or array.shape[1] != ORB_DESCRIPTOR_BYTES or array.dtype != np.uint8:
        raise ValueError(f"{name}: ORB descriptors must be uint8 (K, 32), got {array.dtype} {array.shape}")
    return np.ascontiguousarray(array)


def orb_distance(desc_a: np.ndarray, desc_b: np.ndarray) -> float:
    """A distance in [0, 1] between two crops' ORB descriptors (the baseline's brute-force matching).

    The mean Hamming distance of the cross-checked matches (``cv2.BFMatcher(NORM_HAMMING,
    crossCheck=True)``) divided by 256 bits: 0 for identical descriptor sets; 1.0 when either side has no
    descriptors or nothing cross-checks (cannot compare counts as maximally far, unlike the latent
    distance's ``inf``, because ORB "no feature" is the common case on small crops the baseline has to
    live with). It replaces the squared latent distance in the location-aware distance for the baseline.
    """
    a, b = _check_descriptors(desc_a, "desc_a"), _check_descriptors(desc_b, "desc_b")
    if len(a) == 0 or len(b) == 0:
        return 1.0
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(a, b)
    if not matches:
        return 1.0
    return float(np.mean([m.distance for m in matches])) / ORB_DESCRIPTOR_BITS


def orb_distance_matrix(queries: Sequence[np.ndarray], bank: Sequence[Sequence[np.ndarray]]) -> np.ndarray:
    """``(N, M)``: for each query crop and map object, the min :func:`orb_distance` over the object's views.

    The ORB counterpart of :func:`latent_sq_distances`; an object with no stored views is ``inf``.
    """
    out = np.full((len(queries), len(bank)), np.inf, dtype=np.float64)
    for j, views in enumerate(bank):
        for i, query in enumerate(queries):
            for view in views:
                out[i, j] = min(out[i, j], orb_distance(query, view))
    return out


# ------------------------------------------------------------------------------------ latent distance


def latent_sq_distances(query: np.ndarray, bank: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """``(N, M)`` min over each object's K stored views of the squared L2 distance (paper, eq. "matching").

    ``query`` is ``(N, D)`` detected features, ``bank`` ``(M, K, D)`` the map objects' multi-view features
    and ``mask`` ``(M, K)`` bool, True where a view is stored (None: all). A view that is masked out or
    has a non-finite value is ignored; an object with no valid view, and a query row that is not finite
    ("no feature"), give ``inf``. Computed and returned in float64. (A finite view so large that its
    squared norm overflows float64, |values| > ~1e153, counts as non-finite.)

    On the matcher's hot path (N ~ 50, M ~ hundreds, K = 8, D = 25): one matmul with the expansion
    ``|a|^2 - 2 a.b + |b|^2``, invalid views carried as ``|b|^2 = inf``, negatives from cancellation
    clamped to 0.
    """
    q = np.asarray(query, dtype=np.float64)
    b = np.asarray(bank)
    if q.ndim != 2:
        raise ValueError(f"query must be (N, D), got shape {q.shape}")
    if b.ndim != 3:
        raise ValueError(f"bank must be (M, K, D), got shape {b.shape}")
    n, d = q.shape
    m, k, bd = b.shape
    if bd != d:
        raise ValueError(f"query has D={d} but bank has D={bd}")
    if mask is not None and np.shape(mask) != (m, k):
        raise ValueError(f"mask must be (M, K) = ({m}, {k}), got shape {np.shape(mask)}")
    if n == 0 or m == 0 or k == 0:
        return np.full((n, m), np.inf)
    # View-major (K*M, D) copy, so the final min reduces over a strided axis (vectorised elementwise
    # minima; a min over a trailing axis of 8 is ~30x slower).
    flat = np.ascontiguousarray(b.transpose(1, 0, 2), dtype=np.float64).reshape(k * m, d)
    b_sq = np.einsum("ij,ij->i", flat, flat)
    valid = np.isfinite(b_sq)  # a NaN or inf anywhere in a view makes its |b|^2 non-finite
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool).T.reshape(-1)
    if not valid.all():
        flat[~valid] = 0.0  # keep NaN out of the matmul; the view is excluded by |b|^2 = inf
        b_sq[~valid] = np.inf
    q_sq = np.einsum("ij,ij->i", q, q)
    q_ok = np.isfinite(q_sq)
    if not q_ok.all():
        q = np.where(q_ok[:, None], q, 0.0)
    dist = (-2.0 * q) @ flat.T  # (N, K*M)
    dist += b_sq
    out = dist.reshape(n, k, m).min(axis=1)
    out += q_sq[:, None]  # constant over the views: added after the min, on the smaller array
    np.maximum(out, 0.0, out=out)
    out[~q_ok] = np.inf
    return out
