"""Export a trace's ground truth as training data: a YOLO detection dataset, or identity-labelled crops.

``export_yolo`` writes ``images/{train,val}``, ``labels/{train,val}`` and ``data.yaml`` (Ultralytics layout);
``export_crops`` writes ``crops/<object_id>/<vehicle>_<index>.png`` and ``crops.csv`` (``models.crops``) for
re-identification.
Both read the trace with ``livemap.trace`` (so a missing or corrupt file raises its ``TraceError``), keep
the objects that pass the same visibility and size filter (``kept_objects``), write into a temporary folder
renamed into place at the end (``AtomicDir``) and put a ``summary.json`` beside the data.
"""

from __future__ import annotations

import csv
import math
import os
import shutil
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Sequence

import cv2
import numpy as np
import yaml
from tqdm import tqdm

from livemap.classes import CLASS_NAMES, class_index
from livemap.trace import AtomicDir, Frame, ObjectTruth, Trace, open_trace, read_color, write_json_atomic
from models.crops import CROPS_CSV, CROPS_CSV_COLUMNS

SPLITS = ("train", "val")
SUMMARY_FILE = "summary.json"
DATA_YAML = "data.yaml"



class ExportError(ValueError):
    """A request the exporter refuses (an output folder inside the trace, a setting out of range)."""


Box = tuple[float, float, float, float]  # u0, v0, u1, v1 in pixels, inclusive


@dataclass(frozen=True)
class FrameItem:
    """One frame in its vehicle's time order: metadata (no images in ``frame``), its colour file and image."""

    frame: Frame
    color_path: Path
    color_rgb: np.ndarray  # H x W x 3 uint8, read and checked by ``livemap.trace.read_color``
    rank: int  # position in the vehicle's frames sorted by time, 0 = first
    n_frames: int  # frames of this vehicle

    @property
    def stem(self) -> str:
        """File stem shared by the exported files of this frame: ``<vehicle>_<index:06d>``."""
        return f"{self.frame.vehicle_id}_{self.frame.index:06d}"


# ---------------------------------------------------------------------------------------------- shared


def kept_objects(frame: Frame, min_visible_fraction: float, min_box_px: float) -> list[tuple[ObjectTruth, Box]]:
    """Objects of ``frame`` with a box, enough visibility and a box (clipped to the image) at least
    ``min_box_px`` wide and tall; each with its clipped box."""
    width_px, height_px = frame.intrinsics.width, frame.intrinsics.height
    kept = []
    for obj in frame.objects:
        if obj.bbox is None or obj.visible_fraction < min_visible_fraction:
            continue
        u0, v0, u1, v1 = obj.bbox
        box = (max(u0, 0.0), max(v0, 0.0), min(u1, width_px - 1.0), min(v1, height_px - 1.0))
        box_w_px, box_h_px = box_size_px(box)
        if box_w_px >= min_box_px and box_h_px >= min_box_px:
            kept.append((obj, box))
    return kept


def box_size_px(box: Box) -> tuple[float, float]:
    """Width and height of an inclusive pixel box (a one-pixel box is 1 x 1)."""
    u0, v0, u1, v1 = box
    return u1 - u0 + 1.0, v1 - v0 + 1.0


def _iter_frames(trace: Trace, desc: str, progress: bool) -> Iterator[FrameItem]:
    """Every frame of every vehicle, each vehicle's in time order, with its colour image read and checked."""
    per_vehicle: list[list[tuple[Frame, Path]]] = []
    for vehicle_id in trace.vehicles:
        vdir = trace.path / "vehicles" / vehicle_id
        records = trace.frame_records(vehicle_id)
        frames = list(trace.frames(vehicle_id, load_images=False))  # checks every record
        pairs = [(frame, vdir / str(rec["color"])) for frame, rec in zip(frames, records)]
        per_vehicle.append(sorted(pairs, key=lambda pair: (pair[0].t_s, pair[0].index)))
    total = sum(len(pairs) for pairs in per_vehicle)
    with tqdm(total=total, desc=desc, unit="frame", disable=not progress) as bar:
        for pairs in per_vehicle:
            for rank, (frame, color_path) in enumerate(pairs):
                color_rgb = read_color(color_path, frame.intrinsics)
                yield FrameItem(frame, color_path, color_rgb, rank, len(pairs))
                bar.update(1)


def _check_paths(trace_dir: Path, out_dir: Path) -> None:
    """Refuse an output folder that is, contains or lies inside the trace (overwriting would destroy it)."""
    trace_abs, out_abs = trace_dir.resolve(), out_dir.resolve()
    if out_abs == trace_abs or out_abs in trace_abs.parents or trace_abs in out_abs.parents:
        raise ExportError(f"{out_dir}: the output folder must be outside the trace folder {trace_dir}")


def _export(trace_dir, out_dir, overwrite: bool, write: Callable[[Trace, Path, Path], dict]) -> dict:
    """Open the trace, run ``write(trace, tmp_dir, final_dir)`` and commit; nothing is left on failure.

    ``write`` returns the summary, stored as ``summary.json`` and returned with the paths added.
    """
    trace = open_trace(trace_dir)
    out_dir = Path(out_dir)
    _check_paths(trace.path, out_dir)
    atomic = AtomicDir(out_dir, overwrite=overwrite)
    try:
        summary = {"trace": str(trace.path.resolve()), "out": str(out_dir.resolve()),
                   **write(trace, atomic.tmp, out_dir.resolve())}
        write_json_atomic(atomic.tmp / SUMMARY_FILE, summary)
        atomic.commit()
    except BaseException:
        atomic.abort()
        raise
    return summary


def _link_or_copy(src: Path, dst: Path) -> None:
    """Hard-link ``src`` to ``dst`` where the filesystem allows it, else copy the bytes."""
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def _write_png(path: Path, rgb: np.ndarray) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)):
        raise OSError(f"{path}: could not be written")


# ---------------------------------------------------------------------------------------------- YOLO


def yolo_label_line(class_idx: int, box: Box, width_px: int, height_px: int) -> str:
    """``class cx cy w h`` normalised by the image size; pixel ``i`` spans ``[i, i + 1)`` in YOLO's frame."""
    u0, v0, u1, v1 = box
    box_w_px, box_h_px = box_size_px(box)
    cx, cy = (u0 + u1 + 1.0) / 2.0 / width_px, (v0 + v1 + 1.0) / 2.0 / height_px
    w, h = box_w_px / width_px, box_h_px / height_px
    return f"{class_idx} {cx:.6f} {cy:.6f} {w:.6f} {h:.6f}"


def n_val_frames(n_frames: int, val_fraction: float) -> int:
    """How many of a vehicle's last frames go to val."""
    return min(n_frames, int(round(n_frames * val_fraction)))


def export_yolo(
    trace_dir,
    out_dir,
    *,
    val_fraction: float = 0.2,
    min_visible_fraction: float = 0.3,
    min_box_px: float = 4,
    classes: Sequence[str] = CLASS_NAMES,
    overwrite: bool = False,
    progress: bool = True,
) -> dict:
    """Write a YOLO dataset of the trace's colour images and ground-truth boxes; returns the summary.

    The last ``val_fraction`` of each vehicle's frames (by time) form the val split, so the splits share no
    near-identical neighbouring frames. Objects whose class is not in ``classes`` are left out; their
    class index is the position in ``classes``. Frames without kept objects get an empty label file.
    """
    if not 0.0 <= val_fraction <= 1.0:
        raise ExportError(f"val_fraction must be in [0, 1], got {val_fraction}")
    names = [CLASS_NAMES[class_index(name)] for name in classes]
    if not names or len(set(names)) != len(names):
        raise ExportError(f"classes must be distinct and non-empty, got {list(classes)}")
    index_of = {name: i for i, name in enumerate(names)}

    def write(trace: Trace, root: Path, final_root: Path) -> dict:
        for kind in ("images", "labels"):
            for split in SPLITS:
                (root / kind / split).mkdir(parents=True)
        images, backgrounds, objects = Counter(), Counter(), Counter()
        per_class = {split: dict.fromkeys(names, 0) for split in SPLITS}
        filtered = 0
        for item in _iter_frames(trace, "export-yolo", progress):
            frame = item.frame
            split = "val" if item.rank >= item.n_frames - n_val_frames(item.n_frames, val_fraction) else "train"
            kept = [(obj, box) for obj, box in kept_objects(frame, min_visible_fraction, min_box_px)
                    if obj.cls in index_of]
            filtered += sum(obj.bbox is not None for obj in frame.objects) - len(kept)
            lines = [yolo_label_line(index_of[obj.cls], box, frame.intrinsics.width, frame.intrinsics.height)
                     for obj, box in kept]
            _link_or_copy(item.color_path, root / "images" / split / f"{item.stem}.png")
            (root / "labels" / split / f"{item.stem}.txt").write_text(
                "".join(line + "\n" for line in lines), encoding="utf-8")
            images[split] += 1
            backgrounds[split] += not kept
            objects[split] += len(kept)
            for obj, _ in kept:
                per_class[split][obj.cls] += 1
        data = {"path": str(final_root), "train": "images/train", "val": "images/val", "nc": len(names),
                "names": names}
        (root / DATA_YAML).write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
        return {
            "splits": {split: {"images": images[split], "background_images": backgrounds[split],
                               "objects": objects[split], "objects_per_class": per_class[split]}
                       for split in SPLITS},
            "filtered_objects": filtered,
            "settings": {"val_fraction": val_fraction, "min_visible_fraction": min_visible_fraction,
                         "min_box_px": min_box_px, "classes": names},
        }

    return _export(trace_dir, out_dir, overwrite, write)


# ---------------------------------------------------------------------------------------------- crops


def crop_window(box: Box, pad_fraction: float, width_px: int, height_px: int) -> tuple[int, int, int, int]:
    """Integer pixel window ``(c0, r0, c1, r1)``, exclusive end, of ``box`` padded on each side by
    ``pad_fraction`` of its width (columns) and height (rows), clipped to the image."""
    u0, v0, u1, v1 = box
    box_w_px, box_h_px = box_size_px(box)
    pad_u_px, pad_v_px = int(round(pad_fraction * box_w_px)), int(round(pad_fraction * box_h_px))
    c0, r0 = max(0, math.floor(u0) - pad_u_px), max(0, math.floor(v0) - pad_v_px)
    c1, r1 = min(width_px, math.ceil(u1) + pad_u_px + 1), min(height_px, math.ceil(v1) + pad_v_px + 1)
    return c0, r0, c1, r1


def export_crops(
    trace_dir,
    out_dir,
    *,
    min_visible_fraction: float = 0.5,
    min_box_px: float = 8,
    pad_fraction: float = 0.1,
    resize_px: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> dict:
    """Write one colour crop per kept object per frame, grouped by object id, and ``crops.csv``.

    Crops are the box padded by ``pad_fraction`` of its size, clipped to the image, and resized to
    ``resize_px`` x ``resize_px`` (``cv2.INTER_AREA``) when given. Returns the summary.
    """
    if pad_fraction < 0:
        raise ExportError(f"pad_fraction must be >= 0, got {pad_fraction}")
    if resize_px is not None and resize_px < 1:
        raise ExportError(f"resize_px must be a positive size or None, got {resize_px}")

    def write(trace: Trace, root: Path, final_root: Path) -> dict:
        (root / "crops").mkdir()
        crops_per_class = dict.fromkeys(CLASS_NAMES, 0)
        object_cls: dict[int, str] = {}
        object_vehicles: dict[int, set[str]] = defaultdict(set)
        with open(root / CROPS_CSV, "w", newline="", encoding="utf-8") as fh:
            writer = csv.writer(fh)
            writer.writerow(CROPS_CSV_COLUMNS)
            for item in _iter_frames(trace, "export-crops", progress):
                frame = item.frame
                camera_m = frame.cam_to_world[:3, 3]
                for obj, box in kept_objects(frame, min_visible_fraction, min_box_px):
                    c0, r0, c1, r1 = crop_window(box, pad_fraction, frame.intrinsics.width,
                                                 frame.intrinsics.height)
                    crop = item.color_rgb[r0:r1, c0:c1]
                    if resize_px is not None:
                        crop = cv2.resize(crop, (resize_px, resize_px), interpolation=cv2.INTER_AREA)
                    rel = Path("crops") / str(obj.id) / f"{item.stem}.png"
                    (root / rel).parent.mkdir(exist_ok=True)
                    _write_png(root / rel, crop)
                    distance_m = float(np.linalg.norm(np.asarray(obj.center_m) - camera_m))
                    writer.writerow([rel.as_posix(), obj.id, obj.cls, frame.vehicle_id, frame.index, frame.t_s,
                                     *obj.bbox, obj.visible_fraction, round(distance_m, 4)])
                    crops_per_class[obj.cls] += 1
                    object_cls[obj.id] = obj.cls
                    object_vehicles[obj.id].add(frame.vehicle_id)
        return {
            "crops": sum(crops_per_class.values()),
            "crops_per_class": crops_per_class,
            "objects": len(object_cls),
            "objects_per_class": {name: sum(c == name for c in object_cls.values()) for name in CLASS_NAMES},
            "objects_seen_by_several_vehicles": sum(len(v) > 1 for v in object_vehicles.values()),
            "settings": {"min_visible_fraction": min_visible_fraction, "min_box_px": min_box_px,
                         "pad_fraction": pad_fraction, "resize_px": resize_px},
        }

    return _export(trace_dir, out_dir, overwrite, write)
