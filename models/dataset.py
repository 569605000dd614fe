"""Read a YOLO detection dataset (what ``livemap trace export-yolo`` writes, or the Ultralytics layout) for
training and evaluating ``models.yolo.YoloV3Tiny``.

Layout: a ``data.yaml`` with ``train`` and ``val`` (a folder of images, or a list of them, relative to
``path``), ``names`` (a list, or a ``{index: name}`` mapping) and optionally ``nc``. The labels of
``.../images/<split>/x.png`` are in ``.../labels/<split>/x.txt``, one ``class cx cy w h`` line per object,
normalised by the image size, in edge coordinates (pixel ``i`` spans ``[i, i + 1)``). An image without a
label file is a background image (Ultralytics' rule); a missing label *folder* is an error.

Everything is checked when the dataset is opened, so a bad line stops a run before its first step: errors
are ``DatasetError`` naming the file (and, for a label, the line).

Images go to the network as the runtime gives them (``livemap.detection.letterbox``: aspect kept, centred,
grey 114), RGB, float in ``[0, 1]`` (``INPUT_SCALE``; mean 0, std 1). Training adds seeded augmentation: a
random scale and translation, a horizontal flip and an HSV jitter; each image's draw depends only on
``(seed, epoch, index)``, so a resumed run sees the same images as an uninterrupted one.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import cv2
import numpy as np
import torch
import yaml
from torch.utils.data import Dataset

from livemap.detection import LETTERBOX_PAD_VALUE, Letterbox, letterbox

log = logging.getLogger("models.dataset")

IMAGE_SUFFIXES: frozenset[str] = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"})
LABEL_FIELDS = 5  # class cx cy w h
INPUT_SCALE = 1.0 / 255.0  # network input = rgb * INPUT_SCALE (mean 0, std 1)
REQUIRED_YAML_KEYS: tuple[str, ...] = ("train", "val", "names")
MIN_KEPT_AREA_FRACTION = 0.2  # an augmented box cut by the border below this share of its area is dropped
MIN_BOX_SIDE_PX = 2.0


class DatasetError(ValueError):
    """The dataset is missing a file or holds a malformed one; the message names the file (and line)."""


# ---------------------------------------------------------------------------------------------- data.yaml


@dataclass(frozen=True)
class DataConfig:
    """A parsed ``data.yaml``: the dataset root, each split's image folders, and the class names."""

    yaml_path: Path
    root: Path
    splits: Mapping[str, tuple[Path, ...]]
    names: tuple[str, ...]

    @property
    def num_classes(self) -> int:
        return len(self.names)


def load_data_yaml(data_yaml: Path | str) -> DataConfig:
    """Parse and check a ``data.yaml``. A relative ``path`` is relative to the yaml's folder; a ``path``
    that does not exist while the yaml's own folder holds the splits (a moved export) falls back to it."""
    yaml_path = Path(data_yaml)
    try:
        data = yaml.safe_load(yaml_path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DatasetError(f"{yaml_path}: data.yaml does not exist") from None
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise DatasetError(f"{yaml_path}: not a readable YAML file ({exc})") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{yaml_path}: must be a YAML mapping with keys {', '.join(REQUIRED_YAML_KEYS)}")
    missing = [k for k in REQUIRED_YAML_KEYS if k not in data]
    if missing:
        raise DatasetError(f"{yaml_path}: missing key(s) {', '.join(missing)} (a dataset needs "
                           f"{', '.join(REQUIRED_YAML_KEYS)}; 'path' and 'nc' are optional)")
    names = _parse_names(yaml_path, data["names"])
    if "nc" in data and data["nc"] != len(names):
        raise DatasetError(f"{yaml_path}: nc is {data['nc']!r} but names lists {len(names)} classes")

    base = yaml_path.parent
    root = base if data.get("path") in (None, "") else base / Path(str(data["path"]))  # absolute stays absolute
    split_dirs: dict[str, tuple[Path, ...]] = {}
    for split in ("train", "val"):
        entries = data[split] if isinstance(data[split], list) else [data[split]]
        if not entries or not all(isinstance(e, str) and e for e in entries):
            raise DatasetError(f"{yaml_path}: {split} must be a folder (or a list of folders), got {data[split]!r}")
        split_dirs[split] = tuple(Path(e) for e in entries)
    if not root.is_dir() and all((base / d).is_dir() for dirs in split_dirs.values() for d in dirs):
        log.warning("%s: path %s does not exist; using the yaml's folder %s", yaml_path, root, base)
        root = base
    splits = {split: tuple(d if d.is_absolute() else root / d for d in dirs) for split, dirs in split_dirs.items()}
    return DataConfig(yaml_path, root, splits, names)


def _parse_names(yaml_path: Path, names: Any) -> tuple[str, ...]:
    if isinstance(names, dict):  # Ultralytics' {0: person, 1: bicycle}
        if sorted(names) != list(range(len(names))):
            raise DatasetError(f"{yaml_path}: names as a mapping must have keys 0..{len(names) - 1}, "
                               f"got {sorted(names)}")
        names = [names[i] for i in range(len(names))]
    if not isinstance(names, list) or not names or not all(isinstance(n, str) and n for n in names):
        raise DatasetError(f"{yaml_path}: names must be a non-empty list of class names, got {names!r}")
    if len(set(names)) != len(names):
        raise DatasetError(f"{yaml_path}: names repeats a class: {names}")
    return tuple(names)


# ---------------------------------------------------------------------------------------------- files


def label_path_for(image_path: Path) -> Path:
    """``.../images/<...>/x.png`` -> ``.../labels/<...>/x.txt`` (the last ``images`` folder is swapped)."""
    parts = list(image_path.parts)
    for i in range(len(parts) - 2, -1, -1):
        if parts[i] == "images":
            parts[i] = "labels"
            return Path(*parts).with_suffix(".txt")
    raise DatasetError(f"{image_path}: not inside an 'images' folder, so its labels folder is unknown")


def list_images(image_dir: Path) -> list[Path]:
    """Images in a split folder (recursively), sorted; the folder and its sibling labels folder must exist."""
    if not image_dir.is_dir():
        raise DatasetError(f"{image_dir}: image folder does not exist")
    label_dir = label_path_for(image_dir / "x.png").parent
    if not label_dir.is_dir():
        raise DatasetError(f"{label_dir}: label folder does not exist (the labels of {image_dir})")
    return sorted(p for p in image_dir.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())


def split_images(config: DataConfig, split: str) -> list[Path]:
    if split not in config.splits:
        raise DatasetError(f"{config.yaml_path}: no split {split!r} (has {', '.join(config.splits)})")
    images = [p for d in config.splits[split] for p in list_images(d)]
    if not images:
        raise DatasetError(f"{config.yaml_path}: the {split} split ({', '.join(map(str, config.splits[split]))}) "
                           "holds no images")
    return images


def read_labels(label_path: Path, num_classes: int) -> np.ndarray:
    """``(n, 5)`` float32 ``class, cx, cy, w, h`` (normalised) of a label file; a missing file is empty."""
    if not label_path.exists():
        return np.zeros((0, LABEL_FIELDS), np.float32)
    try:
        text = label_path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{label_path}: cannot read label file ({exc})") from None
    rows = []
    for line_no, line in enumerate(text.splitlines(), start=1):
        if line.strip():
            rows.append(parse_label_line(line, num_classes, f"{label_path}:{line_no}"))
    return np.array(rows, np.float32).reshape(-1, LABEL_FIELDS)


def parse_label_line(line: str, num_classes: int, where: str) -> tuple[float, ...]:
    """One ``class cx cy w h`` line, checked; ``where`` (file:line) prefixes every error."""
    fields = line.split()
    if len(fields) != LABEL_FIELDS:
        raise DatasetError(f"{where}: expected {LABEL_FIELDS} fields 'class cx cy w h', got {len(fields)}: {line!r}")
    try:
        values = [float(f) for f in fields]
    except ValueError:
        raise DatasetError(f"{where}: non-numeric field in {line!r}") from None
    cls, cx, cy, w, h = values
    if not cls.is_integer() or not 0 <= cls < num_classes:
        raise DatasetError(f"{where}: class {fields[0]!r} is not an integer in 0..{num_classes - 1}")
    if not all(math.isfinite(v) and 0.0 <= v <= 1.0 for v in (cx, cy, w, h)):
        raise DatasetError(f"{where}: coordinates must be normalised to [0, 1], got {line!r}")
    if w <= 0.0 or h <= 0.0:
        raise DatasetError(f"{where}: box size must be positive, got w={fields[3]} h={fields[4]}")
    return cls, cx, cy, w, h


def read_image_rgb(path: Path) -> np.ndarray:
    """An ``H x W x 3`` uint8 RGB image (what the runtime's detector takes)."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DatasetError(f"{path}: not a readable image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def as_size_wh(input_size: int | Sequence[int]) -> tuple[int, int]:
    """An input size given as one side (square) or ``(width, height)``."""
    if isinstance(input_size, (int, np.integer)):
        return int(input_size), int(input_size)
    w, h = input_size
    return int(w), int(h)


# ---------------------------------------------------------------------------------------------- augmentation


@dataclass(frozen=True)
class Augment:
    """Training augmentation (Ultralytics' defaults, scale milder for small road objects); 0 disables one."""

    flip_lr: float = 0.5  # probability of a horizontal flip
    hsv_h: float = 0.015  # hue gain range, fraction of the hue circle
    hsv_s: float = 0.7  # saturation gain range
    hsv_v: float = 0.4  # value (brightness) gain range
    scale: float = 0.3  # zoom factor drawn in [1 - scale, 1 + scale]
    translate: float = 0.1  # shift drawn in +-translate of the input size


NO_AUGMENT = Augment(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def random_affine(image: np.ndarray, boxes_xyxy: np.ndarray, rng: np.random.Generator, scale: float,
                  translate: float) -> tuple[np.ndarray, np.ndarray]:
    """Zoom about the centre and shift (grey border); boxes follow, are clipped, and those mostly cut off
    go. Returns the image and the kept boxes' row indices and coordinates as ``(index, x0, y0, x1, y1)``."""
    h, w = image.shape[:2]
    s = rng.uniform(1.0 - scale, 1.0 + scale)
    tx, ty = rng.uniform(-translate, translate) * w, rng.uniform(-translate, translate) * h
    matrix = np.array([[s, 0.0, (1.0 - s) * w / 2.0 + tx], [0.0, s, (1.0 - s) * h / 2.0 + ty]])
    image = cv2.warpAffine(image, matrix, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                           borderValue=(LETTERBOX_PAD_VALUE,) * 3)
    moved = boxes_xyxy * s + np.array([matrix[0, 2], matrix[1, 2]] * 2)
    return image, _kept_boxes(moved, w, h)


def _kept_boxes(moved: np.ndarray, w: int, h: int) -> np.ndarray:
    """Boxes clipped to a ``w x h`` image, without those mostly cut off: rows ``(index, x0, y0, x1, y1)``."""
    clipped = np.clip(moved, 0.0, [w, h, w, h])
    area = np.prod(moved[:, 2:] - moved[:, :2], axis=1)
    kept_area = np.prod(np.maximum(clipped[:, 2:] - clipped[:, :2], 0.0), axis=1)
    keep = (kept_area >= MIN_KEPT_AREA_FRACTION * area) & ((clipped[:, 2:] - clipped[:, :2]) >= MIN_BOX_SIDE_PX).all(1)
    return np.concatenate([np.flatnonzero(keep)[:, None], clipped[keep]], axis=1)


def random_crop(image: np.ndarray, boxes_xyxy: np.ndarray, rng: np.random.Generator,
                size_wh: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """A ``size_wh`` window at a uniformly drawn place (the image must be at least that large); boxes as in
    ``random_affine``. Training on such windows of a larger canvas keeps objects at the scale the detector
    sees at inference while each step costs only the window's pixels."""
    h, w = image.shape[:2]
    cw, ch = size_wh
    if cw > w or ch > h:
        raise ValueError(f"crop {cw}x{ch} is larger than the {w}x{h} canvas")
    x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
    window = np.ascontiguousarray(image[y0:y0 + ch, x0:x0 + cw])
    return window, _kept_boxes(boxes_xyxy - np.array([x0, y0, x0, y0], float), cw, ch)


def hsv_jitter(image_rgb: np.ndarray, rng: np.random.Generator, gain_h: float, gain_s: float,
               gain_v: float) -> np.ndarray:
    """Random hue shift and saturation / brightness gains (lookup tables, as Ultralytics does)."""
    gains = rng.uniform(-1.0, 1.0, 3) * (gain_h, gain_s, gain_v) + 1.0
    hue, sat, val = cv2.split(cv2.cvtColor(image_rgb, cv2.COLOR_RGB2HSV))
    x = np.arange(256, dtype=np.float32)
    lut_h = ((x * gains[0]) % 180).astype(np.uint8)  # OpenCV's 8-bit hue is 0..179
    lut_s = np.clip(x * gains[1], 0, 255).astype(np.uint8)
    lut_v = np.clip(x * gains[2], 0, 255).astype(np.uint8)
    hsv = cv2.merge((cv2.LUT(hue, lut_h), cv2.LUT(sat, lut_s), cv2.LUT(val, lut_v)))
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


# ---------------------------------------------------------------------------------------------- dataset


@dataclass(frozen=True)
class Sample:
    """One image of a split and its checked labels (normalised ``class, cx, cy, w, h``)."""

    image_path: Path
    label_path: Path
    labels: np.ndarray = field(repr=False)


@dataclass(frozen=True)
class ImageInfo:
    """What evaluation needs to undo the letterbox: the file, its original size, and the fit."""

    image_path: Path
    width_px: int
    height_px: int
    fit: Letterbox


def load_samples(config: DataConfig, split: str) -> list[Sample]:
    """Every image of a split with its labels, all checked now (a bad line fails before training starts)."""
    samples = []
    for image_path in split_images(config, split):
        label_path = label_path_for(image_path)
        samples.append(Sample(image_path, label_path, read_labels(label_path, config.num_classes)))
    backgrounds = sum(not s.label_path.exists() for s in samples)
    if backgrounds:
        log.warning("%s split: %d of %d images have no label file (taken as background)", split, backgrounds,
                    len(samples))
    return samples


def check_repeat_threshold(threshold: float) -> float:
    if not 0.0 < threshold <= 1.0:
        raise ValueError(f"repeat threshold {threshold}: must be within (0, 1]")
    return threshold


def repeat_factors(samples: Sequence[Sample], num_classes: int, threshold: float) -> np.ndarray:
    """Repeat-factor sampling weights (Gupta et al., LVIS, 2019; detectron2's ``RepeatFactorTrainingSampler``):
    a class present in a fraction ``f`` of the images gets ``max(1, sqrt(threshold / f))``, and an image the
    largest factor of its classes (1 for a background image). Drawn with torch's ``WeightedRandomSampler``,
    images of rare classes are seen more often without changing the loss. Detectron2 is not a dependency,
    hence this formula here."""
    check_repeat_threshold(threshold)
    present = [np.unique(s.labels[:, 0].astype(int)) if len(s.labels) else np.zeros(0, int) for s in samples]
    images_with = np.zeros(num_classes)
    for classes in present:
        images_with[classes] += 1
    fraction = images_with / max(1, len(samples))
    factor = np.ones(num_classes)
    seen = fraction > 0  # a class no image has cannot be drawn more often
    factor[seen] = np.maximum(1.0, np.sqrt(threshold / fraction[seen]))
    return np.array([factor[classes].max() if len(classes) else 1.0 for classes in present])


class YoloDataset(Dataset):
    """One split of a YOLO dataset, letterboxed to ``input_size`` (one side, or ``(width, height)``); or, for
    training with ``canvas_size``, letterboxed to the canvas and cut to a random ``input_size`` window (the
    item's ``info.fit`` is then the canvas's).

    An item is ``(image, targets, info)``: image ``3 x H x W`` float in ``[0, 1]``, targets ``(n, 5)``
    ``class, cx, cy, w, h`` in input pixels (edges), and an ``ImageInfo``. ``collate`` batches them.
    """

    def __init__(self, data: DataConfig | Path | str, split: str, input_size: int | Sequence[int],
                 augment: Augment | None = None, seed: int = 0, canvas_size: int | Sequence[int] | None = None,
                 cache_images: bool = False):
        self.config = data if isinstance(data, DataConfig) else load_data_yaml(data)
        self.split = split
        self.input_size_wh = as_size_wh(input_size)
        # canvas: letterbox to this (larger) size, then take a random input-sized window of it
        self.canvas_size_wh = None if canvas_size is None else as_size_wh(canvas_size)
        if self.canvas_size_wh is not None and (self.canvas_size_wh[0] < self.input_size_wh[0]
                                                or self.canvas_size_wh[1] < self.input_size_wh[1]):
            raise ValueError(f"canvas {list(self.canvas_size_wh)} must be at least the input size "
                             f"{list(self.input_size_wh)}")
        if self.canvas_size_wh is not None and (augment or NO_AUGMENT) == NO_AUGMENT:
            raise ValueError("a canvas is for training: its random window is drawn with the augmentation")
        self.augment = augment or NO_AUGMENT
        self.seed = int(seed)
        self.epoch = 0
        self.samples = load_samples(self.config, split)
        # ``cache_images``: keep each letterboxed image in memory after its first read (decoding is most
        # of the loading time); given up, with a warning, when the whole split would not fit in half the
        # memory available
        self._cache: dict[int, tuple[np.ndarray, Letterbox, int, int]] | None = {} if cache_images else None
        # set by the trainer while it passes over the batches before a mid-epoch checkpoint: items are empty
        # placeholders, so the sampler's draws happen as in an uninterrupted epoch without loading any image
        self.skip_loading = False

    def __len__(self) -> int:
        return len(self.samples)

    def set_epoch(self, epoch: int) -> None:
        """Choose the augmentation draws of this epoch (call before iterating a DataLoader over it)."""
        self.epoch = int(epoch)

    @property
    def num_objects(self) -> int:
        return sum(len(s.labels) for s in self.samples)

    def load(self, index: int) -> tuple[np.ndarray, np.ndarray, ImageInfo]:
        """Letterboxed (and, when training, augmented) RGB uint8 image, targets in input pixels, and info."""
        sample = self.samples[index]
        cached = self._cache.get(index) if self._cache is not None else None
        if cached is None:
            rgb = read_image_rgb(sample.image_path)
            h0, w0 = rgb.shape[:2]
            image, fit = letterbox(rgb, self.canvas_size_wh or self.input_size_wh)
            self._remember(index, image, fit, w0, h0)
        else:
            image, fit, w0, h0 = cached
        cls, cxcywh = sample.labels[:, :1], sample.labels[:, 1:].astype(np.float64)
        # normalised edges -> input-pixel edges: input = image * scale + pad
        centre = cxcywh[:, :2] * (w0 * fit.scale_x, h0 * fit.scale_y) + (fit.pad_left_px, fit.pad_top_px)
        size = cxcywh[:, 2:] * (w0 * fit.scale_x, h0 * fit.scale_y)
        boxes = np.concatenate([centre - size / 2.0, centre + size / 2.0], axis=1)

        aug = self.augment
        if aug != NO_AUGMENT:
            rng = np.random.default_rng((self.seed, self.epoch, index))
            if aug.scale or aug.translate:
                image, kept = random_affine(image, boxes, rng, aug.scale, aug.translate)
                cls, boxes = cls[kept[:, 0].astype(np.int64)], kept[:, 1:]
            if self.canvas_size_wh is not None:
                image, kept = random_crop(image, boxes, rng, self.input_size_wh)
                cls, boxes = cls[kept[:, 0].astype(np.int64)], kept[:, 1:]
            if rng.random() < aug.flip_lr:
                image = np.ascontiguousarray(image[:, ::-1])
                boxes = np.stack([image.shape[1] - boxes[:, 2], boxes[:, 1], image.shape[1] - boxes[:, 0],
                                  boxes[:, 3]], axis=1)
            if aug.hsv_h or aug.hsv_s or aug.hsv_v:
                image = hsv_jitter(image, rng, aug.hsv_h, aug.hsv_s, aug.hsv_v)
        targets = np.concatenate([cls, (boxes[:, :2] + boxes[:, 2:]) / 2.0, boxes[:, 2:] - boxes[:, :2]], axis=1)
        return image, targets.astype(np.float32).reshape(-1, 5), ImageInfo(sample.image_path, w0, h0, fit)

    def _remember(self, index: int, image: np.ndarray, fit: Letterbox, w0: int, h0: int) -> None:
        if self._cache is None:
            return
        if not self._cache:
            need = image.nbytes * len(self.samples)
            try:
                available = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
            except (ValueError, OSError, AttributeError):  # not Linux: trust the caller
                available = None
            if available is not None and need > available // 2:
                log.warning("%s: caching the %s split would take %.1f GB of %.1f GB available; reading from "
                            "disk instead", self.config.yaml_path, self.split, need / 1e9, available / 1e9)
                self._cache = None
                return
            log.info("caching the %s split in memory (about %.1f GB)", self.split, need / 1e9)
        image.flags.writeable = False  # augmentation makes new arrays; a cached image must never change
        self._cache[index] = (image, fit, w0, h0)

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor, ImageInfo]:
        if self.skip_loading:
            return torch.zeros(0), torch.zeros((0, 5)), None  # type: ignore[return-value]
        image, targets, info = self.load(index)
        tensor = torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1))).float().mul_(INPUT_SCALE)
        return tensor, torch.from_numpy(targets), info


def collate(items: Sequence[tuple[torch.Tensor, torch.Tensor, ImageInfo]]
            ) -> tuple[torch.Tensor, torch.Tensor, list[ImageInfo]]:
    """Stack images to ``B x 3 x H x W``; targets become ``(N, 6)``: ``batch index, class, cx, cy, w, h``."""
    images = torch.stack([item[0] for item in items])
    targets = torch.cat([torch.cat([torch.full((len(t), 1), float(i)), t], dim=1)
                         for i, (_, t, _) in enumerate(items)]).reshape(-1, 6)
    return images, targets, [item[2] for item in items]
