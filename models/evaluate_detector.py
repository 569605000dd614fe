"""Detector accuracy (COCO mAP@0.5 and mAP@0.5:0.95, computed by pycocotools) and per-image latency.

A model is evaluated the way a vehicle runs it: each original image goes through the runtime detector's
``detect`` (``livemap.detection``: letterbox, normalisation, YOLOv3 decoding, confidence threshold, class-aware
NMS, letterbox undone), so the number reported is the number the runtime gets. An exported ``.onnx`` runs in
``OnnxDetector`` itself; a torch model runs in ``TorchDetector``, the same class with the torch model in
place of the onnxruntime session. Ground truth is the label files in original-image pixels.

Box conventions: labels and COCO boxes are edge coordinates (pixel ``i`` spans ``[i, i + 1)``), the
runtime's ``Detections`` are inclusive bounds, so a detection's COCO width is ``u1 + 1 - u0``.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import logging
import statistics
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from tqdm import tqdm

from livemap.classes import CLASS_INDEX, CLASS_NAMES
from livemap.detection import Detections, DetectorMetadata, OnnxDetector
from models.dataset import INPUT_SCALE, DataConfig, as_size_wh, load_data_yaml, load_samples, read_image_rgb
from models.loss import box_iou

log = logging.getLogger("models.evaluate_detector")

DEFAULT_CONF_THRESHOLD = 0.001  # mAP integrates the whole precision-recall curve: keep low-score boxes
DEFAULT_IOU_THRESHOLD = 0.6
DEFAULT_MAX_DETECTIONS = 300


# ---------------------------------------------------------------------------------------------- detectors


def runtime_class_ids(classes: Sequence[str]) -> np.ndarray:
    """The ``Detections.class_ids`` a model's classes become: LiveMap's index when every class is one of
    LiveMap's (as for an exported model), else the model's own index (a user's dataset, torch only)."""
    if all(c in CLASS_INDEX for c in classes):
        return np.array([CLASS_INDEX[c] for c in classes], np.int32)
    if len(classes) > len(CLASS_NAMES):
        raise ValueError(f"{len(classes)} classes {list(classes)} are not LiveMap's; the runtime's Detections "
                         f"hold at most {len(CLASS_NAMES)} class ids")
    return np.arange(len(classes), dtype=np.int32)


class _TorchSession:
    """The two onnxruntime ``InferenceSession`` calls ``OnnxDetector`` makes, answered by a torch model."""

    def __init__(self, model: torch.nn.Module, device: torch.device):
        self.model, self.device = model, device

    def run(self, output_names: Sequence[str], feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        (x,) = feeds.values()
        with torch.inference_mode():
            heads = self.model(torch.from_numpy(x).to(self.device))
        return [h.float().cpu().numpy() for h in heads]

    def get_providers(self) -> list[str]:
        return [f"torch:{self.device}"]


class TorchDetector(OnnxDetector):
    """``OnnxDetector`` with a torch ``YoloV3Tiny`` in place of its onnxruntime session: the same
    preprocessing, decoding and NMS, so a torch model scores what its export will score.

    The model must be in eval mode while detecting (``evaluate`` takes care of it). Input is
    ``rgb * INPUT_SCALE`` (mean 0, std 1), what ``models.dataset`` trains on.
    """

    def __init__(self, model: torch.nn.Module, classes: Sequence[str], input_size: int | Sequence[int],
                 conf_threshold: float = 0.25, iou_threshold: float = 0.45,
                 max_detections: int = DEFAULT_MAX_DETECTIONS):
        # OnnxDetector.__init__ opens a file; this sets the same state from the model instead.
        if len(classes) != getattr(model, "num_classes", len(classes)):
            raise ValueError(f"{len(classes)} class names for a model with {model.num_classes} classes")
        if not 0.0 <= conf_threshold <= 1.0 or not 0.0 <= iou_threshold <= 1.0:
            raise ValueError(f"thresholds must be in [0, 1], got conf {conf_threshold}, iou {iou_threshold}")
        self.path = Path(f"<torch {type(model).__name__}>")
        self.conf_threshold, self.iou_threshold = float(conf_threshold), float(iou_threshold)
        self.max_detections = int(max_detections)
        self.counters = {"frames": 0, "detections": 0, "nonfinite_predictions": 0, "bad_images": 0}
        self.last_timings_ms = {"preprocess_ms": 0.0, "inference_ms": 0.0, "postprocess_ms": 0.0}
        self.session, self.metadata_props = _TorchSession(model, next(model.parameters()).device), {}
        self.providers_wanted = self.providers = tuple(self.session.get_providers())
        self.meta = DetectorMetadata(tuple(classes), as_size_wh(input_size), INPUT_SCALE, (0.0, 0.0, 0.0),
                                     (1.0, 1.0, 1.0), model.anchors, tuple(model.strides), "torch")
        self._set_classes(runtime_class_ids(classes), ())  # per-class NMS, as COCO-style scoring expects
        self._mul = np.full(3, INPUT_SCALE, np.float32)
        self._sub = np.zeros(3, np.float32)
        self._anchors = [np.array(a, np.float32) for a in self.meta.anchors_px]
        self._input_name, self._input_dtype = "images", np.float32
        self._output_names = [f"head_stride{s}" for s in self.meta.strides]


# ---------------------------------------------------------------------------------------------- COCO mAP


@dataclass(frozen=True)
class ImageBoxes:
    """Boxes of one image in COCO form: ``x, y, w, h`` edges in original-image pixels, class indices of
    the dataset, and scores (1 for ground truth)."""

    width_px: int
    height_px: int
    boxes_xywh: np.ndarray  # (n, 4) float
    classes: np.ndarray  # (n,) int
    scores: np.ndarray  # (n,) float


def coco_map(truth: Sequence[ImageBoxes], detections: Sequence[ImageBoxes], num_classes: int,
             per_class_ap50: dict[int, float] | None = None,
             per_area_ap50: dict[str, float] | None = None) -> tuple[float, float]:
    """``(mAP@0.5, mAP@0.5:0.95)`` by pycocotools' COCOeval over in-memory ground truth and detections
    (image ``i`` of each list is the same image). NaN when there is no ground truth at all. A
    ``per_class_ap50`` dict receives each class's AP@0.5 (classes without ground truth left out); a
    ``per_area_ap50`` dict mAP@0.5 over COCO's box areas (``small`` under 32x32 image pixels, ``medium``,
    ``large`` over 96x96; each a mean over the classes with ground truth of that size)."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    if len(truth) != len(detections):
        raise ValueError(f"{len(truth)} ground-truth images but {len(detections)} detection images")
    images, annotations, results = [], [], []
    for image_id, (gt, det) in enumerate(zip(truth, detections), start=1):
        images.append({"id": image_id, "width": gt.width_px, "height": gt.height_px})
        for box, cls in zip(gt.boxes_xywh.tolist(), gt.classes.tolist()):
            annotations.append({"id": len(annotations) + 1, "image_id": image_id, "category_id": int(cls) + 1,
                                "bbox": box, "area": box[2] * box[3], "iscrowd": 0})
        for box, cls, score in zip(det.boxes_xywh.tolist(), det.classes.tolist(), det.scores.tolist()):
            results.append({"image_id": image_id, "category_id": int(cls) + 1, "bbox": box, "score": score})
    if not annotations:
        return float("nan"), float("nan")
    if not results:
        return 0.0, 0.0
    with contextlib.redirect_stdout(io.StringIO()):  # pycocotools prints its progress and table
        coco_gt = COCO()
        coco_gt.dataset = {"images": images, "annotations": annotations,
                           "categories": [{"id": c + 1, "name": str(c)} for c in range(num_classes)]}
        coco_gt.createIndex()
        coco_eval = COCOeval(coco_gt, coco_gt.loadRes(results), iouType="bbox")
        coco_eval.evaluate()
        coco_eval.accumulate()
        coco_eval.summarize()
    map50_95, map50 = (max(float(v), 0.0) for v in coco_eval.stats[:2])  # -1: no ground truth of any class
    if per_class_ap50 is not None:
        # precision[iou, recall, class, area, max_dets]: IoU 0.5, all areas, 100 detections; -1 = no truth
        precision = coco_eval.eval["precision"][0, :, :, 0, -1]
        for k, cat_id in enumerate(coco_eval.params.catIds):
            column = precision[:, k]
            if (column > -1).any():
                per_class_ap50[int(cat_id) - 1] = float(column[column > -1].mean())
    if per_area_ap50 is not None:
        for a, label in enumerate(coco_eval.params.areaRngLbl):
            if label == "all":
                continue
            by_class = coco_eval.eval["precision"][0, :, :, a, -1]  # (recall, class)
            aps = [by_class[:, k][by_class[:, k] > -1].mean() for k in range(by_class.shape[1])
                   if (by_class[:, k] > -1).any()]
            if aps:
                per_area_ap50[label] = float(np.mean(aps))
    return map50, map50_95


HEIGHT_BANDS_PX = (16, 32, 64)  # box heights in image pixels: under 16, 16-32, 32-64, 64 and over


def _xywh_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n, m) IoU of COCO ``x, y, w, h`` boxes (``models.loss.box_iou`` on their corners)."""
    def corners(xywh: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.concatenate([xywh[:, :2], xywh[:, :2] + xywh[:, 2:]], axis=1))

    return box_iou(corners(a), corners(b)).numpy()


def _matches(gt: ImageBoxes, det: ImageBoxes, conf_threshold: float,
             iou_threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """One image's one-to-one assignment of detections scoring at least ``conf_threshold`` to ground truth of
    their class with IoU at least ``iou_threshold`` (the assignment of most total overlap, scipy's
    ``linear_sum_assignment``): the matched truth rows, and the kept detections' mask."""
    from scipy.optimize import linear_sum_assignment

    keep = det.scores >= conf_threshold
    if not keep.any() or not len(gt.classes):
        return np.zeros(0, np.int64), keep
    iou = _xywh_iou(gt.boxes_xywh, det.boxes_xywh[keep])
    iou[gt.classes[:, None] != det.classes[keep][None, :]] = 0.0
    rows, cols = linear_sum_assignment(-iou)
    return rows[iou[rows, cols] >= iou_threshold], keep


def recall_by_height(truth: Sequence[ImageBoxes], detections: Sequence[ImageBoxes], conf_threshold: float,
                     iou_threshold: float = 0.5, bands_px: Sequence[int] = HEIGHT_BANDS_PX) -> dict[str, dict]:
    """Recall at one confidence threshold (the data plane's, where mAP integrates over all), by the truth
    boxes' height, detections matched one-to-one as in ``precision_recall_by_class``. Returns
    ``{band: {"objects": n, "recall": r}}``, bands like ``"16-32"``."""
    names = ([f"<{bands_px[0]}"] + [f"{lo}-{hi}" for lo, hi in zip(bands_px, bands_px[1:])]
             + [f">={bands_px[-1]}"])
    found, total = np.zeros(len(names), int), np.zeros(len(names), int)
    for gt, det in zip(truth, detections, strict=True):
        band = np.searchsorted(np.asarray(bands_px), gt.boxes_xywh[:, 3], side="right")
        np.add.at(total, band, 1)
        hit, _ = _matches(gt, det, conf_threshold, iou_threshold)
        np.add.at(found, band[hit], 1)
    return {name: {"objects": int(n), "recall": float(f / n) if n else None}
            for name, f, n in zip(names, found, total)}


def precision_recall_by_class(truth: Sequence[ImageBoxes], detections: Sequence[ImageBoxes], num_classes: int,
                              conf_threshold: float, iou_threshold: float = 0.5) -> dict[int, dict]:
    """Per dataset class (and ``-1`` for all together), at one confidence threshold: ground-truth objects,
    detections, true positives (detections matched one-to-one to truth of their class at IoU
    ``iou_threshold``, per image), recall and precision (None where undefined)."""
    objects, dets, hits = (np.zeros(num_classes, int) for _ in range(3))
    for gt, det in zip(truth, detections, strict=True):
        np.add.at(objects, gt.classes, 1)
        hit, keep = _matches(gt, det, conf_threshold, iou_threshold)
        np.add.at(dets, det.classes[keep], 1)
        np.add.at(hits, gt.classes[hit], 1)

    def row(n: int, d: int, h: int) -> dict:
        return {"objects": int(n), "detections": int(d), "true_positives": int(h),
                "recall": float(h / n) if n else None, "precision": float(h / d) if d else None}

    out = {c: row(objects[c], dets[c], hits[c]) for c in range(num_classes) if objects[c] or dets[c]}
    out[-1] = row(objects.sum(), dets.sum(), hits.sum())
    return out


SWEEP_THRESHOLDS = tuple(round(0.05 * k, 2) for k in range(1, 20))  # 0.05 .. 0.95


def operating_point(truth: Sequence[ImageBoxes], detections: Sequence[ImageBoxes], num_classes: int,
                    min_precision: float, thresholds: Sequence[float] = SWEEP_THRESHOLDS,
                    iou_threshold: float = 0.5) -> tuple[dict | None, list[dict]]:
    """Where a detector's confidence threshold might sit: all classes together at each of ``thresholds``
    (``precision_recall_by_class``'s ``-1`` row, with its ``conf``), and of those the lowest threshold whose
    precision is at least ``min_precision`` (the most recall at that precision; None if none reaches it)."""
    sweep = [{"conf": float(t), **precision_recall_by_class(truth, detections, num_classes, t, iou_threshold)[-1]}
             for t in thresholds]
    ok = [row for row in sweep if row["precision"] is not None and row["precision"] >= min_precision]
    return (min(ok, key=lambda row: row["conf"]) if ok else None), sweep


def truth_boxes(labels: np.ndarray, width_px: int, height_px: int) -> ImageBoxes:
    """Ground truth of one image from its normalised ``class, cx, cy, w, h`` labels."""
    scale = np.array([width_px, height_px] * 2, np.float64)
    xyxy = np.concatenate([labels[:, 1:3] - labels[:, 3:5] / 2, labels[:, 1:3] + labels[:, 3:5] / 2], axis=1) * scale
    xyxy = np.clip(xyxy, 0.0, scale)
    xywh = np.concatenate([xyxy[:, :2], xyxy[:, 2:] - xyxy[:, :2]], axis=1)
    return ImageBoxes(width_px, height_px, xywh, labels[:, 0].astype(np.int64), np.ones(len(labels)))


def detection_boxes(dets: Detections, to_dataset_class: dict[int, int], width_px: int, height_px: int) -> ImageBoxes:
    """A runtime ``Detections`` (inclusive bounds, LiveMap class ids) as COCO boxes of dataset classes."""
    b = dets.boxes_px.astype(np.float64)
    xywh = np.stack([b[:, 0], b[:, 1], b[:, 2] + 1.0 - b[:, 0], b[:, 3] + 1.0 - b[:, 1]], axis=1).reshape(-1, 4)
    classes = np.array([to_dataset_class[int(c)] for c in dets.class_ids], np.int64)
    return ImageBoxes(width_px, height_px, xywh, classes, dets.confidences.astype(np.float64))


# ---------------------------------------------------------------------------------------------- evaluate


def make_detector(model: Any, names: Sequence[str], input_size: int | Sequence[int] | None, conf_threshold: float,
                  iou_threshold: float, max_detections: int, device: torch.device | str | None = None) -> OnnxDetector:
    """The runtime detector for a torch model (run where it is), a ``.onnx`` path (onnxruntime, CPU), a
    ``.pt`` checkpoint path (loaded onto ``device``, default CPU), or an ``OnnxDetector`` (kept as it is)."""
    if isinstance(model, OnnxDetector):
        return model
    if isinstance(model, (str, Path)):
        path = Path(model)
        if path.suffix == ".onnx":
            det = OnnxDetector(path, providers=("CPUExecutionProvider",), conf_threshold=conf_threshold,
                               iou_threshold=iou_threshold, max_detections=max_detections)
            if input_size is not None and as_size_wh(input_size) != det.meta.input_size_wh:
                raise ValueError(f"{path}: the model's input size is {list(det.meta.input_size_wh)}, not "
                                 f"{list(as_size_wh(input_size))}")
            return det
        from models.train_detector import load_checkpoint

        model, checkpoint = load_checkpoint(path)
        model.to(device or "cpu")
        input_size = input_size or checkpoint.get("input_size")
        names = checkpoint.get("names", names)
    if not isinstance(model, torch.nn.Module):
        raise TypeError(f"expected a torch model, an .onnx or .pt path, or an OnnxDetector; got {type(model).__name__}")
    return TorchDetector(model, names, input_size or 416, conf_threshold, iou_threshold, max_detections)


def evaluate(model: Any, data_yaml: Path | str | DataConfig, split: str = "val",
             input_size: int | Sequence[int] | None = None, conf_threshold: float = DEFAULT_CONF_THRESHOLD,
             iou_threshold: float = DEFAULT_IOU_THRESHOLD, max_detections: int = DEFAULT_MAX_DETECTIONS,
             device: torch.device | str | None = None, progress: bool = False,
             recall_conf_threshold: float | None = None, min_precision: float | None = None) -> dict[str, Any]:
    """mAP@0.5, mAP@0.5:0.95 and the median per-image latency (``detect``: letterbox to boxes) of a model
    on a split; with ``recall_conf_threshold``, also ``recall_by_height`` at it (of the boxes the mAP run
    keeps: its NMS, not the data plane's class groups) and recall and precision by class at it (``at_conf``,
    ``precision_recall_by_class``); with ``min_precision``, the threshold sweep and the operating point at that
    precision (``operating_point``: ``sweep``, ``operating_point``). ``model``: a torch ``YoloV3Tiny`` (needs
    ``input_size``; 416 if not given), a ``.pt`` checkpoint or ``.onnx`` path (their own input size), or an
    ``OnnxDetector``. Latency is measured where
    the model runs (``providers`` in the result says where)."""
    config = data_yaml if isinstance(data_yaml, DataConfig) else load_data_yaml(data_yaml)
    samples = load_samples(config, split)
    detector = make_detector(model, config.names, input_size, conf_threshold, iou_threshold, max_detections,
                             device)
    unknown = [c for c in detector.meta.classes if c not in config.names]
    if unknown:
        raise ValueError(f"the model's classes {unknown} are not in {config.yaml_path}'s names {list(config.names)}")
    to_dataset_class = {int(rid): config.names.index(name)
                        for rid, name in zip(runtime_class_ids(detector.meta.classes), detector.meta.classes)}

    torch_model = detector.session.model if isinstance(detector, TorchDetector) else None
    was_training = torch_model.training if torch_model is not None else False
    if torch_model is not None:
        torch_model.eval()
    truth, found, latency_ms, inference_ms = [], [], [], []
    try:
        for sample in tqdm(samples, desc=f"evaluate {split}", unit="image", disable=not progress):
            rgb = read_image_rgb(sample.image_path)
            h, w = rgb.shape[:2]
            dets = detector.detect(rgb)
            latency_ms.append(sum(detector.last_timings_ms.values()))
            inference_ms.append(detector.last_timings_ms["inference_ms"])
            truth.append(truth_boxes(sample.labels, w, h))
            found.append(detection_boxes(dets, to_dataset_class, w, h))
    finally:
        if torch_model is not None:
            torch_model.train(was_training)
    per_class: dict[int, float] = {}
    per_area: dict[str, float] = {}
    map50, map50_95 = coco_map(truth, found, config.num_classes, per_class, per_area)
    objects_per_class = np.bincount(np.concatenate([t.classes for t in truth]).astype(np.int64),
                                    minlength=config.num_classes) if truth else np.zeros(config.num_classes, int)
    recall: dict[str, Any] = {}
    if recall_conf_threshold is not None:
        by_class = precision_recall_by_class(truth, found, config.num_classes, recall_conf_threshold)
        recall = {"recall_by_height": recall_by_height(truth, found, recall_conf_threshold),
                  "recall_conf_threshold": recall_conf_threshold,
                  "at_conf": {("all" if k < 0 else config.names[k]): v for k, v in by_class.items()}}
    if min_precision is not None:
        point, sweep = operating_point(truth, found, config.num_classes, min_precision)
        recall.update(min_precision=min_precision, operating_point=point, sweep=sweep)
    return {"split": split, "images": len(truth), "objects": int(sum(len(t.classes) for t in truth)),
            "detections": int(sum(len(d.classes) for d in found)), "map50": map50, "map50_95": map50_95,
            "per_class": {config.names[k]: {"ap50": ap, "objects": int(objects_per_class[k])}
                          for k, ap in sorted(per_class.items())},
            "ap50_by_area": per_area,
            "latency_ms_median": statistics.median(latency_ms), "inference_ms_median": statistics.median(inference_ms),
            "providers": list(detector.providers), "input_size": list(detector.meta.input_size_wh),
            "conf_threshold": detector.conf_threshold, "iou_threshold": detector.iou_threshold, **recall}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m models.evaluate_detector", description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True, help="a .pt checkpoint (models.train_detector) or an .onnx file")
    parser.add_argument("--data", required=True, help="data.yaml")
    parser.add_argument("--split", default="val")
    parser.add_argument("--imgsz", type=int, default=None, help="input side (default: the model's)")
    parser.add_argument("--conf", type=float, default=DEFAULT_CONF_THRESHOLD)
    parser.add_argument("--iou", type=float, default=DEFAULT_IOU_THRESHOLD)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--recall-at", type=float, default=None, metavar="CONF",
                        help="also report recall by box height, and recall and precision by class, at this "
                             "confidence (the data plane's: 0.45)")
    parser.add_argument("--min-precision", type=float, default=None, metavar="P",
                        help="also report recall and precision at confidence 0.05, 0.10, .., 0.95 and the lowest "
                             "of those whose precision is at least P (all classes together)")
    args = parser.parse_args(argv)
    if args.recall_at is not None and not 0.0 <= args.recall_at <= 1.0:
        parser.error(f"--recall-at must be in [0, 1], got {args.recall_at}")
    if args.min_precision is not None and not 0.0 <= args.min_precision <= 1.0:
        parser.error(f"--min-precision must be in [0, 1], got {args.min_precision}")
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    report = evaluate(args.model, args.data, args.split, args.imgsz, args.conf, args.iou, device=args.device,
                      progress=True, recall_conf_threshold=args.recall_at, min_precision=args.min_precision)
    json.dump(report, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
