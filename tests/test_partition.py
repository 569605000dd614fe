"""The partition table is the one declaration of what runs where: what a vehicle ships at each y is exactly what
the table says, the edge's checks are derived from it, and the stages are the paper's in order."""

import numpy as np
import pytest

from livemap import wire
from livemap.detection import Detections
from livemap.geometry import Intrinsics
from livemap.map import FEATURE_LATENT, FEATURE_NONE, FEATURE_ORB, LocalMapReplica
from livemap.partition import (ARRAY_DTYPES, PARTITION_TABLE, PARTITIONS, STAGES, partition, table_rows)
from livemap.pipeline import DataPlane, Extraction, Intermediate, validate_intermediate
from livemap.trace import Frame, ObjectTruth


def test_the_table_is_the_papers():
    assert STAGES == ("detect", "project", "extract", "match") and PARTITIONS == (0, 1, 2, 3, 4)
    assert [p.vehicle_stages for p in PARTITION_TABLE.values()] == [
        (), ("detect",), ("detect", "project"), ("detect", "project", "extract"),
        ("detect", "project", "extract", "match")]
    assert [p.edge_stages for p in PARTITION_TABLE.values()] == [
        ("detect", "project", "extract", "match"), ("project", "extract", "match"), ("extract", "match"),
        ("match",), ("verify",)]
    # What needs a worker: a data-plane stage left to the edge (matching is the map owner's).
    assert [bool(p.edge_plane_stages) for p in PARTITION_TABLE.values()] == [True, True, True, False, False]
    assert table_rows()[2] == {"y": 2, "vehicle": ["detect", "project"],
                               "ships": ["boxes", "class_ids", "confidences", "positions"], "payload": "crops",
                               "edge": ["extract", "match", "combine"]}


@pytest.mark.parametrize("bad", [5, -1, True, 2.0, "3", None])
def test_a_partition_point_outside_the_table_is_refused(bad):
    with pytest.raises(ValueError, match="partition point y must be one of"):
        partition(bad)


def _frame() -> Frame:
    intr = Intrinsics(100.0, 100.0, 32.0, 24.0, 64, 48)
    color = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    depth = np.full((48, 64), 5.0, np.float32)
    car = ObjectTruth(1, "car", (5.0, 0.0, 0.7), (4.5, 1.8, 1.5), 0.0, (20, 15, 40, 30), 1.0)
    return Frame("v0", 0, 0.0, color, depth, intr, np.eye(4), [car])


class _Features:
    def __init__(self, dim):
        self.latent_dim = dim

    def extract(self, crops):
        return np.array([[float(c.mean())] * self.latent_dim for c in crops], np.float32).reshape(-1, self.latent_dim)


class _Orb:
    def extract(self, crops):
        return [np.full((2, 32), 7, np.uint8) for _ in crops]


EXTRACTIONS = {FEATURE_NONE: Extraction.none(), FEATURE_LATENT: Extraction.vae(_Features(4)),
               FEATURE_ORB: Extraction.orb(_Orb())}


@pytest.mark.parametrize("kind", sorted(EXTRACTIONS))
@pytest.mark.parametrize("y", PARTITIONS)
def test_each_y_ships_exactly_what_the_table_says(y, kind):
    boxes = np.array([[20, 15, 40, 30], [2, 2, 10, 10]], np.float32)
    plane = DataPlane(lambda acq: Detections(boxes, np.array([2, 0], np.int32), np.array([0.9, 0.6], np.float32)),
                      EXTRACTIONS[kind], duplicate_width_fraction=0.0)
    replica = LocalMapReplica(feature_kind=kind, latent_dim=4 if kind == FEATURE_LATENT else 0)
    inter = plane.vehicle_stages(_frame(), y, replica)
    row = partition(y)
    assert set(inter.arrays) == set(row.ships) | set(row.payload_arrays(kind))
    assert all(a.dtype.name == ARRAY_DTYPES[name] for name, a in inter.arrays.items())
    assert set(inter.header) == {"frame_id", "vehicle_id", "index", "t_s", "y", "stage_ms", *row.header}
    assert list(inter.header["stage_ms"]) == ["acquire_ms"] + [f"{s}_ms" for s in row.vehicle_stages]
    validate_intermediate(inter)  # what a vehicle ships, the edge accepts
    # An array the table does not list for this y is refused by the edge's check derived from it.
    foreign = next(name for name in ("color", "proposals", "depth_patches") if name not in row.allowed_arrays())
    arrays = {**inter.arrays, foreign: np.zeros(1, ARRAY_DTYPES[foreign])}
    with pytest.raises(wire.WireError) as err:
        wire.decode(wire.encode(wire.Upload(1, Intermediate(inter.header, arrays))))
    assert err.value.reason == "unexpected_array"
