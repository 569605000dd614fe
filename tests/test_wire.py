import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from livemap import wire
from livemap.codec import encode_arrays
from livemap.control import ChannelQuality, Decision, Hardware, VehicleReport
from livemap.control.policy import FleetRecord
from livemap.map import FEATURE_LATENT, FEATURE_ORB, FrameObservations, LiveMap, LocalMapReplica
from livemap.pipeline import Intermediate


def live_map_with_features():
    live = LiveMap(feature_kind=FEATURE_LATENT, latent_dim=3)
    deltas = []
    for k in range(4):
        feats = np.array([[k, 0, 1], [0, k, 1]], np.float32)
        deltas.append(live.apply(FrameObservations(f"v:{k}", f"v{k % 2}", 0.1 * k, np.array([0, 2], np.int32),
                                                   np.array([[k * 0.2, 0, 1], [20, k * 0.1, 1]], np.float32),
                                                   np.array([0.9, 0.5], np.float32), feats)))
    return live, deltas


def round_trip(record):
    return wire.decode(wire.encode(record))


def reencode(record, header=None, arrays=None, drop=()):
    """``record``'s frames with header fields replaced, arrays replaced or dropped: a message a buggy or hostile
    sender could make from a valid one."""
    h, a = record.to_wire()
    h, a = {**h, **(header or {})}, {**a, **(arrays or {})}
    for name in drop:
        a.pop(name, None)
    return [wire.PROTOCOL, bytes([record.TYPE]), *encode_arrays(h, a)]


def upload_y3(n=2):
    header = {"frame_id": "v0:7", "vehicle_id": "v0", "index": 7, "t_s": 0.7, "y": 3, "invalid_depth": 0,
              "stage_ms": {"detect_ms": 1.0}}
    arrays = {"boxes": np.tile(np.array([[10, 10, 20, 30]], np.float32), (n, 1)),
              "class_ids": np.zeros(n, np.int32), "confidences": np.full(n, 0.8, np.float32),
              "positions": np.zeros((n, 3), np.float32), "features": np.zeros((n, 4), np.float32)}
    return wire.Upload(5, Intermediate(header, arrays))


def report():
    return VehicleReport("v0", 50.0, (12.5, -3.0), 1.25, 0.7, Hardware("Cortex-A57", 4, 1479.0, "Maxwell", 921.6),
                         ChannelQuality(-61.0, None, 54.0), frames=12, frames_in_flight=2, latency_ms_last=83.5,
                         y_last=3)


def fleet():
    return (FleetRecord("v0", (12.5, -3.0), 50.0, 0.7), FleetRecord("cav_1", (-1e6, 2.25), 25.0, 1.5))


def every_record():
    live, deltas = live_map_with_features()
    return [upload_y3(), wire.Result("v0:7", 5, "dropped", "deadline", 12, "abc"),
            wire.Heartbeat(3, "v0"), wire.Heartbeat(3, epoch="abc", version=9),
            wire.ControlRequest(4, report()), wire.ControlResponse(4, Decision(1, 2), "abc"),
            wire.ControlResponse(5, Decision(0, 4), "abc", fleet()),
            wire.DeltaMessage(deltas[-1], 3, "abc"), wire.SnapshotRequest("v0", 2),
            wire.SnapshotMessage(live.snapshot(), 3, "abc", 2)]


def test_small_records_round_trip_exactly():
    for record in every_record():
        back = round_trip(record)
        assert type(back) is type(record)
        if isinstance(record, (wire.Result, wire.Heartbeat, wire.ControlRequest, wire.ControlResponse,
                               wire.SnapshotRequest)):
            assert back == record
    up = round_trip(upload_y3())
    assert up.seq == 5 and up.intermediate.header == upload_y3().intermediate.header
    assert all(np.array_equal(up.intermediate.arrays[k], v) for k, v in upload_y3().intermediate.arrays.items())


def test_delta_and_snapshot_round_trip_rebuild_the_same_replica():
    live, deltas = live_map_with_features()
    direct, wired = LocalMapReplica(feature_kind=FEATURE_LATENT, latent_dim=3), \
        LocalMapReplica(feature_kind=FEATURE_LATENT, latent_dim=3)
    for d in deltas:
        msg = round_trip(wire.DeltaMessage(d, 3, "e1"))
        back = msg.delta
        assert msg.epoch == "e1" and msg.latent_dim == 3
        assert back.version == d.version and back.frames == d.frames and back.removed == d.removed
        assert [s.position_m for s in back.changed] == [s.position_m for s in d.changed]
        assert [s.observations for s in back.changed] == [s.observations for s in d.changed]
        direct.apply(d)
        wired.apply(back)
    assert direct.states.keys() == wired.states.keys()
    assert all(direct.states[k].position_m == wired.states[k].position_m for k in direct.states)
    assert sorted(s.observations for s in wired.states.values()) == [4, 4]  # two objects, four frames
    assert all(np.array_equal(direct.store.latents(direct.store.slot_of[k]), wired.store.latents(wired.store.slot_of[k]))
               for k in direct.states)
    snap = round_trip(wire.SnapshotMessage(live.snapshot(), 3, "e1", 7))
    assert (snap.epoch, snap.seq) == ("e1", 7)
    fresh = LocalMapReplica(feature_kind=FEATURE_LATENT, latent_dim=3)
    fresh.load_snapshot(snap.snapshot)
    probe = FrameObservations("v:9", "v0", 0.5, np.array([0], np.int32), np.array([[0.7, 0, 1]], np.float32),
                              np.array([0.9], np.float32), np.array([[3, 0, 1]], np.float32))
    assert fresh.match(probe).object_ids == live.match(probe).object_ids
    assert {k: [f.tolist() for f in v] for k, v in snap.snapshot.features.items()} == \
        {k: [f.tolist() for f in v] for k, v in live.snapshot().features.items()}


def test_orb_descriptors_travel_with_deltas_and_snapshots():
    live = LiveMap(feature_kind=FEATURE_ORB)
    rng = np.random.default_rng(0)
    replica = LocalMapReplica(feature_kind=FEATURE_ORB)
    for k in range(3):
        descs = [rng.integers(0, 256, (5, 32), dtype=np.uint8), np.zeros((0, 32), np.uint8)]
        d = live.apply(FrameObservations(f"v:{k}", "v0", 0.1 * k, np.array([0, 2], np.int32),
                                         np.array([[0, 0, 1], [20, 0, 1]], np.float32), np.array([0.9, 0.5], np.float32),
                                         descs))
        assert replica.apply(round_trip(wire.DeltaMessage(d, 0)).delta)
    for obj_id in live.store.slot_of:
        mine = live.store.views(live.store.slot_of[obj_id])
        theirs = replica.store.views(replica.store.slot_of[obj_id])
        assert len(mine) == len(theirs) and all(np.array_equal(a, b) for a, b in zip(mine, theirs))
    fresh = LocalMapReplica(feature_kind=FEATURE_ORB)
    fresh.load_snapshot(round_trip(wire.SnapshotMessage(live.snapshot(), 0)).snapshot)
    assert [len(fresh.store.views(fresh.store.slot_of[i])) for i in sorted(fresh.states)] == \
        [len(live.store.views(live.store.slot_of[i])) for i in sorted(live.store.slot_of)]


def test_worker_records_round_trip_exactly():
    obs = FrameObservations("v0:7", "v0", 0.7, np.array([0, 2], np.int32), np.ones((2, 3), np.float32),
                            np.array([0.5, 0.9], np.float32), [np.ones((3, 32), np.uint8), np.zeros((0, 32), np.uint8)])
    result = wire.decode_worker(wire.encode(wire.WorkerResult(4, None, 1.5, obs, [None, 7], 3)), wire.DEFAULT_LIMITS)
    assert (result.seq, result.reason, result.stage_ms, result.proposals, result.proposals_version) == \
        (4, None, 1.5, [None, 7], 3)
    assert [f.shape for f in result.obs.features] == [(3, 32), (0, 32)]
    assert np.array_equal(result.obs.positions_m, obs.positions_m) and result.obs.positions_m.dtype == np.float32
    upload = wire.encode(upload_y3())  # a job carries the upload as it arrived, compressed
    job = wire.decode_worker(wire.encode(wire.WorkerJob(9, 1.0, 0.5, tuple(upload))), wire.DEFAULT_LIMITS)
    assert (job.seq, job.received_s, job.deadline_s, job.upload) == (9, 1.0, 0.5, tuple(upload))
    assert job.intermediate.header == upload_y3().intermediate.header
    with pytest.raises(wire.WireError, match="bad_protocol"):  # a worker message is not a vehicle's, nor back
        wire.decode(wire.encode(wire.WorkerReady(1, "none", 0)))
    with pytest.raises(wire.WireError, match="bad_protocol"):
        wire.decode_worker(wire.encode(upload_y3()), wire.DEFAULT_LIMITS)


@pytest.mark.parametrize("frames, reason", [
    ([b"HTTP/1.1", b"\x01", b"\x80"], "bad_protocol"),
    ([b"LMAP/2", b"\x01", b"\x80"], "bad_protocol"),  # the previous protocol version is refused, not misread
    ([wire.PROTOCOL, b"\x63", b"\x80"], "bad_type"),
    ([wire.PROTOCOL, b"\x01"], "truncated"),
    ([wire.PROTOCOL, b"\x06", b"\xc1"], "bad_header"),
    ([wire.PROTOCOL, b"\x05", "not bytes"], "malformed"),
])
def test_bad_envelopes(frames, reason):
    with pytest.raises(wire.WireError) as err:
        wire.decode(frames)
    assert err.value.reason == reason


def test_a_socket_takes_only_its_records():
    with pytest.raises(wire.WireError) as err:
        wire.decode(wire.encode(wire.Heartbeat(1, "v0")), expect=(wire.SnapshotRequest,))
    assert err.value.reason == "unexpected_type"


def _spec_frames(shape, dtype="uint8", codec="raw", buffer=b"", msg_type=wire.UPLOAD):
    head = msgpack.packb({**upload_y3().to_wire()[0], "arrays": [["color", dtype, shape, codec]]})
    return [wire.PROTOCOL, bytes([msg_type]), head, buffer]


@pytest.mark.parametrize("shape, reason", [
    ([2 ** 24, 2 ** 24, 2 ** 16], "oversized"),  # 2**64 bytes: 0 in int64, which passed every size check
    ([2 ** 24 + 1], "bad_shape"),  # no axis is that long
    ([True, 4], "bad_shape"),  # a bool is not a dimension (TypeError in reshape)
    ([4.0, 4], "bad_shape"),
    ([-1], "bad_shape"),
])
@pytest.mark.parametrize("msg_type", [wire.UPLOAD, wire.SNAPSHOT_REQUEST])
def test_the_shapes_that_killed_the_edge_are_counted_rejections(shape, reason, msg_type):
    with pytest.raises(wire.WireError) as err:
        wire.decode(_spec_frames(shape, msg_type=msg_type))
    assert err.value.reason == reason


def test_bad_delta_contents():
    _, deltas = live_map_with_features()
    record = wire.DeltaMessage(deltas[-1], 3)
    pos = record.to_wire()[1]["pos"]
    cases = [({}, {"pos": pos[:1]}, (), "bad_shape"),
             ({"vehicle_names": "everyone"}, {}, (), "bad_header"),
             ({}, {"feat_rows": np.array([99], np.int32), "feat": np.zeros((1, 3), np.float32)}, (), "bad_shape"),
             ({}, {"obs": np.zeros(len(pos), np.int32)}, (), "bad_value"),
             ({}, {}, ("obs",), "bad_shape"),  # a delta of protocol 1, which had no observation counts
             ({}, {"pos": np.full_like(pos, np.nan)}, (), "bad_value"),  # a NaN position is not published
             ({}, {"pos": np.where(np.arange(pos.size).reshape(pos.shape) == 0, np.inf, pos)}, (), "bad_value"),
             ({"t_s": math.nan}, {}, (), "bad_header"),
             ({"version": True}, {}, (), "bad_header"),
             ({}, {"ids": np.zeros(len(pos), np.int64)}, (), "bad_value"),  # one id twice
             ({}, {"extra": np.zeros(1, np.uint8)}, (), "unexpected_array")]
    for header, arrays, drop, reason in cases:
        with pytest.raises(wire.WireError) as err:
            wire.decode(reencode(record, header, arrays, drop))
        assert err.value.reason == reason, (header, list(arrays), drop)


@pytest.mark.parametrize("field, value", [
    ("coverage_radius_m", -1.0), ("coverage_radius_m", math.inf), ("coverage_radius_m", True),
    ("position_m", [1.0]), ("position_m", [math.nan, 0.0]), ("heading_rad", "north"), ("frames", -1),
    ("frames_in_flight", 1.5), ("y_last", 5), ("vehicle_id", "v 0"), ("vehicle_id", "x" * 65),
    ("hardware", {"cpu_cores": 0}), ("hardware", {"cpu_model": "x" * 200}), ("channel", {"rssi_dbm": 1e9}),
    ("channel", {"noise_dbm": -90.0}), ("fuel_l", 3.0),
])
def test_a_control_report_is_checked_field_by_field(field, value):
    header, _ = wire.ControlRequest(4, report()).to_wire()
    if field in ("hardware", "channel"):
        header["report"][field] = {**header["report"][field], **value}
    else:
        header["report"][field] = value
    frames = [wire.PROTOCOL, bytes([wire.CONTROL_REQUEST]), *encode_arrays(header, {})]
    with pytest.raises(wire.WireError) as err:
        wire.decode(frames)
    assert err.value.reason == "bad_header"


@pytest.mark.parametrize("header", [{"x": 2}, {"x": True}, {"y": 5}, {"y": -1}, {"seq": "1"}])
def test_a_control_response_outside_the_decisions_is_rejected(header):
    with pytest.raises(wire.WireError, match="bad_header"):
        wire.decode(reencode(wire.ControlResponse(1, Decision(1, 3)), header))


def test_a_control_responses_fleet_is_checked_for_types_sizes_and_finiteness():
    record = wire.ControlResponse(5, Decision(1, 3), "e", fleet())
    h, a = record.to_wire()
    assert h["fleet_ids"] == ["v0", "cav_1"] and a["fleet_pos_m"].tolist() == [[12.5, -3.0], [-1e6, 2.25]]
    assert a["fleet_radius_m"].tolist() == [50.0, 25.0] and a["fleet_t_s"].tolist() == [0.7, 1.5]
    assert round_trip(wire.ControlResponse(5, Decision(1, 3))).fleet == ()
    pos = a["fleet_pos_m"]
    cases = [({"fleet_ids": "everyone"}, {}, (), "bad_header"),
             ({"fleet_ids": ["v0", "v0"]}, {}, (), "bad_header"),  # one vehicle twice
             ({"fleet_ids": ["v0", "no spaces"]}, {}, (), "bad_header"),
             ({"fleet_ids": [f"v{k}" for k in range(wire.MAX_FLEET_RECORDS + 1)]}, {}, (), "bad_header"),
             ({"fleet_ids": ["v0"]}, {}, (), "bad_shape"),  # 1 id, 2 rows
             ({}, {"fleet_pos_m": pos.astype(np.float32)}, (), "bad_shape"),
             ({}, {"fleet_pos_m": pos.reshape(4)}, (), "bad_shape"),
             ({}, {"fleet_radius_m": np.array([50.0, np.nan])}, (), "bad_value"),
             ({}, {"fleet_t_s": np.array([np.inf, 0.0])}, (), "bad_value"),
             ({}, {"fleet_radius_m": np.array([50.0, 0.0])}, (), "bad_value"),  # no circle
             ({}, {"fleet_radius_m": np.array([50.0, 1e5])}, (), "bad_value"),
             ({}, {"fleet_pos_m": pos * 100.0}, (), "bad_value"),  # 1e8 m: off the planet
             ({}, {}, ("fleet_t_s",), "bad_shape"),
             ({}, {"extra": np.zeros(2)}, (), "unexpected_array"),
             ({"fleet_ids": None}, {}, (), "unexpected_array")]  # arrays without the ids
    for header, arrays, drop, reason in cases:
        with pytest.raises(wire.WireError) as err:
            wire.decode(reencode(record, header, arrays, drop))
        assert err.value.reason == reason, (header, list(arrays), drop)


@pytest.mark.parametrize("header", [{"status": "maybe"}, {"seq": -1}, {"frame_id": 7}, {"reason": "r" * 500},
                                    {"version": 1.5}])
def test_a_result_outside_its_fields_is_rejected(header):
    with pytest.raises(wire.WireError, match="bad_header"):
        wire.decode(reencode(wire.Result("v0:1", 1, "applied"), header))


def test_a_result_carries_the_edges_stage_times_and_queue_exactly():
    times = {"decode": 1.25, "detect": 40.5, "project": 0.75, "combine": 2.0}
    result = round_trip(wire.Result("v0:1", 1, "applied", None, 3, "abc", times, 12.5))
    assert (result.edge_ms, result.queue_ms) == (times, 12.5)
    assert list(result.edge_ms) == ["decode", "detect", "project", "combine"]  # in the stages' order
    assert round_trip(wire.Result("v0:1", 1, "dropped", "deadline", 3, "abc")).edge_ms is None
    ints = round_trip(wire.Result("v0:1", 1, "applied", edge_ms={"combine": 2}, queue_ms=0))  # msgpack ints
    assert (ints.edge_ms, type(ints.edge_ms["combine"]), ints.queue_ms, type(ints.queue_ms)) == \
        ({"combine": 2.0}, float, 0.0, float)
    assert wire.EDGE_TIMES == ("decode", "detect", "project", "extract", "combine")


@pytest.mark.parametrize("header, message", [
    ({"edge_ms": [1.0, 2.0]}, "'edge_ms' must be a map of at most 5 stage times"),
    ({"edge_ms": {k: 1.0 for k in "abcdef"}}, "'edge_ms' must be a map of at most 5 stage times"),
    ({"edge_ms": {"verify": 1.0}}, "'edge_ms': stage names are ('decode', 'detect', 'project', 'extract', 'combine')"),
    ({"edge_ms": {"detect": float("nan")}}, "'detect' must be a finite number in [0, 3.6e+06], got nan"),
    ({"edge_ms": {"detect": float("inf")}}, "'detect' must be a finite number in [0, 3.6e+06], got inf"),
    ({"edge_ms": {"detect": -0.5}}, "'detect' must be a finite number in [0, 3.6e+06], got -0.5"),
    ({"edge_ms": {"detect": 4e6}}, "'detect' must be a finite number in [0, 3.6e+06], got 4000000.0"),
    ({"edge_ms": {"detect": "1.0"}}, "'detect' must be a finite number in [0, 3.6e+06], got '1.0'"),
    ({"edge_ms": {"detect": True}}, "'detect' must be a finite number in [0, 3.6e+06], got True"),
    ({"edge_ms": {"detect": None}}, "'detect' must be a finite number in [0, 3.6e+06], got None"),
    ({"edge_ms": "fast"}, "'edge_ms' must be a map of at most 5 stage times"),
    ({"queue_ms": -1.0}, "'queue_ms' must be a finite number in [0, 3.6e+06], got -1.0"),
    ({"queue_ms": float("nan")}, "'queue_ms' must be a finite number in [0, 3.6e+06], got nan"),
    ({"queue_ms": [1.0]}, "'queue_ms' must be a finite number in [0, 3.6e+06], got [1.0]"),
])
def test_a_results_stage_times_outside_their_bounds_are_rejected(header, message):
    with pytest.raises(wire.WireError) as err:
        wire.decode(reencode(wire.Result("v0:1", 1, "applied", edge_ms={"combine": 1.0}), header))
    assert (err.value.reason, str(err.value)) == ("bad_header", f"bad_header: {message}")


def test_a_results_stage_times_with_a_non_string_key_are_rejected():
    h, _ = wire.Result("v0:1", 1, "applied").to_wire()
    packed = msgpack.packb({**h, "edge_ms": {1: 2.0}, "arrays": []})
    with pytest.raises(wire.WireError) as err:  # msgpack itself refuses a map key that is not a string
        wire.decode([wire.PROTOCOL, bytes([wire.RESULT]), packed])
    assert str(err.value) == "bad_header: bad_header: not msgpack (ValueError)"


def test_a_rejected_upload_keeps_its_header_for_the_answer():
    with pytest.raises(wire.WireError) as err:
        wire.decode(reencode(upload_y3(), {"y": 9}))
    assert err.value.reason == "bad_partition" and err.value.record is wire.Upload
    assert (err.value.header["frame_id"], err.value.header["seq"]) == ("v0:7", 5)


# -------------------------------------------------------------------- structure-aware fuzz of every record

_PACKABLE_INT = st.integers(-2 ** 63, 2 ** 64 - 1)  # what msgpack can carry
_JUNK = st.one_of(st.none(), st.booleans(), _PACKABLE_INT, st.floats(allow_nan=True), st.text(max_size=8),
                  st.binary(max_size=8), st.lists(st.integers(-3, 2 ** 25), max_size=4),
                  st.dictionaries(st.text(max_size=4), _PACKABLE_INT, max_size=2))
_DTYPES = ["uint8", "int32", "int64", "uint16", "float16", "float32", "float64", "bool", "object", "<i8"]


@st.composite
def mutated_message(draw):
    """A valid message of any type, then one to three mutations past the header parser: a header field replaced
    (top level or nested), an array spec's shape, dtype or codec changed, an array's buffer cut or flipped."""
    records = every_record()
    record = records[draw(st.integers(0, len(records) - 1))]
    frames = wire.encode(record, compress=draw(st.booleans()))
    head = msgpack.unpackb(frames[2])
    buffers = [bytearray(b) for b in frames[3:]]
    for _ in range(draw(st.integers(1, 3))):
        what = draw(st.sampled_from(["field", "nested", "shape", "dtype", "codec", "buffer", "drop"]))
        keys = [k for k in head if k != "arrays"]
        if what == "field" and keys:
            head[draw(st.sampled_from(keys))] = draw(_JUNK)
        elif what == "nested":
            nested = [k for k in keys if isinstance(head[k], dict) and head[k]]
            if nested:
                sub = head[draw(st.sampled_from(nested))]
                sub[draw(st.sampled_from(list(sub)))] = draw(_JUNK)
        elif head["arrays"]:
            i = draw(st.integers(0, len(head["arrays"]) - 1))
            spec = head["arrays"][i]
            if what == "shape":
                spec[2] = draw(st.lists(st.one_of(st.integers(-1, 2 ** 24 + 1), st.booleans(),
                                                  st.sampled_from([2 ** 24, 2 ** 16, 0])), max_size=5))
            elif what == "dtype":
                spec[1] = draw(st.sampled_from(_DTYPES))
            elif what == "codec":
                spec[3] = draw(st.sampled_from(["raw", "lz4", "lz4s", "zip"]))
            elif what == "buffer" and buffers[i]:
                j = draw(st.integers(0, len(buffers[i]) - 1))
                if draw(st.booleans()):
                    buffers[i][j] ^= 0xFF
                else:
                    del buffers[i][j:]
            elif what == "drop":
                del head["arrays"][i]
                del buffers[i]
    return [frames[0], frames[1], msgpack.packb(head, use_bin_type=True), *map(bytes, buffers)]


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated_message())
def test_mutations_of_valid_messages_are_only_counted_rejections(frames):
    try:
        wire.decode(frames)
    except wire.WireError as exc:
        assert exc.reason and exc.reason != "malformed", exc  # a check names what is wrong, not a missed case
