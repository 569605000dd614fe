"""The fuzzing harness (issue 21): generated and mutated messages against every decoder in ``livemap.wire`` and
``livemap.codec``, and against the real edge's receive loops over real sockets. 0 crashes: a decoder raises only
``WireError`` / ``CodecError`` (each counted by its reason), and the edge counts every message it gets (a
rejection by reason, or a frame, heartbeat, control request or snapshot served) and stays up.

Hypothesis draws each case: a valid message of any record type and a list of mutations (random bytes, bit flips,
truncation, wrong versions and types, huge and overflowing shapes, bools and floats as integers, bad LZ4, NaN and
Inf, deep msgpack nesting, wrong field types); each case also yields ``VARIANTS`` further mutants from its seed,
so that 10,000 messages stay within the default suite's time. ``@pytest.mark.slow`` runs 100,000 of each.
"""

from __future__ import annotations

import collections
import math
import random
import time

import lz4.block
import msgpack
import numpy as np
import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from livemap import wire
from livemap.codec import CodecError, decode_arrays, unpack_ragged
from livemap.control import ChannelQuality, Decision, Hardware, VehicleReport
from livemap.control.policy import FleetRecord
from livemap.map import Delta, FrameObservations, ObjectState, Snapshot
from livemap.pipeline import Intermediate
from tests.test_edge_server import VEHICLE, fixed_plane, make_frame, start_edge, stop_edge
from tools.processes import wait_until

VARIANTS = 9  # mutants per hypothesis case beyond the drawn one


# ------------------------------------------------------------------------------------------ the corpus


def _state(i: int, vehicles=("v0",)) -> ObjectState:
    return ObjectState(i, 2, (1.0 * i, 2.0, 0.0), (0.5, 0.0, 0.0), 0.9, 0.0, 1.0, vehicles, 3)


# The uploads' send time: ahead of the edge's clock, which counts as just sent (docs/design.md), so they never go
# stale however long a run takes and the valid ones reach the queue, the stages and the map.
SENT_UNIX_S = 1e10


def _corpus() -> list[list[bytes]]:
    plane = fixed_plane(n_boxes=2)
    frame = make_frame(3)
    uploads = [wire.encode(wire.Upload(7, plane.vehicle_stages(frame, y), sent_unix_s=SENT_UNIX_S,
                                       pose_m=(0.0, 0.0, 0.0))) for y in range(4)]
    inter4 = plane.vehicle_stages(frame, 3)
    inter4 = Intermediate({**inter4.header, "y": 4, "proposals_version": 2},
                          {**inter4.arrays, "proposals": np.array([1, -1], np.int64)})
    uploads.append(wire.encode(wire.Upload(8, inter4, sent_unix_s=SENT_UNIX_S)))
    latent = Intermediate(plane.vehicle_stages(frame, 3).header,
                          {**plane.vehicle_stages(frame, 3).arrays, "features": np.ones((2, 4), np.float32)})
    uploads.append(wire.encode(wire.Upload(9, latent, sent_unix_s=SENT_UNIX_S)))
    report = VehicleReport(VEHICLE, 50.0, (1.0, 2.0), 0.5, 3.0, Hardware("cpu", 4, 2000.0, None, None),
                           ChannelQuality(-60.0, None, 54.0), 10, 1, 35.0, 3)
    delta = Delta(4, 1.5, ("v0:1",), (_state(1), _state(2, ("v0", "v1"))), (3,))
    snap = Snapshot(5, 2.0, (_state(1), _state(2)), {1: [np.ones(4, np.float32)]})
    obs = FrameObservations("v0:1", "v0", 0.5, np.array([2, 0], np.int32), np.ones((2, 3), np.float32),
                            np.array([0.5, 0.9], np.float32), [np.ones((3, 32), np.uint8), np.zeros((0, 32), np.uint8)])
    return uploads + [
        wire.encode(wire.Result("v0:1", 3, "dropped", "deadline", 4, "e")),
        wire.encode(wire.ControlRequest(2, report)),
        wire.encode(wire.ControlResponse(2, Decision(1, 3), "e")),
        wire.encode(wire.ControlResponse(3, Decision(0, 4), "e", (FleetRecord("v0", (1.0, 2.0), 50.0, 3.0),
                                                                  FleetRecord("v1", (-4.0, 0.5), 25.0, 2.5)))),
        wire.encode(wire.Heartbeat(5, VEHICLE)),
        wire.encode(wire.DeltaMessage(delta, 0, "e")),
        wire.encode(wire.DeltaMessage(Delta(6, 2.5, ("v0:2",), (replace_feature(_state(1)),), ()), 4, "e")),
        wire.encode(wire.SnapshotRequest(VEHICLE, 1)),
        *[wire.encode(m) for m in wire.snapshot_chunks(snap, 4, "e", 1, 1)],
        wire.encode(wire.WorkerJob(1, 0.5, 1.0, tuple(uploads[1]))),
        wire.encode(wire.WorkerReady(123, "none", 0)),
        wire.encode(wire.WorkerResult(1, None, 1.0, obs, [None, 2], 3, {"data_plane.invalid_depth": 1})),
        wire.encode(wire.WorkerResult(2, "deadline", 0.0)),
    ]


def replace_feature(s: ObjectState) -> ObjectState:
    from dataclasses import replace

    return replace(s, new_feature=np.ones(4, np.float32))


CORPUS = _corpus()


# ------------------------------------------------------------------------------------------ mutations

ODD_VALUES = [True, False, 1.5, -1, 2 ** 63, -(2 ** 63) - 1, 2 ** 64 + 5, math.nan, math.inf, -math.inf, "", "x" * 300,
              None, [], {}, [[[]]], {"a": {"b": 1}}, b"\x00", 0, 10 ** 30]
ODD_SHAPES = [[2 ** 24, 2 ** 24, 2 ** 16], [True, 3], [3.0, 2], [-1], [2 ** 63], [0, 2 ** 40], [1] * 40, "shape",
              [2 ** 24] * 4, [1.5e300], [None]]


def _nested(depth: int) -> bytes:
    return b"\x91" * depth + b"\xc0"  # [[[...[nil]...]]] in msgpack


def _header(frames: list[bytes]):
    try:
        h = msgpack.unpackb(frames[2], raw=False)
        return h if isinstance(h, dict) else None
    except Exception:  # noqa: BLE001
        return None


def mutate(frames: list[bytes], op: int, a: int, b: int) -> list[bytes]:
    """One mutation (``op``; ``a`` and ``b`` pick where and what). A mutation that does not fit the message (an
    earlier one broke what it works on) gives random bytes in one of its frames instead."""
    try:
        return _mutate(frames, op, a, b)
    except Exception:  # noqa: BLE001 -- the mutator's own trouble, not the decoders'
        return _mutate(frames or [b""], 0, a, b)


def _mutate(frames: list[bytes], op: int, a: int, b: int) -> list[bytes]:
    frames = [bytes(f) for f in frames] or [b""]
    r = random.Random(a * 7919 + b)
    kind = op % 16
    if kind == 0:  # random bytes in a frame
        i = a % len(frames)
        frames[i] = r.randbytes(b % 300)
    elif kind == 1:  # bit flips
        i = a % len(frames)
        if frames[i]:
            buf = bytearray(frames[i])
            for _ in range(1 + b % 8):
                k = r.randrange(len(buf))
                buf[k] ^= 1 << r.randrange(8)
            frames[i] = bytes(buf)
    elif kind == 2:  # truncation: frames or bytes
        if b % 2:
            frames = frames[:a % (len(frames) + 1)]
        else:
            i = a % len(frames)
            frames[i] = frames[i][:b % (len(frames[i]) + 1)]
    elif kind == 3:  # wrong version or type
        if b % 2:
            frames[0] = [b"LMAP/3", b"LMAP/4", b"LMAPW/1", b"", b"LMAP/4\x00", wire.WORKER_PROTOCOL, wire.PROTOCOL][a % 7]
        elif len(frames) > 1:
            frames[1] = bytes([a % 256]) if a % 5 else b"\x01\x02"
    elif kind in (4, 5, 6) and (h := _header(frames)) is not None:  # a header field set to an odd value
        keys = [k for k in h if k != "arrays"] or ["x"]
        key = keys[a % len(keys)]
        value = ODD_VALUES[b % len(ODD_VALUES)]
        if kind == 5 and isinstance(h.get(key), dict) and h[key]:  # one level down (a report, a job)
            sub = dict(h[key])
            sub[list(sub)[b % len(sub)]] = value
            value = sub
        elif kind == 6 and isinstance(h.get(key), list) and h[key]:  # inside a list (vehicles, frames, a pose)
            value = list(h[key])
            value[b % len(value)] = ODD_VALUES[a % len(ODD_VALUES)]
        h[key] = value
        frames[2] = msgpack.packb(h, use_bin_type=True)
    elif kind in (7, 8) and (h := _header(frames)) is not None and h.get("arrays"):  # array specs: shape, dtype
        specs = h["arrays"]
        spec = list(specs[a % len(specs)])
        if kind == 7:
            spec[2] = ODD_SHAPES[b % len(ODD_SHAPES)]
        else:
            spec[1 + b % 3] = ["complex64", "object", "int8", "float64", "bool", True, 3, "lz9", None][a % 9]
        specs[a % len(specs)] = spec
        frames[2] = msgpack.packb(h, use_bin_type=True)
    elif kind == 9 and (h := _header(frames)) is not None and h.get("arrays"):  # bad LZ4
        specs = h["arrays"]
        i = a % len(specs)
        specs[i] = [specs[i][0], specs[i][1], specs[i][2], "lz4"]
        frames[2] = msgpack.packb(h, use_bin_type=True)
        if 3 + i < len(frames):
            frames[3 + i] = [r.randbytes(b % 64 + 1), b"\xff" * 20, b"", lz4.block.compress(b"\0" * 9000,
                                                                                          store_size=False)][b % 4]
    elif kind == 10 and (h := _header(frames)) is not None and h.get("arrays"):  # NaN / Inf in a float array
        for i, (name, dtype, shape, codec) in enumerate(h["arrays"]):
            if dtype.startswith("float") and 3 + i < len(frames):
                arr = np.zeros(shape, dtype) + 1
                if arr.size:
                    arr.reshape(-1)[b % arr.size] = [np.nan, np.inf, -np.inf][a % 3]
                h["arrays"][i] = [name, dtype, shape, "raw"]
                frames[3 + i] = arr.tobytes()
                break
        frames[2] = msgpack.packb(h, use_bin_type=True)
    elif kind == 11:  # deep msgpack nesting, as the header or inside it
        depth = [10, 200, 1000, 5000, 100_000][b % 5]
        if a % 2 and (h := _header(frames)) is not None:
            frames[2] = b"\x82" + msgpack.packb("arrays") + msgpack.packb(h.get("arrays", [])) + \
                msgpack.packb("deep") + _nested(depth)
        else:
            frames[2] = _nested(depth)
    elif kind == 12:  # frames added or repeated
        frames = frames + [frames[a % len(frames)]] * (1 + b % 3)
    elif kind == 13 and (h := _header(frames)) is not None and h.get("arrays"):  # a raw buffer of the wrong size
        i = a % len(h["arrays"])
        h["arrays"][i][3] = "raw"
        frames[2] = msgpack.packb(h, use_bin_type=True)
        if 3 + i < len(frames):
            frames[3 + i] = frames[3 + i][: b % 17]
    elif kind == 14 and (h := _header(frames)) is not None:  # keys of the wrong type
        frames[2] = msgpack.packb({**{str(k): v for k, v in h.items()}, "arrays": h.get("arrays", "none")} if b % 2
                                  else [h.get("arrays")], use_bin_type=True)
    elif kind == 15 and (h := _header(frames)) is not None and h.get("arrays"):  # ragged tables that do not add up
        for i, (name, dtype, shape, codec) in enumerate(h["arrays"]):
            if name.endswith(("counts", "shapes", "rects")) and 3 + i < len(frames):
                table = np.full(shape, [2 ** 31 - 1, -5, 7, 0][b % 4], dtype)
                h["arrays"][i] = [name, dtype, shape, "raw"]
                frames[3 + i] = table.tobytes()
                frames[2] = msgpack.packb(h, use_bin_type=True)
                break
    return frames


def mutants(base: int, ops: list[tuple[int, int, int]], seed: int) -> list[list[bytes]]:
    """The drawn mutant and ``VARIANTS`` more from ``seed`` (one to four random mutations each)."""
    out = []
    frames = CORPUS[base % len(CORPUS)]
    for op in ops:
        frames = mutate(frames, *op)
    out.append(frames)
    r = random.Random(seed)
    for _ in range(VARIANTS):
        frames = CORPUS[r.randrange(len(CORPUS))]
        for _ in range(r.randint(1, 4)):
            frames = mutate(frames, r.randrange(16), r.randrange(1 << 16), r.randrange(1 << 16))
        out.append(frames)
    return out


CASES = st.tuples(st.integers(0, len(CORPUS) - 1),
                  st.lists(st.tuples(st.integers(0, 15), st.integers(0, 1 << 16), st.integers(0, 1 << 16)),
                           min_size=1, max_size=4),
                  st.integers(0, 2 ** 32))


# ------------------------------------------------------------------------------------------ the decoders


def decode_everywhere(frames: list[bytes], reasons: collections.Counter) -> None:
    """Every decoder on one message; anything but a WireError / CodecError fails the test."""
    for name, fn in (("decode", lambda f: wire.decode(f)),
                     ("decode_deferred", lambda f: wire.decode(f, defer=wire.DEFERRED_ARRAYS)),
                     ("decode_worker", lambda f: wire.decode_worker(f, wire.DEFAULT_LIMITS)),
                     ("decode_arrays", lambda f: decode_arrays(f[2:])),
                     ("peek_upload", wire.peek_upload)):
        try:
            record = fn(frames)
        except (wire.WireError, CodecError) as exc:
            reasons[f"{name}:{exc.reason}"] += 1
            continue
        reasons[f"{name}:ok"] += 1
        if isinstance(record, wire.WorkerJob):  # the job's own upload, as a worker decodes it
            try:
                record.upload_record()
            except wire.WireError as exc:
                reasons[f"job_upload:{exc.reason}"] += 1
        if isinstance(record, wire.SnapshotMessage):
            wire.merge_chunks([record] * record.chunks) if record.chunks == 1 else None
    if len(frames) > 3 and len(frames[3]) and len(frames[3]) % 4 == 0:  # the ragged unpacker on raw tables
        try:
            unpack_ragged(np.frombuffer(frames[3], np.uint8), np.frombuffer(frames[3], np.int32).reshape(-1, 1))
        except ValueError:
            reasons["unpack_ragged:ValueError"] += 1


def run_decoders(examples: int) -> collections.Counter:
    reasons: collections.Counter = collections.Counter()

    @settings(max_examples=examples, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(CASES)
    def fuzz(case):
        for frames in mutants(*case):
            decode_everywhere(frames, reasons)
            reasons["messages"] += 1

    fuzz()
    return reasons


def test_10000_mutated_messages_through_every_decoder_raise_only_counted_rejections():
    reasons = run_decoders(1000)
    assert reasons["messages"] == 10_000
    rejected = sum(v for k, v in reasons.items() if k.startswith("decode:") and not k.endswith(":ok"))
    assert rejected >= 8_000, reasons  # most mutants are malformed; each is a counted rejection by reason
    for reason in ("bad_protocol", "bad_type", "truncated", "bad_header", "bad_shape", "bad_lz4", "oversized",
                   "bad_dtype", "bad_value"):
        assert reasons[f"decode:{reason}"] > 0, (reason, reasons)


@pytest.mark.slow
def test_100000_mutated_messages_through_every_decoder_raise_only_counted_rejections():
    reasons = run_decoders(10_000)
    assert reasons["messages"] == 100_000
    print(dict(sorted(reasons.items())))


# ------------------------------------------------------------------------------------------ the edge's sockets


BACKLOG = 3000  # messages the socket fuzz lets the edge fall behind by


def fuzz_edge(tmp_path, messages: int, seed: int) -> None:
    """``messages`` mutants at the real edge's upload and snapshot sockets, from several identities (some not
    vehicle ids); every one is counted and the edge stays up."""
    edge = start_edge(tmp_path, workers=1, deadline_s=1.0, max_message_bytes=1 << 20,
                      limits={"vehicle_max_fps": 10_000.0, "vehicle_burst_frames": 10_000})
    ctx = zmq.Context()
    socks = []
    try:
        for identity in (b"v0", b"v1", b"v2", b"not a vehicle"):  # distinct: a ROUTER hands a taken one over
            for endpoint in (edge.upload, edge.snapshots):
                s = ctx.socket(zmq.DEALER)
                s.setsockopt(zmq.LINGER, 0)
                s.setsockopt(zmq.SNDTIMEO, 10_000)
                s.setsockopt(zmq.IDENTITY, identity)
                s.connect(endpoint)
                socks.append((s, endpoint == edge.upload))
        def counted_now(s) -> int:
            c = s["counters"]
            return (sum(s["messages_rejected"].values()) + s["frames_received"] + c.get("heartbeats", 0)
                    + c.get("control_requests", 0) + c.get("snapshots_served", 0))

        def backlog() -> str:
            s = edge.stats()
            return f"{counted_now(s)} counted, connections {s['counters']}\n{edge.log()[-4000:]}"

        r = random.Random(seed)
        sent = collections.Counter()
        start = time.monotonic()
        for k in range(messages):
            if k % 1000 == 0 and k:
                # At most BACKLOG uncounted: an edge behind a flood stops reading (its receive queue full), and
                # libzmq then times the connection out on its ZMTP heartbeat and drops what it held
                # (zeromq/libzmq#2709), which a loaded machine reached once in four 100,000-message runs.
                wait_until(lambda: counted_now(edge.stats()) >= k - BACKLOG, 60.0, f"the edge within {BACKLOG} "
                           f"of {k} messages", context=backlog)
            frames = CORPUS[r.randrange(len(CORPUS))]
            for _ in range(r.randint(0, 3)):  # 0: a valid message now and then
                frames = mutate(frames, r.randrange(16), r.randrange(1 << 16), r.randrange(1 << 16))
            sock, upload = socks[r.randrange(len(socks))]
            sock.send_multipart(frames or [b""])  # a message has at least one frame
            sent["upload" if upload else "snapshots"] += 1
            if k % 200 == 0:
                for s, _ in socks:
                    while s.poll(0):
                        s.recv_multipart()

        # the edge works through its backlog at its own pace (on a loaded machine, a few thousand a second)
        def all_counted():
            s = edge.stats()
            return s if counted_now(s) >= messages else None

        stats = wait_until(all_counted, 60.0, f"{messages} messages counted", context=backlog)
        c = stats["counters"]
        assert counted_now(stats) == messages, (sent, stats)
        assert "internal_error" not in stats["messages_rejected"], edge.log()
        assert edge.proc.poll() is None
        assert c.get("connections_dropped", 0) == 0  # no frame over ZMQ_MAXMSGSIZE: every message reached the loop
        print(f"{messages} messages in {time.monotonic() - start:.1f} s:", sent, "rejected",
              stats["messages_rejected"],
              "frames received", stats["frames_received"], "applied", stats["frames_applied"], "dropped",
              stats["frames_dropped"], "heartbeats", c.get("heartbeats", 0), "control", c.get("control_requests", 0),
              "snapshots", c.get("snapshots_served", 0))
    finally:
        for s, _ in socks:
            s.close(linger=0)
        ctx.term()
        stop_edge(edge)


def test_10000_mutated_messages_at_the_edges_sockets_are_each_counted(tmp_path):
    fuzz_edge(tmp_path, 10_000, seed=1)


@pytest.mark.slow
def test_100000_mutated_messages_at_the_edges_sockets_are_each_counted(tmp_path):
    fuzz_edge(tmp_path, 100_000, seed=2)
