"""The stage counters' way to ``GET /stats``: what a data plane and its models count (``edge_server.counters``),
the increments a worker sends in ``wire.WorkerResult.counters`` (checked like every other field), and the
owner's totals. The daemon end of it is in ``tests/test_edge_daemon.py``."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge_server.counters import CounterTotals, Increments, plane_counters
from edge_server.stats import Stats
from livemap import wire
from livemap.codec import encode_arrays
from livemap.detection import Detections
from livemap.map import FrameObservations
from livemap.pipeline import DataPlane, Extraction, onnx_detect


class CountingDetector:
    def __init__(self):
        self.counters = {"frames": 0, "detections": 0}

    def detect(self, color):
        self.counters["frames"] += 1
        return Detections(np.zeros((0, 4), np.float32), np.zeros(0, np.int32), np.zeros(0, np.float32))


class CountingEncoder:
    latent_dim = 2

    def __init__(self):
        self.counters = {"crops": 0, "batches": 0}

    def extract(self, crops):
        self.counters["crops"] += len(crops)
        return np.zeros((len(crops), 2), np.float32)


def test_a_planes_counters_by_section_and_a_workers_increments():
    detector, encoder = CountingDetector(), CountingEncoder()
    plane = DataPlane(onnx_detect(detector), Extraction.vae(encoder))
    assert plane_counters(plane) == {"data_plane": {"invalid_depth": 0, "duplicate_detections": 0,
                                                    "nonfinite_features": 0, "nonfinite_positions": 0},
                                     "detector": {"frames": 0, "detections": 0}, "features": {"crops": 0, "batches": 0}}
    assert plane_counters(DataPlane(lambda acq: None)).keys() == {"data_plane"}  # the oracle keeps none
    gained = Increments(plane)
    assert gained.take() == {}  # all zero: nothing gained
    detector.counters["frames"] += 2
    plane.counters["invalid_depth"] += 3
    assert gained.take() == {"detector.frames": 2, "data_plane.invalid_depth": 3}
    detector.counters["frames"] += 1
    assert gained.take() == {"detector.frames": 1}
    assert gained.take() == {}
    snapshot = plane_counters(plane)
    snapshot["detector"]["frames"] = 99  # a copy: /stats never holds the live dicts
    assert detector.counters["frames"] == 3


def test_the_owners_totals_add_every_increment_up_by_section():
    totals = CounterTotals()
    totals.add({"detector.frames": 2, "data_plane.invalid_depth": 3})
    totals.add(None)
    totals.add({"detector.frames": 1, "features.crops": 4})
    assert totals.sections() == {"data_plane": {"invalid_depth": 3}, "detector": {"frames": 3},
                                 "features": {"crops": 4}}


def test_stats_shows_owner_and_summed_workers_per_section():
    stats = Stats("e", now_s=0.0)
    stats.set_owner_counters({"data_plane": {"invalid_depth": 1, "nonfinite_positions": 2}})
    stats.set_worker(0, counters={"data_plane": {"invalid_depth": 4}, "detector": {"frames": 5}})
    stats.set_worker(1, counters={"data_plane": {"invalid_depth": 6, "nonfinite_positions": 1}})
    s = stats.as_dict(now_s=1.0)
    assert s["data_plane"] == {"owner": {"invalid_depth": 1, "nonfinite_positions": 2},
                               "workers": {"invalid_depth": 10, "nonfinite_positions": 1}}
    assert s["detector"] == {"owner": {}, "workers": {"frames": 5}}
    assert s["workers"]["0"]["counters"] == {"data_plane": {"invalid_depth": 4}, "detector": {"frames": 5}}


def _result(counters) -> wire.WorkerResult:
    obs = FrameObservations("v0:1", "v0", 0.1, np.array([2], np.int32), np.ones((1, 3), np.float32),
                            np.array([0.9], np.float32))
    return wire.WorkerResult(3, None, 2.0, obs, None, None, counters)


def test_worker_results_carry_counter_increments_exactly():
    limits = wire.DEFAULT_LIMITS
    got = wire.decode_worker(wire.encode(_result({"data_plane.invalid_depth": 2, "detector.frames": 1})), limits)
    assert got.counters == {"data_plane.invalid_depth": 2, "detector.frames": 1} and got.obs.frame_id == "v0:1"
    assert wire.decode_worker(wire.encode(_result(None)), limits).counters is None
    assert wire.decode_worker(wire.encode(_result({})), limits).counters is None  # nothing gained: not sent
    dropped = wire.decode_worker(wire.encode(wire.WorkerResult(4, "deadline", counters={"detector.frames": 1})), limits)
    assert (dropped.reason, dropped.counters) == ("deadline", {"detector.frames": 1})


def _frames_with(counters) -> list[bytes]:
    header, arrays = _result(None).to_wire()
    return [wire.WORKER_PROTOCOL, bytes([wire.WORKER_RESULT]), *encode_arrays({**header, "counters": counters},
                                                                                arrays)]


@pytest.mark.parametrize("counters", [
    [1, 2], "frames", {"frames": -1}, {"frames": True}, {"frames": 1.5}, {"frames": None}, {"": 1},
    {"x" * 129: 1}, {f"c{i}": 1 for i in range(65)},
])
def test_bad_counters_are_rejected_as_bad_header(counters):
    with pytest.raises(wire.WireError) as err:
        wire.decode_worker(_frames_with(counters), wire.DEFAULT_LIMITS)
    assert err.value.reason == "bad_header"


def test_a_map_key_that_is_not_a_string_is_rejected():
    with pytest.raises(wire.WireError) as err:
        wire.decode_worker(_frames_with({7: 1}), wire.DEFAULT_LIMITS)
    assert err.value.reason == "bad_header"


_PACKABLE_INT = st.integers(-2 ** 63, 2 ** 64 - 1)  # what msgpack can carry
_JUNK = st.one_of(st.none(), st.booleans(), _PACKABLE_INT, st.floats(allow_nan=True), st.text(max_size=8),
                  st.binary(max_size=8), st.lists(_PACKABLE_INT, max_size=3))


@settings(max_examples=200, deadline=None)
@given(st.one_of(_JUNK, st.dictionaries(st.text(max_size=140), _JUNK, max_size=70)))
def test_any_counters_field_decodes_or_is_a_named_rejection(counters):
    try:
        got = wire.decode_worker(_frames_with(counters), wire.DEFAULT_LIMITS)
    except wire.WireError as exc:
        assert exc.reason == "bad_header", exc
        return
    assert got.counters == (counters or None)
    assert all(type(v) is int and v >= 0 for v in (got.counters or {}).values())
