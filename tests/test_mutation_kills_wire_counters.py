"""Tests that kill the mutants of ``livemap.wire``'s worker counters (``WorkerResult.counters``), which the tests of
tests/test_mutation_kills_wire.py predate (docs/mutation-testing.md)."""

import numpy as np
import pytest

from livemap import wire
from livemap.codec import encode_arrays
from livemap.map import FrameObservations


def round_trip(record):
    return wire.decode_worker(wire.encode(record), wire.DEFAULT_LIMITS)


def observations():
    return FrameObservations("v0:7", "v0", 0.7, np.zeros(1, np.int32), np.zeros((1, 3), np.float32),
                             np.ones(1, np.float32))


def test_counters_travel_with_dropped_and_processed_frames():
    assert round_trip(wire.WorkerResult(4, "deadline", 1.0, counters={"detect.boxes": 3})).counters == \
        {"detect.boxes": 3}
    processed = round_trip(wire.WorkerResult(4, None, 1.0, observations(), counters={"a": 0, "b" * 128: 7}))
    assert processed.counters == {"a": 0, "b" * 128: 7}
    header, _ = wire.WorkerResult(4, None, 1.0, observations()).to_wire()
    assert "counters" not in header and round_trip(wire.WorkerResult(4, None, 1.0, observations())).counters is None
    # one counter per name, each at most MAX_COUNTERS
    many = {f"c{i}": i for i in range(wire.MAX_COUNTERS)}
    assert round_trip(wire.WorkerResult(1, "x", 0.0, counters=many)).counters == many


@pytest.mark.parametrize("counters, message", [
    ([1], "bad_header: 'counters' must be a map of at most 64 entries"),
    ({f"c{i}": 1 for i in range(65)}, "bad_header: 'counters' must be a map of at most 64 entries"),
    ({"": 1}, "bad_header: counter names must be strings of 1..128 characters"),
    ({"c" * 129: 1}, "bad_header: counter names must be strings of 1..128 characters"),
    ({"c": -1}, "bad_header: 'c' must be an integer >= 0, got -1"),
    ({"c": 1.5}, "bad_header: 'c' must be an integer >= 0, got 1.5"),
])
def test_counters_outside_their_limits_are_named(counters, message):
    header, _ = wire.WorkerResult(4, "deadline", 1.0).to_wire()
    frames = [wire.WORKER_PROTOCOL, bytes([wire.WORKER_RESULT]), *encode_arrays({**header, "counters": counters}, {})]
    with pytest.raises(wire.WireError) as err:
        wire.decode_worker(frames, wire.DEFAULT_LIMITS)
    assert str(err.value) == message


def test_an_empty_counters_map_is_none():
    header, _ = wire.WorkerResult(4, "deadline", 1.0).to_wire()
    frames = [wire.WORKER_PROTOCOL, bytes([wire.WORKER_RESULT]), *encode_arrays({**header, "counters": {}}, {})]
    assert wire.decode_worker(frames, wire.DEFAULT_LIMITS).counters is None
