"""The partition table (docs/design.md, "The partition table"): for each partition point ``y``, which stages
a vehicle runs, what it ships, and what the edge runs. This is the one declaration: validation of uploads
(``livemap.pipeline.validate_intermediate``), the shipped arrays (``livemap.pipeline``) and the edge's routing of
frames that need no worker are derived from it (``table_rows`` gives it to tools and documents).

Acquisition always runs on the vehicle and combination always on the edge; the four stages between them run
in order, the first ``y`` on the vehicle. Matching runs inside the map (``LiveMap.apply``) on the edge; at
``y = 4`` the vehicle has matched against its replica and the edge verifies its proposals instead.
"""

from __future__ import annotations

from dataclasses import dataclass

STAGES = ("detect", "project", "extract", "match")  # between acquisition (vehicle) and combination (edge)
# Stages a DataPlane runs as functions; "match" is the map's (LiveMap.apply on the edge, the replica at y = 4).
PLANE_STAGES = STAGES[:3]

# Every array an intermediate may carry, with its dtype (the wire keeps dtypes exactly).
ARRAY_DTYPES = {
    "color": "uint8", "depth_mm": "uint16", "cam_to_world": "float64", "intrinsics": "float64",
    "boxes": "float32", "class_ids": "int32", "confidences": "float32",
    "depth_patches": "uint16", "patch_rects": "int32", "footprint_depth": "uint16", "positions": "float32",
    "crops": "uint8", "crop_shapes": "int32", "features": "float32", "orb": "uint8", "orb_counts": "int32",
    "proposals": "int64",
}

# What rides along for the feature extractor: crops before extraction, the features after it. Which arrays
# depends on the extractor (none ships nothing).
PAYLOAD_ARRAYS = {
    "crops": {"latent": ("crops", "crop_shapes"), "orb": ("crops", "crop_shapes")},
    "features": {"latent": ("features",), "orb": ("orb", "orb_counts")},
}


@dataclass(frozen=True)
class Partition:
    y: int
    ships: tuple[str, ...]  # arrays always shipped
    payload: str | None  # "crops", "features" or None: the extractor's arrays (PAYLOAD_ARRAYS)
    header: tuple[str, ...] = ()  # header fields beyond frame_id, vehicle_id, index, t_s, y, stage_ms

    @property
    def vehicle_stages(self) -> tuple[str, ...]:
        return STAGES[:self.y]

    @property
    def edge_stages(self) -> tuple[str, ...]:
        """What the edge runs before combination (``verify``: y = 4's proposals are checked, not re-matched)."""
        return STAGES[self.y:] if self.y < len(STAGES) else ("verify",)

    @property
    def edge_plane_stages(self) -> tuple[str, ...]:
        """The edge's stages that a DataPlane runs (a worker's job); empty: the map owner takes the frame."""
        return tuple(s for s in self.edge_stages if s in PLANE_STAGES)

    def payload_arrays(self, feature_kind: str) -> tuple[str, ...]:
        return PAYLOAD_ARRAYS.get(self.payload, {}).get(feature_kind, ()) if self.payload else ()

    def allowed_arrays(self) -> frozenset[str]:
        """Arrays an upload at this ``y`` may carry, whatever its extractor."""
        extra = {name for kind in PAYLOAD_ARRAYS.get(self.payload, {}).values() for name in kind} \
            if self.payload else set()
        return frozenset(self.ships) | frozenset(extra)


_DETECTED = ("boxes", "class_ids", "confidences")
PARTITION_TABLE: dict[int, Partition] = {p.y: p for p in (
    Partition(0, ("color", "depth_mm", "cam_to_world", "intrinsics"), None),
    Partition(1, _DETECTED + ("depth_patches", "patch_rects", "footprint_depth", "cam_to_world", "intrinsics"),
              "crops"),
    Partition(2, _DETECTED + ("positions",), "crops", header=("invalid_depth",)),
    Partition(3, _DETECTED + ("positions",), "features", header=("invalid_depth",)),
    Partition(4, _DETECTED + ("positions", "proposals"), "features", header=("invalid_depth", "proposals_version")),
)}
PARTITIONS = tuple(PARTITION_TABLE)  # (0, 1, 2, 3, 4)
LOCAL_PARTITION = 3  # a frame processed entirely on the vehicle: its stages to 3, then the edge's and combination


def partition(y: int) -> Partition:
    """The row for ``y``; ``ValueError`` naming the valid points otherwise (a bool is not a partition point)."""
    if type(y) is not int or y not in PARTITION_TABLE:
        raise ValueError(f"partition point y must be one of {PARTITIONS}, got {y!r}")
    return PARTITION_TABLE[y]


def table_rows() -> list[dict]:
    """The table as rows (docs, ``livemap profile``): y, vehicle stages, shipped arrays, edge stages."""
    return [{"y": p.y, "vehicle": list(p.vehicle_stages), "ships": list(p.ships), "payload": p.payload,
             "edge": list(p.edge_stages) + ["combine"]} for p in PARTITION_TABLE.values()]
