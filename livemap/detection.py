"""The detection stage of the data plane (paper, "Object Detection"): 2D boxes, classes and confidences.

Two detectors share one method, ``detect_frame(frame) -> Detections``:

* ``OnnxDetector``: a YOLOv3(-tiny) style ONNX model run with onnxruntime (no torch: it runs on a vehicle).
  The model file describes itself in its ``metadata_props`` (below), so a vehicle needs nothing but the file.
* ``OracleDetector``: boxes from a frame's ground truth, optionally degraded (noise, misses, false
  positives), seeded from the frame's identity so a frame gives the same detections on a vehicle and on the
  edge (docs/design.md, "The partition table").

Box convention
--------------
``Detections.boxes_px`` holds ``u0, v0, u1, v1`` as *inclusive* pixel bounds, like the trace's boxes: a box
covering pixel columns 10..20 has ``u0 = 10, u1 = 20``. The model predicts boxes in *edge* coordinates of
its input (pixel ``i`` spans ``[i, i + 1)``, the darknet/ultralytics convention), so after undoing the
letterbox ``u0 = left edge`` and ``u1 = right edge - 1``; training must use the inverse (edges
``[u0, u1 + 1]``).

Model metadata (``metadata_props``, string values, JSON where structured)
-------------------------------------------------------------------------
``livemap.kind``           ``"detector"``
``livemap.classes``        JSON list of class names, a subset of ``CLASS_NAMES`` (the model's class order)
``livemap.input_size``     JSON ``[width, height]`` of the network input in pixels
``livemap.normalisation``  JSON ``{"scale": 1/255, "mean": [r, g, b], "std": [r, g, b]}``:
                           input = (rgb * scale - mean) / std, channels RGB, NCHW float32
``livemap.anchors``        JSON, per head a list of ``[w, h]`` anchors in input pixels
``livemap.strides``        JSON list, one stride per head (``[32, 16]`` for YOLOv3-tiny)
``livemap.version``        free-form version string of the model

Output ``i`` of the graph is head ``i`` (stride ``strides[i]``, anchors ``anchors[i]``), shape
``(1, A * (5 + C), H / stride, W / stride)``, channel ``a * (5 + C) + k`` with ``k`` = tx, ty, tw, th,
objectness, then the C class logits (darknet's layout).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Protocol, Sequence

import cv2
import numpy as np

from livemap.classes import CLASS_INDEX, CLASS_NAMES, class_group_ids
from livemap.onnx_model import GPU_PROVIDERS, ModelError, metadata_normalisation, open_session
from livemap.trace import Frame, observable

log = logging.getLogger("livemap.detection")

META_PREFIX = "livemap."
META_KEYS: tuple[str, ...] = tuple(META_PREFIX + k for k in (
    "kind", "classes", "input_size", "normalisation", "anchors", "strides", "version"))
DETECTOR_KIND = "detector"
DEFAULT_PROVIDERS = GPU_PROVIDERS
LETTERBOX_PAD_VALUE = 114  # darknet / ultralytics grey
MAX_NMS_CANDIDATES = 30000  # bound NMS time on a degenerate output (ultralytics' max_nms)
MIN_ORACLE_CONFIDENCE = 0.05


# ---------------------------------------------------------------------------------------------- results


def _frozen_array(value: Any, dtype: type, shape_tail: tuple[int, ...], name: str) -> np.ndarray:
    arr = np.array(value, dtype=dtype, copy=True)
    if arr.size == 0:
        arr = arr.reshape((0,) + shape_tail)
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
        raise ValueError(f"Detections.{name} must have shape (N{''.join(f', {d}' for d in shape_tail)}), "
                         f"got {arr.shape}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Detections:
    """N detections of one image: what stage 1 hands to projection (and what y >= 1 ships).

    Arrays are read-only copies. ``truth_ids`` is -1 where unknown; only the oracle fills it (for evaluation).
    """

    boxes_px: np.ndarray  # N x 4 float32: u0, v0, u1, v1, inclusive pixel bounds
    class_ids: np.ndarray  # N int32, index into CLASS_NAMES
    confidences: np.ndarray  # N float32 in [0, 1]
    truth_ids: np.ndarray | None = field(default=None)  # N int64, -1 = unknown

    def __post_init__(self) -> None:
        boxes = _frozen_array(self.boxes_px, np.float32, (4,), "boxes_px")
        n = boxes.shape[0]
        class_ids = _frozen_array(self.class_ids, np.int32, (), "class_ids")
        confidences = _frozen_array(self.confidences, np.float32, (), "confidences")
        truth = np.full(n, -1, np.int64) if self.truth_ids is None else self.truth_ids
        truth_ids = _frozen_array(truth, np.int64, (), "truth_ids")
        for name, arr in (("class_ids", class_ids), ("confidences", confidences), ("truth_ids", truth_ids)):
            if arr.shape[0] != n:
                raise ValueError(f"Detections.{name} has {arr.shape[0]} entries for {n} boxes")
        if n and (class_ids.min() < 0 or class_ids.max() >= len(CLASS_NAMES)):
            raise ValueError(f"Detections.class_ids must index CLASS_NAMES (0..{len(CLASS_NAMES) - 1})")
        object.__setattr__(self, "boxes_px", boxes)
        object.__setattr__(self, "class_ids", class_ids)
        object.__setattr__(self, "confidences", confidences)
        object.__setattr__(self, "truth_ids", truth_ids)

    @classmethod
    def empty(cls) -> "Detections":
        return cls(np.zeros((0, 4), np.float32), np.zeros(0, np.int32), np.zeros(0, np.float32))

    def __len__(self) -> int:
        return int(self.boxes_px.shape[0])

    @property
    def class_names(self) -> list[str]:
        return [CLASS_NAMES[i] for i in self.class_ids]


class Detector(Protocol):
    """What the pipeline calls, whichever detector it was given."""

    def detect_frame(self, frame: Frame) -> Detections: ...


# ---------------------------------------------------------------------------------------------- metadata


@dataclass(frozen=True)
class DetectorMetadata:
    """A detector model's self-description, parsed and checked from its ``metadata_props``."""

    classes: tuple[str, ...]
    input_size_wh: tuple[int, int]
    scale: float
    mean_rgb: tuple[float, float, float]
    std_rgb: tuple[float, float, float]
    anchors_px: tuple[tuple[tuple[float, float], ...], ...]  # per head, per anchor (w, h) in input pixels
    strides: tuple[int, ...]
    version: str

    @classmethod
    def from_props(cls, props: Mapping[str, str], path: Path | str) -> "DetectorMetadata":
        def bad(key: str, why: str) -> ModelError:
            return ModelError(f"{path}: model metadata {key!r} {why}")

        for key in META_KEYS:
            if key not in props:
                raise bad(key, "is missing (a LiveMap detector needs " + ", ".join(META_KEYS) + ")")

        def parse(key: str) -> Any:
            try:
                return json.loads(props[key])
            except (json.JSONDecodeError, TypeError):
                raise bad(key, f"is not valid JSON: {props[key]!r}") from None

        kind = props[META_PREFIX + "kind"]
        if kind != DETECTOR_KIND:
            raise bad(META_PREFIX + "kind", f"must be {DETECTOR_KIND!r}, got {kind!r}")

        key = META_PREFIX + "classes"
        classes = parse(key)
        if not isinstance(classes, list) or not classes or not all(isinstance(c, str) for c in classes):
            raise bad(key, f"must be a non-empty JSON list of class names, got {props[key]!r}")
        unknown = [c for c in classes if c not in CLASS_INDEX]
        if unknown:
            raise bad(key, f"has classes {unknown} outside LiveMap's classes {list(CLASS_NAMES)}")
        if len(set(classes)) != len(classes):
            raise bad(key, f"repeats a class: {classes}")

        key = META_PREFIX + "strides"
        strides = parse(key)
        if (not isinstance(strides, list) or not strides
                or not all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in strides)):
            raise bad(key, f"must be a non-empty JSON list of positive integers, got {props[key]!r}")

        key = META_PREFIX + "input_size"
        size = parse(key)
        if (not isinstance(size, list) or len(size) != 2
                or not all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in size)):
            raise bad(key, f"must be a JSON [width, height] of positive integers, got {props[key]!r}")
        if any(s % stride for s in size for stride in strides):
            raise bad(key, f"{size} must be divisible by every stride {strides}")

        scale, mean, std = metadata_normalisation(path, dict(props))

        key = META_PREFIX + "anchors"
        anchors = parse(key)
        try:
            anchors_px = tuple(tuple((float(w), float(h)) for w, h in head) for head in anchors)
        except (TypeError, ValueError):
            raise bad(key, f"must be JSON, per head, a list of [w, h] pairs, got {props[key]!r}") from None
        if len(anchors_px) != len(strides) or not all(anchors_px):
            raise bad(key, f"must give a non-empty anchor list for each of the {len(strides)} heads, "
                           f"got {len(anchors_px)} heads")
        if not all(math.isfinite(v) and v > 0 for head in anchors_px for pair in head for v in pair):
            raise bad(key, "anchor sizes must be positive and finite")

        version = props[META_PREFIX + "version"]
        if not version.strip():
            raise bad(META_PREFIX + "version", "is empty")
        return cls(tuple(classes), (size[0], size[1]), scale, mean, std, anchors_px,  # type: ignore[arg-type]
                   tuple(strides), version)

    def head_shapes(self) -> list[tuple[int, int, int, int]]:
        """The output shape each head must have, in head order."""
        w, h = self.input_size_wh
        n_out = 5 + len(self.classes)
        return [(1, len(a) * n_out, h // s, w // s) for a, s in zip(self.anchors_px, self.strides)]

    def as_dict(self) -> dict[str, Any]:
        return {"kind": DETECTOR_KIND, "classes": list(self.classes), "input_size": list(self.input_size_wh),
                "normalisation": {"scale": self.scale, "mean": list(self.mean_rgb), "std": list(self.std_rgb)},
                "anchors": [[list(p) for p in head] for head in self.anchors_px], "strides": list(self.strides),
                "version": self.version}


# ---------------------------------------------------------------------------------------------- letterbox


@dataclass(frozen=True)
class Letterbox:
    """How an image was fitted into the network input: ``input = image * scale + pad`` per axis (edges)."""

    scale_x: float
    scale_y: float
    pad_left_px: int
    pad_top_px: int


def letterbox(image: np.ndarray, size_wh: tuple[int, int]) -> tuple[np.ndarray, Letterbox]:
    """Fit an image into ``size_wh`` keeping its aspect ratio, centred on grey (ultralytics' LetterBox)."""
    h0, w0 = image.shape[:2]
    w, h = size_wh
    ratio = min(w / w0, h / h0)
    new_w, new_h = max(1, int(round(w0 * ratio))), max(1, int(round(h0 * ratio)))
    if (new_w, new_h) != (w0, h0):
        image = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    dw, dh = (w - new_w) / 2.0, (h - new_h) / 2.0
    top, left = int(round(dh - 0.1)), int(round(dw - 0.1))
    bottom, right = h - new_h - top, w - new_w - left
    out = cv2.copyMakeBorder(image, top, bottom, left, right, cv2.BORDER_CONSTANT,
                             value=(LETTERBOX_PAD_VALUE,) * 3)
    return out, Letterbox(new_w / w0, new_h / h0, left, top)


def _check_image(color_rgb: Any) -> np.ndarray:
    if not isinstance(color_rgb, np.ndarray):
        raise ValueError(f"colour image must be a numpy array, got {type(color_rgb).__name__}")
    if color_rgb.dtype != np.uint8 or color_rgb.ndim != 3 or color_rgb.shape[2] != 3 or min(color_rgb.shape[:2]) < 1:
        raise ValueError(f"colour image must be an H x W x 3 uint8 RGB array, got shape {color_rgb.shape} "
                         f"dtype {color_rgb.dtype}")
    return np.ascontiguousarray(color_rgb)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        return 1.0 / (1.0 + np.exp(-x))


# ---------------------------------------------------------------------------------------------- ONNX


class OnnxDetector:
    """A YOLOv3-style detector from a self-describing ONNX file, run with onnxruntime.

    ``providers`` is an order of preference; those this onnxruntime build lacks are skipped and the CPU is
    always the last resort. One log line says what was wanted and what is used.
    ``nms_class_groups`` lists LiveMap classes suppressed across one another (one box per object when the
    model hesitates between them); by default NMS is per class, as COCO-style evaluation expects.
    """

    def __init__(self, path, providers: Sequence[str] = DEFAULT_PROVIDERS, conf_threshold: float = 0.25,
                 iou_threshold: float = 0.45, max_detections: int = 300,
                 nms_class_groups: Sequence[Sequence[str]] = (), session_options: Any = None):
        self.path = Path(path)
        if not 0.0 <= conf_threshold <= 1.0 or not 0.0 <= iou_threshold <= 1.0:
            raise ValueError(f"thresholds must be in [0, 1], got conf {conf_threshold}, iou {iou_threshold}")
        if max_detections < 1:
            raise ValueError(f"max_detections must be positive, got {max_detections}")
        self.conf_threshold = float(conf_threshold)
        self.iou_threshold = float(iou_threshold)
        self.max_detections = int(max_detections)
        self.providers_wanted = tuple(providers)
        self.counters: dict[str, int] = {"frames": 0, "detections": 0, "nonfinite_predictions": 0,
                                         "bad_images": 0}
        self.last_timings_ms: dict[str, float] = {"preprocess_ms": 0.0, "inference_ms": 0.0, "postprocess_ms": 0.0}

        self.session, self.metadata_props = open_session(self.path, self.providers_wanted, log, session_options)
        self.providers = tuple(self.session.get_providers())
        self.meta = DetectorMetadata.from_props(self.metadata_props, self.path)
        self._check_graph()
        self._set_classes(np.array([CLASS_INDEX[c] for c in self.meta.classes], np.int32), nms_class_groups)
        self._mul = (self.meta.scale / np.array(self.meta.std_rgb, np.float32)).astype(np.float32)
        self._sub = (np.array(self.meta.mean_rgb, np.float32) / np.array(self.meta.std_rgb, np.float32))
        self._anchors = [np.array(a, np.float32) for a in self.meta.anchors_px]

    def _set_classes(self, class_map: np.ndarray, nms_class_groups: Sequence[Sequence[str]]) -> None:
        """Model output class -> LiveMap class index, and -> the key NMS suppresses within."""
        self._class_map = class_map
        self.nms_class_groups = [list(g) for g in nms_class_groups]
        self._nms_key = np.array(class_group_ids(self.nms_class_groups), np.int32)[class_map]

    def _check_graph(self) -> None:
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        w, h = self.meta.input_size_wh
        if len(inputs) != 1:
            raise ModelError(f"{self.path}: a detector has one input, this model has {len(inputs)}")
        inp = inputs[0]
        dtypes = {"tensor(float)": np.float32, "tensor(float16)": np.float16}
        if inp.type not in dtypes:
            raise ModelError(f"{self.path}: input {inp.name!r} must be float32 or float16, got {inp.type}")
        self._input_name, self._input_dtype = inp.name, dtypes[inp.type]
        if not _shape_matches(inp.shape, (1, 3, h, w)):
            raise ModelError(f"{self.path}: input {inp.name!r} has shape {inp.shape}; 'livemap.input_size' "
                             f"{[w, h]} needs (1, 3, {h}, {w})")
        expected = self.meta.head_shapes()
        if len(outputs) != len(expected):
            raise ModelError(f"{self.path}: {len(outputs)} outputs for {len(expected)} heads "
                             f"('livemap.strides' {list(self.meta.strides)})")
        for out, shape, stride in zip(outputs, expected, self.meta.strides):
            if not _shape_matches(out.shape, shape):
                raise ModelError(f"{self.path}: output {out.name!r} has shape {out.shape}; the stride-{stride} "
                                 f"head ('livemap.anchors', 'livemap.classes') needs {shape}")
        self._output_names = [o.name for o in outputs]

    def describe(self) -> dict[str, Any]:
        """The model's metadata and the providers actually in use (for logs, status pages and profiles)."""
        return {"path": str(self.path), "metadata": self.meta.as_dict(), "metadata_props": dict(self.metadata_props),
                "providers": list(self.providers), "providers_wanted": list(self.providers_wanted),
                "input": self._input_name, "outputs": list(self._output_names),
                "conf_threshold": self.conf_threshold, "iou_threshold": self.iou_threshold,
                "nms_class_groups": self.nms_class_groups,
                "max_detections": self.max_detections}

    def preprocess(self, color_rgb: np.ndarray) -> tuple[np.ndarray, Letterbox]:
        """Letterbox and normalise to the model's NCHW input."""
        boxed, lb = letterbox(color_rgb, self.meta.input_size_wh)
        chw = boxed.transpose(2, 0, 1)  # a view; each channel is scaled straight into the blob (4x faster)
        x = np.empty((1,) + chw.shape, np.float32)
        for c in range(3):
            np.multiply(chw[c], self._mul[c], out=x[0, c], casting="unsafe")
            x[0, c] -= self._sub[c]
        return (x if self._input_dtype == np.float32 else x.astype(self._input_dtype)), lb

    def detect(self, color_rgb: np.ndarray) -> Detections:
        """Detect objects in an H x W x 3 uint8 RGB image; per-step times go to ``last_timings_ms``."""
        t0 = time.perf_counter()
        try:
            image = _check_image(color_rgb)
        except ValueError:
            self.counters["bad_images"] += 1
            raise
        x, lb = self.preprocess(image)
        t1 = time.perf_counter()
        outputs = self.session.run(self._output_names, {self._input_name: x})
        t2 = time.perf_counter()
        dets = self.postprocess(outputs, lb, image.shape[1], image.shape[0])
        t3 = time.perf_counter()
        self.last_timings_ms = {"preprocess_ms": (t1 - t0) * 1e3, "inference_ms": (t2 - t1) * 1e3,
                                "postprocess_ms": (t3 - t2) * 1e3}
        self.counters["frames"] += 1
        self.counters["detections"] += len(dets)
        return dets

    def detect_frame(self, frame: Frame) -> Detections:
        return self.detect(frame.color)

    def postprocess(self, outputs: Sequence[np.ndarray], lb: Letterbox, width_px: int, height_px: int) -> Detections:
        """YOLOv3 decoding, confidence threshold, class-aware NMS, letterbox undone, clipped to the image."""
        n_cls = len(self.meta.classes)
        boxes_l, scores_l, cls_l = [], [], []
        for raw, shape, stride, anchors in zip(outputs, self.meta.head_shapes(), self.meta.strides, self._anchors):
            raw = np.asarray(raw)
            if raw.shape != shape:
                raise ModelError(f"{self.path}: the stride-{stride} head produced shape {raw.shape}, expected {shape}")
            n_a, gh, gw = len(anchors), shape[2], shape[3]
            rows = raw.reshape(n_a, 5 + n_cls, gh * gw).transpose(0, 2, 1).reshape(-1, 5 + n_cls).astype(np.float32)
            finite = np.isfinite(rows).all(axis=1)
            with np.errstate(invalid="ignore"):
                obj = _sigmoid(rows[:, 4])
                idx = np.flatnonzero(finite & (obj >= self.conf_threshold))
            if idx.size == 0:
                self.counters["nonfinite_predictions"] += int((~finite).sum())
                continue
            cand = rows[idx]
            cls_prob = _sigmoid(cand[:, 5:])
            best = cls_prob.argmax(axis=1)
            score = obj[idx] * cls_prob[np.arange(idx.size), best]
            a, cell = np.divmod(idx, gh * gw)
            gy, gx = np.divmod(cell, gw)
            with np.errstate(over="ignore"):
                cx = (_sigmoid(cand[:, 0]) + gx) * stride
                cy = (_sigmoid(cand[:, 1]) + gy) * stride
                bw = anchors[a, 0] * np.exp(cand[:, 2])
                bh = anchors[a, 1] * np.exp(cand[:, 3])
            box = np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], axis=1)
            ok = np.isfinite(box).all(axis=1)  # exp overflow is as unusable as a NaN
            self.counters["nonfinite_predictions"] += int((~finite).sum() + (~ok).sum())
            keep = ok & (score >= self.conf_threshold)
            boxes_l.append(box[keep])
            scores_l.append(score[keep])
            cls_l.append(best[keep])
        if not boxes_l:
            return Detections.empty()
        boxes = np.concatenate(boxes_l).astype(np.float64)
        scores = np.concatenate(scores_l).astype(np.float32)
        classes = np.concatenate(cls_l).astype(np.int32)
        if scores.size == 0:
            return Detections.empty()

        # Letterbox undone and clipped to the image, in edge coordinates; boxes wholly in the padding go.
        boxes[:, [0, 2]] = np.clip((boxes[:, [0, 2]] - lb.pad_left_px) / lb.scale_x, 0.0, width_px)
        boxes[:, [1, 3]] = np.clip((boxes[:, [1, 3]] - lb.pad_top_px) / lb.scale_y, 0.0, height_px)
        inside = (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
        boxes, scores, classes = boxes[inside], scores[inside], classes[inside]
        if scores.size > MAX_NMS_CANDIDATES:
            top = np.argsort(-scores, kind="stable")[:MAX_NMS_CANDIDATES]
            boxes, scores, classes = boxes[top], scores[top], classes[top]
        if scores.size == 0:
            return Detections.empty()

        xywh = np.concatenate([boxes[:, :2], boxes[:, 2:] - boxes[:, :2]], axis=1)
        kept = np.asarray(cv2.dnn.NMSBoxesBatched(xywh, scores, self._nms_key[classes], 0.0, self.iou_threshold,
                                                  top_k=self.max_detections), dtype=np.int64).reshape(-1)
        kept = kept[np.argsort(-scores[kept], kind="stable")][: self.max_detections]
        edges = boxes[kept]
        inclusive = np.stack([edges[:, 0], edges[:, 1], np.maximum(edges[:, 2] - 1.0, edges[:, 0]),
                              np.maximum(edges[:, 3] - 1.0, edges[:, 1])], axis=1)
        return Detections(inclusive, self._class_map[classes[kept]], scores[kept])


def _shape_matches(declared: Sequence[Any], expected: Sequence[int]) -> bool:
    """A declared ONNX shape matches if its rank does and every fixed dimension does (symbolic ones match)."""
    if len(declared) != len(expected):
        return False
    return all(not isinstance(d, int) or d == e for d, e in zip(declared, expected))


# ---------------------------------------------------------------------------------------------- oracle


def frame_rng(seed: int, vehicle_id: str, index: int) -> np.random.Generator:
    """A generator seeded from a frame's identity, stable across processes and machines (no ``hash()``)."""
    digest = hashlib.blake2b(f"{int(seed)}\x00{vehicle_id}\x00{int(index)}".encode(), digest_size=16).digest()
    return np.random.default_rng(int.from_bytes(digest, "little"))


class OracleDetector:
    """Detections from ground truth, optionally degraded, for evaluating the stages after detection.

    ``false_positive_rate`` is the mean number of false positives per frame (Poisson); ``miss_rate`` the
    chance each true detection is dropped; ``box_noise_px`` the std of Gaussian noise on each box side.
    """

    def __init__(self, min_visible_fraction: float = 0.3, min_box_px: float = 6, max_range_m: float = 50.0,
                 box_noise_px: float = 0.0, miss_rate: float = 0.0, false_positive_rate: float = 0.0, seed: int = 0):
        if not 0.0 <= min_visible_fraction <= 1.0:
            raise ValueError(f"min_visible_fraction must be in [0, 1], got {min_visible_fraction}")
        if not 0.0 <= miss_rate <= 1.0:
            raise ValueError(f"miss_rate must be in [0, 1], got {miss_rate}")
        for name, value in (("min_box_px", min_box_px), ("box_noise_px", box_noise_px),
                            ("false_positive_rate", false_positive_rate)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and non-negative, got {value}")
        if math.isnan(max_range_m) or max_range_m <= 0:
            raise ValueError(f"max_range_m must be positive (inf: no limit), got {max_range_m}")
        self.min_visible_fraction = float(min_visible_fraction)
        self.min_box_px = float(min_box_px)
        self.max_range_m = float(max_range_m)
        self.box_noise_px = float(box_noise_px)
        self.miss_rate = float(miss_rate)
        self.false_positive_rate = float(false_positive_rate)
        self.seed = int(seed)

    def detect_frame(self, frame: Frame) -> Detections:
        width, height = frame.intrinsics.width, frame.intrinsics.height  # works without loaded images
        cam_pos = np.asarray(frame.cam_to_world, np.float64)[:3, 3]
        rows = []
        for obj in frame.objects:
            if not observable(obj, cam_pos, self.min_visible_fraction, self.min_box_px, self.max_range_m):
                continue
            rows.append((obj.bbox, CLASS_INDEX[obj.cls],
                         min(max(obj.visible_fraction, MIN_ORACLE_CONFIDENCE), 1.0), obj.id))
        boxes = np.array([r[0] for r in rows], np.float64).reshape(-1, 4)
        classes = np.array([r[1] for r in rows], np.int32)
        conf = np.array([r[2] for r in rows], np.float32)
        truth = np.array([r[3] for r in rows], np.int64)

        # Draws happen in a fixed order whatever the settings, so one frame's outcome is reproducible.
        rng = frame_rng(self.seed, frame.vehicle_id, frame.index)
        kept = rng.random(len(rows)) >= self.miss_rate
        noise = rng.normal(0.0, 1.0, size=boxes.shape) * self.box_noise_px
        boxes = boxes + noise
        n_fp = int(rng.poisson(self.false_positive_rate)) if self.false_positive_rate > 0 else 0
        fp_boxes, fp_cls, fp_conf = self._false_positives(rng, n_fp, width, height)

        boxes = np.concatenate([boxes[kept], fp_boxes])
        boxes[:, [0, 2]] = np.clip(boxes[:, [0, 2]], 0.0, width - 1.0)
        boxes[:, [1, 3]] = np.clip(boxes[:, [1, 3]], 0.0, height - 1.0)
        boxes = np.concatenate([np.minimum(boxes[:, :2], boxes[:, 2:]), np.maximum(boxes[:, :2], boxes[:, 2:])], 1)
        classes = np.concatenate([classes[kept], fp_cls])
        conf = np.concatenate([conf[kept], fp_conf])
        truth = np.concatenate([truth[kept], np.full(n_fp, -1, np.int64)])
        order = np.argsort(-conf, kind="stable")
        return Detections(boxes[order], classes[order], conf[order], truth[order])

    def _false_positives(self, rng: np.random.Generator, n: int, width: int,
                         height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``n`` boxes of random class and place, at least ``min_box_px`` wide, with low confidence."""
        side_min = max(self.min_box_px, 1.0)
        bw = rng.uniform(side_min, max(side_min, width / 4.0), n)
        bh = rng.uniform(side_min, max(side_min, height / 4.0), n)
        u0 = rng.uniform(0.0, np.maximum(width - bw, 0.0))
        v0 = rng.uniform(0.0, np.maximum(height - bh, 0.0))
        boxes = np.stack([u0, v0, u0 + bw - 1.0, v0 + bh - 1.0], axis=1).reshape(-1, 4)
        classes = rng.integers(0, len(CLASS_NAMES), n).astype(np.int32)
        conf = rng.uniform(MIN_ORACLE_CONFIDENCE, 0.5, n).astype(np.float32)
        return boxes, classes, conf
