"""The ten COCO transport classes LiveMap detects, tracks and maps (docs/design.md, "Frames, traces and sources")."""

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

# Typical (length, width) of each class in metres, for estimating an object's centre from the surface the
# camera sees (livemap.geometry.centre_offset_m). The synthetic city's sizes vary around these.
CLASS_FOOTPRINT_M: dict[str, tuple[float, float]] = {
    "person": (0.3, 0.55),
    "bicycle": (1.75, 0.65),
    "car": (4.5, 1.8),
    "motorcycle": (2.1, 0.8),
    "bus": (12.0, 2.55),
    "train": (20.0, 3.0),
    "truck": (7.5, 2.4),
    "traffic light": (0.35, 0.35),
    "fire hydrant": (0.4, 0.4),
    "stop sign": (0.08, 0.76),
}

# Classes whose centre is fitted from the outline of their visible faces in the depth (upright boxes on the road:
# livemap.geometry.footprint_centre_m); the others' centres come from the offset model alone.
FOOTPRINT_FIT_CLASSES: frozenset[str] = frozenset({"car", "bus", "truck"})

# Classes a detector confuses with one another on one physical object (a bus read as a truck in one frame and
# a car in the next; a bicycle as a motorcycle). Within a group, NMS suppresses across classes and matching
# lets detections join one map object, whose class is the one its detections' confidence most supports.
CONFUSABLE_CLASS_GROUPS: tuple[tuple[str, ...], ...] = (("car", "truck", "bus"), ("bicycle", "motorcycle"))


def class_group_ids(groups) -> tuple[int, ...]:
    """Per class index, the index of its group's first class (a class in no group is its own group). Raises
    ``ValueError`` naming an unknown class, or a class listed in two groups."""
    group_of = list(range(len(CLASS_NAMES)))
    seen: dict[str, int] = {}
    for k, group in enumerate(groups):
        members = [class_index(name) for name in group]
        for name in group:
            if name in seen:
                raise ValueError(f"class {name!r} is in class groups {seen[name]} and {k}; a class may be in one")
            seen[name] = k
        for i in members:
            group_of[i] = min(members)
    return tuple(group_of)
