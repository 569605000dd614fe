"""Tests that kill the mutants of ``livemap.wire`` that tests/test_wire.py let survive (docs/mutation-testing.md):
the edge's owner <-> worker records, each field check at its boundary, and the exact rejection texts."""

import numpy as np
import pytest

from livemap import wire
from livemap.codec import encode_arrays
from livemap.map import FrameObservations


def worker_frames(msg_type, header, arrays=None):
    return [wire.WORKER_PROTOCOL, bytes([msg_type]), *encode_arrays(header, arrays or {})]


def worker_round_trip(record):
    return wire.decode_worker(wire.encode(record), wire.DEFAULT_LIMITS)


def rejection(frames, decode=None):
    with pytest.raises(wire.WireError) as err:
        (decode or (lambda f: wire.decode_worker(f, wire.DEFAULT_LIMITS)))(frames)
    return str(err.value)


def observations(features=None, n=2, frame_id="v0:7"):
    return FrameObservations(frame_id, "v0", 0.7, np.arange(n, dtype=np.int32), np.full((n, 3), 2.5, np.float32),
                             np.full(n, 0.5, np.float32), features)


def result_wire(obs):
    return wire.WorkerResult(4, None, 1.5, obs, None, None).to_wire()


# ------------------------------------------------------------------------------------- worker results


def test_a_worker_result_keeps_each_kind_of_feature_exactly():
    latent = np.array([[1.0, 2.0], [3.0, 4.0]], np.float32)
    back = worker_round_trip(wire.WorkerResult(4, None, 1.5, observations(latent), [3, None], 2)).obs
    assert back.features.dtype == np.float32 and back.features.tolist() == [[1.0, 2.0], [3.0, 4.0]]
    none = worker_round_trip(wire.WorkerResult(4, None, 0.0, observations(None))).obs
    assert none.features is None and none.frame_id == "v0:7" and none.vehicle_id == "v0" and none.t_s == 0.7
    assert none.class_ids.tolist() == [0, 1] and none.positions_m.tolist() == [[2.5] * 3] * 2
    assert none.confidences.tolist() == [0.5, 0.5]
    orb = worker_round_trip(wire.WorkerResult(4, None, 0.0, observations([np.full((1, 32), 9, np.uint8),
                                                                           np.full((2, 32), 7, np.uint8)]))).obs
    assert [d.dtype for d in orb.features] == [np.uint8, np.uint8]
    assert [d.tolist() for d in orb.features] == [[[9] * 32], [[7] * 32] * 2]


def test_a_frame_id_as_long_as_the_limit_travels_between_owner_and_worker():
    long_id = "v0:" + "7" * 253  # 256 characters: MAX_FRAME_ID_CHARS
    assert worker_round_trip(wire.WorkerResult(1, None, 0.0, observations(frame_id=long_id))).obs.frame_id == long_id
    header, arrays = result_wire(observations())
    header["obs"]["frame_id"] = long_id + "7"
    assert rejection(worker_frames(wire.WORKER_RESULT, header, arrays)) == \
        "bad_header: 'frame_id' must be a string of 1..256 characters"


@pytest.mark.parametrize("change, message", [
    (lambda h, a: a.pop("class_ids"), "bad_shape: observations lack 'class_ids'"),
    (lambda h, a: a.pop("positions_m"), "bad_shape: observations lack 'positions_m'"),
    (lambda h, a: a.pop("confidences"), "bad_shape: observations lack 'confidences'"),
    (lambda h, a: a.update(class_ids=np.zeros((2, 1), np.int32)), "bad_shape: observations' arrays disagree in length"),
    (lambda h, a: a.update(class_ids=np.zeros((1, 1), np.int32), positions_m=np.zeros((1, 3), np.float32),
                           confidences=np.zeros(1, np.float32)), "bad_shape: observations' arrays disagree in length"),
    (lambda h, a: a.update(positions_m=np.zeros((1, 3), np.float32)),
     "bad_shape: observations' arrays disagree in length"),
    (lambda h, a: a.update(confidences=np.zeros(3, np.float32)), "bad_shape: observations' arrays disagree in length"),
    (lambda h, a: h["obs"].update(features="latent"), "bad_shape: latent features must be (N, D)"),
    (lambda h, a: (h["obs"].update(features="latent"), a.update(features=np.zeros(2, np.float32))),
     "bad_shape: latent features must be (N, D)"),
    (lambda h, a: (h["obs"].update(features="latent"), a.update(features=np.zeros((3, 2), np.float32))),
     "bad_shape: latent features must be (N, D)"),
    (lambda h, a: (h["obs"].update(features="orb"), a.update(orb_counts=np.ones((2, 1), np.int32))),
     "bad_shape: ORB descriptors need (N, 1) counts"),
    (lambda h, a: (h["obs"].update(features="orb"), a.update(orb=np.zeros(64, np.uint8))),
     "bad_shape: ORB descriptors need (N, 1) counts"),
    (lambda h, a: (h["obs"].update(features="orb"), a.update(orb=np.zeros(64, np.uint8),
                                                             orb_counts=np.ones(2, np.int32))),
     "bad_shape: ORB descriptors need (N, 1) counts"),
    (lambda h, a: (h["obs"].update(features="orb"), a.update(orb=np.zeros(63, np.uint8),
                                                             orb_counts=np.ones((2, 1), np.int32))),
     "bad_shape: orb: ragged parts add up to 64 elements, the buffer has 63"),
    (lambda h, a: h["obs"].update(features="sift"), "bad_header: unknown feature kind 'sift'"),
])
def test_a_malformed_worker_result_is_rejected_naming_what_is_wrong(change, message):
    header, arrays = result_wire(observations())
    change(header, arrays)
    assert rejection(worker_frames(wire.WORKER_RESULT, header, arrays)) == message


# ------------------------------------------------------------------------------------ worker readiness


def test_a_worker_announces_its_data_plane():
    assert worker_round_trip(wire.WorkerReady(123, "latent", 16)) == wire.WorkerReady(123, "latent", 16)
    assert worker_round_trip(wire.WorkerReady(0, "none", 0)) == wire.WorkerReady(0, "none", 0)
    for header, message in [
        ({"pid": -1, "feature_kind": "none", "latent_dim": 0}, "bad_header: 'pid' must be an integer >= 0, got -1"),
        ({"pid": True, "feature_kind": "none", "latent_dim": 0},
         "bad_header: 'pid' must be an integer >= 0, got True"),
        ({"pid": 1, "feature_kind": "", "latent_dim": 0},
         "bad_header: 'feature_kind' must be a string of 1..128 characters"),
        ({"pid": 1, "latent_dim": 0}, "bad_header: 'feature_kind' must be a string of 1..128 characters"),
        ({"pid": 1, "feature_kind": "none"}, "bad_header: 'latent_dim' must be an integer >= 0, got None"),
    ]:
        assert rejection(worker_frames(wire.WORKER_READY, header)) == message


def test_a_dropped_frame_travels_with_its_reason_and_time():
    assert worker_round_trip(wire.WorkerResult(4, "deadline", 2.5)) == wire.WorkerResult(4, "deadline", 2.5)
    assert worker_round_trip(wire.WorkerResult(4, "r" * 128, 0.5)).reason == "r" * 128  # MAX_REASON_CHARS
    header, _ = wire.WorkerResult(4, "r" * 129, 0.5).to_wire()
    assert rejection(worker_frames(wire.WORKER_RESULT, header)) == \
        "bad_header: 'reason' must be a string of 1..128 characters"
    header, _ = wire.WorkerResult(4, "deadline", -0.5).to_wire()
    assert rejection(worker_frames(wire.WORKER_RESULT, header)) == \
        "bad_header: 'stage_ms' must be a finite number in [0, inf], got -0.5"
    processed = worker_round_trip(wire.WorkerResult(4, None, 0.0, observations(), None, None))
    assert (processed.seq, processed.reason, processed.stage_ms, processed.proposals) == (4, None, 0.0, None)


def test_a_worker_job_carries_the_upload_as_it_arrived_and_its_times():
    import msgpack

    upload = (b"LMAP/4", b"\x01", b"header", b"buffer")
    job = worker_round_trip(wire.WorkerJob(9, 12.5, 0.0, upload))
    assert (job.seq, job.received_s, job.deadline_s, job.upload) == (9, 12.5, 0.0, upload)
    frames = wire.encode(wire.WorkerJob(9, 12.5, -0.25, upload))
    assert rejection(frames) == "bad_header: 'deadline_s' must be a finite number in [0, inf], got -0.25"
    header = msgpack.unpackb(frames[2])
    assert header == {"seq": 9, "received_s": 12.5, "deadline_s": -0.25, "parts": 4, "arrays": []}
    short = [*frames[:2], msgpack.packb({**header, "deadline_s": 0.0, "parts": 5}), *frames[3:]]
    assert rejection(short) == "truncated: job announces 5 upload frames, 4 came"


# ------------------------------------------------------------------------------- envelopes, both protocols


def test_a_record_without_arrays_refuses_one():
    header, _ = wire.Heartbeat(3, "v0").to_wire()
    frames = [wire.PROTOCOL, bytes([wire.HEARTBEAT]), *encode_arrays(header, {"x": np.zeros(1, np.uint8)})]
    assert rejection(frames, wire.decode) == "unexpected_array: this message carries no arrays, got ['x']"


@pytest.mark.parametrize("decode, protocol", [
    (wire.decode, wire.PROTOCOL), (lambda f, **kw: wire.decode_worker(f, wire.DEFAULT_LIMITS, **kw),
                                   wire.WORKER_PROTOCOL)])
def test_each_envelope_rejection_names_what_is_wrong(decode, protocol):
    def text(frames, **kw):
        with pytest.raises(wire.WireError) as err:
            decode(frames, **kw)
        return str(err.value), err.value.record, err.value.header

    assert text([protocol, b"\x01"]) == ("truncated: 2 frames", None, None)
    assert text([b"LMAP/0", b"\x01", b"\x80"]) == ("bad_protocol: protocol frame b'LMAP/0'", None, None)
    assert text([protocol, b"\x01\x01", b"\x80"]) == ("bad_type: message type b'\\x01\\x01'", None, None)
    assert text([protocol, b"\x63", b"\x80"]) == ("bad_type: message type b'c'", None, None)
    assert text([protocol, b"\x01", "x"]) == ("malformed: TypeError: string argument without an encoding", None, None)
    # the codec's reason is repeated in front of its own text
    assert text([protocol, b"\x01", b"\xc1"]) == ("bad_header: bad_header: not msgpack (FormatError)", None, None)
    other, first = (wire.SnapshotRequest, "Upload") if protocol == wire.PROTOCOL else (wire.WorkerReady, "WorkerJob")
    assert text([protocol, b"\x01", b"\x80"], expect=(other,)) == \
        (f"unexpected_type: {first} is not expected here", None, None)


# ------------------------------------------------------------------------------------- the small records


def small_records():
    from livemap.control import Decision

    from tests.test_wire import report
    return [wire.Result("v0:1", 1, "applied"), wire.Result("v0:" + "1" * 253, 0, "rejected", "r" * 128, 0, "e" * 128),
            wire.Heartbeat(), wire.Heartbeat(0, "v0", "e", 0), wire.SnapshotRequest("v0"),
            wire.SnapshotRequest("v0", 0), wire.ControlResponse(0, Decision(0, 0)),
            wire.ControlResponse(7, Decision(1, 4), "e"), wire.ControlRequest(0, report())]


@pytest.mark.parametrize("record", small_records(), ids=lambda r: type(r).__name__)
def test_small_records_with_optional_fields_left_out_or_at_their_limits_round_trip(record):
    assert wire.decode(wire.encode(record)) == record


@pytest.mark.parametrize("record", small_records(), ids=lambda r: type(r).__name__)
def test_small_records_carry_no_arrays(record):
    header, _ = record.to_wire()
    frames = [wire.PROTOCOL, bytes([record.TYPE]), *encode_arrays(header, {"a": np.zeros(1, np.uint8)})]
    assert rejection(frames, wire.decode) == "unexpected_array: this message carries no arrays, got ['a']"


@pytest.mark.parametrize("record, field, value, message", [
    (wire.Result("v0:1", 1, "applied"), "status", "done",
     "bad_header: status must be one of ('applied', 'dropped', 'rejected')"),
    (wire.Result("v0:1", 1, "applied"), "frame_id", "v" * 257,
     "bad_header: 'frame_id' must be a string of 1..256 characters"),
    (wire.Result("v0:1", 1, "applied"), "reason", "r" * 129,
     "bad_header: 'reason' must be a string of 1..128 characters"),
    (wire.Result("v0:1", 1, "applied"), "epoch", "e" * 129,
     "bad_header: 'epoch' must be a string of 1..128 characters"),
    (wire.Result("v0:1", 1, "applied"), "version", -1, "bad_header: 'version' must be an integer >= 0, got -1"),
    (wire.SnapshotRequest("v0"), "seq", -1, "bad_header: 'seq' must be an integer >= 0, got -1"),
    (wire.SnapshotRequest("v0"), "vehicle_id", "v 0",
     "bad_header: 'vehicle_id' must be a vehicle id (letters, digits, _.:-, at most 64)"),
    (wire.Heartbeat(1), "vehicle_id", "",
     "bad_header: 'vehicle_id' must be a vehicle id (letters, digits, _.:-, at most 64)"),
    (wire.Heartbeat(1), "seq", "1", "bad_header: 'seq' must be an integer >= 0, got '1'"),
    (wire.Heartbeat(1), "version", 1.0, "bad_header: 'version' must be an integer >= 0, got 1.0"),
    (wire.Heartbeat(1), "epoch", 5, "bad_header: 'epoch' must be a string of 1..128 characters"),
])
def test_a_small_record_field_out_of_range_is_named(record, field, value, message):
    header, _ = record.to_wire()
    header[field] = value
    assert rejection([wire.PROTOCOL, bytes([record.TYPE]), *encode_arrays(header, {})], wire.decode) == message


# ----------------------------------------------------------------------------------- the vehicle's report

# (where, field, lowest allowed, highest allowed, optional): where is the report itself, or its hardware or channel
REPORT_NUMBERS = [
    (None, "coverage_radius_m", 0.0, 10_000.0, False), (None, "heading_rad", -10.0, 10.0, True),
    (None, "t_s", -1e12, 1e12, True), (None, "latency_ms_last", 0.0, 1e9, True),
    ("hardware", "cpu_max_mhz", 0.0, 1e5, True), ("hardware", "gpu_max_mhz", 0.0, 1e5, True),
    ("channel", "rssi_dbm", -200.0, 50.0, True), ("channel", "tx_power_dbm", -100.0, 100.0, True),
    ("channel", "link_rate_mbps", 0.0, 1e6, True),
    (None, "frames", 0, 1 << 62, False), (None, "frames_in_flight", 0, 1 << 20, False),
    ("hardware", "cpu_cores", 1, 4096, True),
]


def report_frames(change):
    from tests.test_wire import report

    header, _ = wire.ControlRequest(4, report()).to_wire()
    change(header["report"])
    return [wire.PROTOCOL, bytes([wire.CONTROL_REQUEST]), *encode_arrays(header, {})]


def decoded_report(change):
    return wire.decode(report_frames(change)).report


def set_field(where, name, value):
    return lambda r: (r[where] if where else r).__setitem__(name, value)


def field_of(report, where, name):
    return getattr(getattr(report, where) if where else report, name)


@pytest.mark.parametrize("where, name, lo, hi, optional", REPORT_NUMBERS, ids=[r[1] for r in REPORT_NUMBERS])
def test_each_report_number_is_allowed_up_to_its_limits_and_not_past(where, name, lo, hi, optional):
    step = 1 if isinstance(lo, int) else 0.5
    for value in (lo, hi):
        assert field_of(decoded_report(set_field(where, name, value)), where, name) == value
    for value in (lo - step, hi + step):
        with pytest.raises(wire.WireError) as err:
            wire.decode(report_frames(set_field(where, name, value)))
        assert err.value.reason == "bad_header" and str(err.value).startswith(f"bad_header: {name!r} must be ")
    if optional:
        assert field_of(decoded_report(set_field(where, name, None)), where, name) is None
    else:
        with pytest.raises(wire.WireError, match=f"^bad_header: {name!r} must be "):
            wire.decode(report_frames(set_field(where, name, None)))


def test_report_positions_texts_and_partition_points_at_their_limits():
    assert decoded_report(set_field(None, "position_m", [-1e7, 1e7])).position_m == (-1e7, 1e7)
    assert decoded_report(set_field(None, "position_m", [1e7, -1e7])).position_m == (1e7, -1e7)
    for position, key in [([-1e7 - 0.5, 0.0], "x"), ([1e7 + 0.5, 0.0], "x"), ([0.0, -1e7 - 0.5], "y"),
                          ([0.0, 1e7 + 0.5], "y")]:
        assert rejection(report_frames(set_field(None, "position_m", position)), wire.decode) == \
            f"bad_header: {key!r} must be a finite number in [-1e+07, 1e+07], got {position[0 if key == 'x' else 1]!r}"
    assert rejection(report_frames(set_field(None, "position_m", [1.0, 2.0, 3.0])), wire.decode) == \
        "bad_header: 'position_m' must be [x, y]"
    assert rejection(report_frames(set_field(None, "position_m", "here")), wire.decode) == \
        "bad_header: 'position_m' must be [x, y]"
    for where, name in (("hardware", "cpu_model"), ("hardware", "gpu_model")):
        assert field_of(decoded_report(set_field(where, name, "m" * 128)), where, name) == "m" * 128
        assert field_of(decoded_report(set_field(where, name, None)), where, name) is None
        assert rejection(report_frames(set_field(where, name, "m" * 129)), wire.decode) == \
            f"bad_header: {name!r} must be a string of 1..128 characters"
    assert decoded_report(set_field(None, "y_last", None)).y_last is None
    assert decoded_report(set_field(None, "y_last", 4)).y_last == 4
    assert rejection(report_frames(set_field(None, "y_last", 5)), wire.decode) == \
        "bad_header: 'y_last' must be one of (0, 1, 2, 3, 4)"
    fields = {f"f{i}": 0 for i in range(5)}
    assert rejection(report_frames(lambda r: r.update(fields)), wire.decode) == \
        "bad_header: unknown report field(s) ['f0', 'f1', 'f2', 'f3']"
    assert rejection(report_frames(set_field(None, "vehicle_id", "v 0")), wire.decode) == \
        "bad_header: 'vehicle_id' must be a vehicle id (letters, digits, _.:-, at most 64)"


def test_a_report_with_nothing_known_round_trips():
    from livemap.control import VehicleReport

    bare = VehicleReport("v0", 0.0)
    assert wire.decode(wire.encode(wire.ControlRequest(0, bare))).report == bare


def test_a_nested_field_that_is_not_a_map_is_named():
    from tests.test_wire import report

    header, _ = wire.ControlRequest(4, report()).to_wire()
    assert rejection([wire.PROTOCOL, bytes([wire.CONTROL_REQUEST]), *encode_arrays({**header, "report": "x"}, {})],
                     wire.decode) == "bad_header: 'report' must be a map"
    assert rejection(report_frames(set_field(None, "hardware", 1)), wire.decode) == \
        "bad_header: 'hardware' must be a map"
    assert rejection(report_frames(set_field(None, "channel", None)), wire.decode) == \
        "bad_header: 'channel' must be a map"
    assert rejection(worker_frames(wire.WORKER_JOB, {"job": [], "inter": {}})) == \
        "bad_header: 'parts' must be an integer >= 3 <= 35, got None"
    assert rejection(worker_frames(wire.WORKER_RESULT, {"seq": 1, "reason": None, "stage_ms": 0.0})) == \
        "bad_header: 'obs' must be a map"


# ----------------------------------------------------------------------------------- deltas and snapshots


def object_state(i, **changes):
    from livemap.map import ObjectState

    fields = dict(id=i, cls=2, position_m=(1.5, -2.0, 0.25), velocity_mps=(0.5, 0.0, -0.125), confidence=0.75,
                  first_seen_s=1.0, last_seen_s=2.5, vehicles=("v0", "v1"), observations=3)
    return ObjectState(**{**fields, **changes})


def a_delta(*states, removed=(4, 9)):
    from livemap.map import Delta

    return Delta(7, 2.5, ("v0:1", "v1:1"), tuple(states) or (object_state(1), object_state(2, cls=0)), removed)


def test_a_delta_keeps_every_field_of_every_state():
    delta = a_delta(object_state(1), object_state(2, cls=0, confidence=0.5, first_seen_s=0.0, last_seen_s=0.5,
                                                  vehicles=("v1",), observations=1))
    back = wire.decode(wire.encode(wire.DeltaMessage(delta, 0, "e")))
    assert back == wire.DeltaMessage(delta, 0, "e")
    # integer coordinates and times still travel as the float64 the wire checks for
    whole = a_delta(object_state(3, position_m=(1, 2, 3), velocity_mps=(0, 0, 1), first_seen_s=1, last_seen_s=2))
    state = wire.decode(wire.encode(wire.DeltaMessage(whole))).delta.changed[0]
    assert (state.position_m, state.velocity_mps, state.first_seen_s, state.last_seen_s) == \
        ((1.0, 2.0, 3.0), (0.0, 0.0, 1.0), 1.0, 2.0)


def test_a_delta_carries_each_new_feature_and_the_latent_size():
    latent = a_delta(object_state(1, new_feature=np.array([0.5, 1.5], np.float32)), object_state(2))
    back = wire.decode(wire.encode(wire.DeltaMessage(latent, 2))).delta.changed
    assert back[0].new_feature.dtype == np.float32 and back[0].new_feature.tolist() == [0.5, 1.5]
    assert back[1].new_feature is None
    assert wire.decode(wire.encode(wire.DeltaMessage(a_delta(), 3))).latent_dim == 3  # no new feature this time
    orb = a_delta(object_state(1), object_state(2, new_feature=np.full((2, 32), 5, np.uint8)))
    back = wire.decode(wire.encode(wire.DeltaMessage(orb, 0))).delta.changed
    assert back[0].new_feature is None and back[1].new_feature.dtype == np.uint8
    assert back[1].new_feature.tolist() == [[5] * 32] * 2


def test_a_snapshot_keeps_its_version_time_and_each_object_s_features():
    from livemap.map import Snapshot

    snap = Snapshot(12, 4.5, (object_state(1), object_state(2)), {1: [np.array([1.0, 2.0], np.float32),
                                                                     np.array([3.0, 4.0], np.float32)]})
    back = wire.decode(wire.encode(wire.SnapshotMessage(snap, 2, "e", 5)))
    assert (back.snapshot.version, back.snapshot.t_s, back.latent_dim, back.epoch, back.seq) == (12, 4.5, 2, "e", 5)
    assert back.snapshot.objects == snap.objects
    assert {k: [f.tolist() for f in v] for k, v in back.snapshot.features.items()} == {1: [[1.0, 2.0], [3.0, 4.0]]}
    empty = wire.decode(wire.encode(wire.SnapshotMessage(Snapshot(0, -np.inf, (), {}))))
    assert (empty.snapshot.version, empty.snapshot.t_s, empty.snapshot.objects, empty.latent_dim) == \
        (0, -np.inf, (), 0)


def delta_rejection(header=None, arrays=None, drop=()):
    from tests.test_wire import reencode

    return rejection(reencode(wire.DeltaMessage(a_delta(), 2), header, arrays, drop), wire.decode)


@pytest.mark.parametrize("header, arrays, drop, message", [
    ({}, {f"a{i}": np.zeros(1, np.uint8) for i in range(1, 6)}, (), "unexpected_array: ['a1', 'a2', 'a3', 'a4']"),
    ({}, {}, ("ids",), "bad_shape: ids must be int64 (-1,)"),
    ({}, {"ids": np.array([[1], [2]], np.int64)}, (), "bad_shape: ids must be int64 (-1,)"),
    ({}, {"pos": np.zeros((2, 3), np.float32)}, (), "bad_shape: pos must be float64 (2, 3)"),
    ({"vehicle_names": "v0"}, {}, (), "bad_header: vehicle_names must list at most 900 distinct vehicle ids"),
    ({"vehicle_names": ["v0", "v0"]}, {}, (), "bad_header: vehicle_names must list at most 900 distinct vehicle ids"),
    ({"vehicle_names": ["v0", "v 1"]}, {}, (), "bad_header: vehicle_names must list at most 900 distinct vehicle ids"),
    ({"vehicle_names": [f"v{i}" for i in range(901)]}, {}, (),
     "bad_header: vehicle_names must list at most 900 distinct vehicle ids"),
    ({}, {"veh": np.array([0, 5], np.int32)}, (),
     "bad_shape: veh (indices into vehicle_names) and veh_counts (N, 1) must pair up"),
    ({}, {"veh": np.array([0, -1], np.int32)}, (),
     "bad_shape: veh (indices into vehicle_names) and veh_counts (N, 1) must pair up"),
    ({}, {"veh_counts": np.array([1, 1], np.int32)}, (),
     "bad_shape: veh (indices into vehicle_names) and veh_counts (N, 1) must pair up"),
    ({}, {"veh_counts": np.array([[2], [1]], np.int32)}, (),
     "bad_shape: veh: ragged parts add up to 3 elements, the buffer has 4"),
    ({}, {"conf": np.array([0.5, np.nan], np.float32)}, (), "bad_value: conf not finite"),
    ({}, {"seen": np.array([[0.0, 1.0], [np.inf, 1.0]])}, (), "bad_value: seen not finite"),
    ({}, {"obs": np.array([1, 0], np.int32)}, (), "bad_value: obs (observations per object) must be at least 1"),
    ({}, {"cls": np.array([0, -1], np.int32)}, (), "bad_value: class ids must be non-negative"),
    ({}, {"ids": np.array([3, 3], np.int64)}, (), "bad_value: object ids must be unique within a message"),
    ({}, {"feat_rows": np.array([0], np.int64), "feat": np.zeros((1, 2), np.float32)}, (),
     "bad_shape: feat_rows and feat must pair up"),
    ({}, {"feat_rows": np.array([0], np.int32), "feat": np.zeros((1, 2), np.float64)}, (),
     "bad_shape: feat_rows and feat must pair up"),
    ({}, {"feat_rows": np.array([0, 1], np.int32), "feat": np.zeros(2, np.float32)}, (),
     "bad_shape: feat_rows and feat must pair up"),
    ({}, {"feat_rows": np.array([[0]], np.int32), "feat": np.zeros((1, 2), np.float32)}, (),
     "bad_shape: feat_rows and feat must pair up"),
    ({}, {"feat_rows": np.array([2], np.int32), "feat": np.zeros((1, 2), np.float32)}, (),
     "bad_shape: feat_rows and feat must pair up"),  # row 2 of 2 objects
    ({}, {"feat_rows": np.array([-1], np.int32), "feat": np.zeros((1, 2), np.float32)}, (),
     "bad_shape: feat_rows and feat must pair up"),
    ({}, {"feat_rows": np.array([0], np.int32)}, ("feat",), "bad_shape: feat_rows and feat must pair up"),
])
def test_a_malformed_delta_is_rejected_naming_what_is_wrong(header, arrays, drop, message):
    assert delta_rejection(header, arrays, drop) == message


def test_a_message_may_carry_up_to_the_object_limit():
    from livemap.codec import Limits
    from livemap.limits import MAX_OBJECTS_PER_MESSAGE

    def frames(n):
        arrays = {"ids": np.arange(n, dtype=np.int64), "cls": np.zeros(n, np.int32), "pos": np.zeros((n, 3)),
                  "vel": np.zeros((n, 3)), "conf": np.ones(n, np.float32), "seen": np.zeros((n, 2)),
                  "obs": np.ones(n, np.int32), "removed": np.zeros(0, np.int64)}
        arrays.update(veh=np.zeros(0, np.int32), veh_counts=np.zeros((n, 1), np.int32))
        header = {"version": 1, "t_s": 0.0, "frames": [], "vehicle_names": []}
        return [wire.PROTOCOL, bytes([wire.DELTA]), *encode_arrays(header, arrays)]

    roomy = Limits(max_header_bytes=1 << 20)
    assert len(wire.decode(frames(MAX_OBJECTS_PER_MESSAGE), roomy).delta.changed) == MAX_OBJECTS_PER_MESSAGE
    with pytest.raises(wire.WireError, match=r"^oversized: 100001 objects in one message$"):
        wire.decode(frames(MAX_OBJECTS_PER_MESSAGE + 1), roomy)


@pytest.mark.parametrize("header, arrays, drop, message", [
    ({"frames": "v0:1"}, {}, (), "bad_header: frames must be a list of frame ids"),
    ({"frames": [5]}, {}, (), "bad_header: frames must be a list of frame ids"),
    ({"frames": ["f" * 257]}, {}, (), "bad_header: frames must be a list of frame ids"),
    ({}, {}, ("removed",), "bad_shape: removed must be int64 (R,)"),
    ({}, {"removed": np.zeros(2, np.int32)}, (), "bad_shape: removed must be int64 (R,)"),
    ({}, {"removed": np.zeros((2, 1), np.int64)}, (), "bad_shape: removed must be int64 (R,)"),
    ({"t_s": None}, {}, (), "bad_header: 't_s' must be a finite number in [-inf, inf], got None"),
    ({"t_s": np.inf}, {}, (), "bad_header: 't_s' must be a finite number in [-inf, inf], got inf"),
    ({"version": -1}, {}, (), "bad_header: 'version' must be an integer >= 0, got -1"),
    ({"epoch": ""}, {}, (), "bad_header: 'epoch' must be a string of 1..128 characters"),
])
def test_a_malformed_delta_header_is_rejected_naming_what_is_wrong(header, arrays, drop, message):
    assert delta_rejection(header, arrays, drop) == message


def test_a_delta_of_frames_with_ids_as_long_as_the_limit_is_taken():
    from livemap.map import Delta

    delta = Delta(1, -np.inf, ("f" * 256,), (), ())
    assert wire.decode(wire.encode(wire.DeltaMessage(delta))).delta == delta


# ------------------------------------------------------------------------------ encode, decode, uploads


def test_an_integer_with_an_upper_limit_says_both():
    from livemap.control import Decision

    header, _ = wire.ControlResponse(1, Decision(1, 3)).to_wire()
    frames = [wire.PROTOCOL, bytes([wire.CONTROL_RESPONSE]), *encode_arrays({**header, "x": 2}, {})]
    assert rejection(frames, wire.decode) == "bad_header: 'x' must be an integer >= 0 <= 1, got 2"


def test_records_are_compressed_unless_asked_not_to():
    from tests.test_wire import upload_y3

    def codecs(frames):
        import msgpack
        return [spec[3] for spec in msgpack.unpackb(frames[2])["arrays"]]

    record = upload_y3(50)  # repeated boxes: they compress
    assert codecs(wire.encode(record))[0] == "lz4" and set(codecs(wire.encode(record, compress=False))) == {"raw"}


def test_decode_applies_the_limits_it_is_given():
    from livemap.codec import Limits
    from tests.test_wire import upload_y3

    frames = wire.encode(upload_y3())
    assert wire.decode(frames, Limits(max_array_bytes=32)).seq == 5  # boxes and features: 32 bytes each, the largest
    # the codec's reason is repeated in front of its own text
    assert rejection(frames, lambda f: wire.decode(f, Limits(max_array_bytes=31))) == \
        "oversized: oversized: array 'boxes' of 32 bytes (total 32)"


def test_long_protocol_and_type_frames_are_cut_in_the_rejection():
    assert rejection([b"P" * 20, b"\x01", b"\x80"], wire.decode) == f"bad_protocol: protocol frame {b'P' * 16!r}"
    assert rejection([wire.PROTOCOL, b"\x01" * 6, b"\x80"], wire.decode) == \
        f"bad_type: message type {bytes([1] * 4)!r}"


def test_an_upload_the_pipeline_refuses_keeps_the_pipeline_s_text():
    from livemap.pipeline import Intermediate, PipelineError, validate_intermediate
    from tests.test_wire import reencode, upload_y3

    bad = upload_y3()
    header = {**bad.intermediate.header, "y": 9}
    with pytest.raises(PipelineError) as pipeline_error:
        validate_intermediate(Intermediate(header, bad.intermediate.arrays))
    assert rejection(reencode(bad, {"y": 9}), wire.decode) == f"bad_partition: {pipeline_error.value}"
    assert rejection(reencode(bad, {"vehicle_id": "v 0"}), wire.decode) == \
        "bad_header: vehicle_id must be a vehicle id"


def test_a_check_that_misses_is_still_one_counted_rejection(monkeypatch):
    class Broken:
        TYPE = wire.HEARTBEAT

        @classmethod
        def from_wire(cls, header, arrays):
            raise KeyError("x")

    monkeypatch.setitem(wire.MESSAGES, wire.HEARTBEAT, Broken)
    with pytest.raises(wire.WireError) as err:
        wire.decode([wire.PROTOCOL, bytes([wire.HEARTBEAT]), *encode_arrays({"seq": 1}, {})])
    assert str(err.value) == "malformed: Broken: KeyError: 'x'"
    assert (err.value.reason, err.value.record, err.value.header) == ("malformed", Broken, {"seq": 1})


@pytest.mark.parametrize("proposals", ["7", [1, "2"], [True], [1.0]])
def test_worker_proposals_are_object_ids_or_none(proposals):
    header, arrays = result_wire(observations())
    header["proposals"] = proposals
    assert rejection(worker_frames(wire.WORKER_RESULT, header, arrays)) == "bad_header: proposals must be a list of ids"


def test_a_record_without_arrays_names_only_the_first_four_it_got():
    header, _ = wire.Heartbeat(3, "v0").to_wire()
    arrays = {name: np.zeros(1, np.uint8) for name in "edcba"}
    frames = [wire.PROTOCOL, bytes([wire.HEARTBEAT]), *encode_arrays(header, arrays)]
    assert rejection(frames, wire.decode) == "unexpected_array: this message carries no arrays, got ['a', 'b', 'c', 'd']"


ORB_OK = {"orb_rows": np.array([0, 1], np.int32), "orb_counts": np.array([[1], [2]], np.int32),
          "orb": np.zeros(96, np.uint8)}


def test_orb_sets_of_one_descriptor_travel_in_a_delta():
    from tests.test_wire import reencode

    delta = wire.decode(reencode(wire.DeltaMessage(a_delta(), 0), arrays=ORB_OK)).delta
    assert [s.new_feature.shape for s in delta.changed] == [(1, 32), (2, 32)]


@pytest.mark.parametrize("arrays, drop", [
    ({"orb_counts": ORB_OK["orb_counts"]}, ()), ({"orb_rows": ORB_OK["orb_rows"]}, ()), ({"orb": ORB_OK["orb"]}, ()),
    ({**ORB_OK}, ("orb",)), ({**ORB_OK}, ("orb_counts",)), ({**ORB_OK}, ("orb_rows",)),
    ({**ORB_OK, "orb_rows": np.array([0, 1], np.int64)}, ()),
    ({**ORB_OK, "orb_counts": np.array([[1], [2]], np.int64)}, ()),
    ({**ORB_OK, "orb": np.zeros(96, np.int32)}, ()),
    ({**ORB_OK, "orb_rows": np.array([[0, 1]], np.int32)}, ()),
    ({**ORB_OK, "orb_counts": np.array([1, 2], np.int32)}, ()),
    ({**ORB_OK, "orb_counts": np.array([[0], [3]], np.int32)}, ()),
    ({**ORB_OK, "orb_rows": np.array([-1, 1], np.int32)}, ()),
    ({**ORB_OK, "orb_rows": np.array([0, 2], np.int32)}, ()),  # row 2 of 2 objects
])
def test_orb_arrays_of_a_delta_must_pair_up(arrays, drop):
    assert delta_rejection({}, arrays, ("feat_rows", "feat", *drop)) == \
        "bad_shape: orb_rows, orb_counts and orb must pair up"


def test_orb_descriptors_that_do_not_fill_their_counts_are_refused():
    assert delta_rejection({}, {**ORB_OK, "orb": np.zeros(95, np.uint8)}, ("feat_rows", "feat")) == \
        "bad_shape: orb: ragged parts add up to 96 elements, the buffer has 95"
