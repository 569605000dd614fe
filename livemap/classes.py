"""The ten COCO transport classes LiveMap detects, tracks and maps (DESIGN.md, "Frames and traces")."""

from __future__ import annotations

# Order is the detector's class index order; the COCO ids are kept for importing COCO-trained weights.
CLASS_NAMES: tuple[str, ...] = (
    "person",
    "bicycle",
    "car",
    "motorcycle",
    "bus",
    "train",
    "truck",
    "traffic light",
    "fire hydrant",
    "stop sign",
)
COCO_IDS: tuple[int, ...] = (0, 1, 2, 3, 5, 6, 7, 9, 10, 11)
CLASS_INDEX: dict[str, int] = {name: i for i, name in enumerate(CLASS_NAMES)}


def class_index(name: str) -> int:
    """Index of a class name, with an error naming the valid classes."""
    try:
        return CLASS_INDEX[name]
    except KeyError:
        raise ValueError(f"unknown class {name!r}; expected one of {', '.join(CLASS_NAMES)}") from None
