"""Replay tests: recorded ``(arrival time, message)`` sequences fed into the vehicle's logic (``VehicleCore``),
and the records and messages it produces compared with the expected ones.

The first sequence is built here from real records (through the wire encoder and decoder): control answers, a
delta buffered while the first snapshot is awaited, a gap, a snapshot covering a frame whose delta was missed,
a drop, an edge restart (a new epoch), a frame in flight unanswered until the link times out, a late result.
The second is recorded from a run of the real daemon loop (``VehicleAgent``, in this process) against the fake
edge of ``test_vehicle_agent``, then replayed into a fresh core: the same records and the same messages,
which holds only if the logic reads no clock and no state but what it is given. Last, a realtime replay of the
small trace through the real daemon loop with a decoder slower than the frame period decodes no frame it skips
(the exact frames a replay takes for a given clock: ``test_vehicle_pacing.py``)."""

from __future__ import annotations

import collections
import json
import time

import numpy as np
import pytest

from livemap import wire
from livemap.config import VehicleConfig
from livemap.control import ChannelQuality, Decision, EdgeChooser, Hardware, VehicleReport
from livemap.map import Delta, LocalMapReplica, ObjectState, Snapshot
from livemap.pipeline import Intermediate, data_plane_from_config
from livemap.sources import TraceSource
from livemap.trace import Frame, FrameRef
from vehicle_agent import daemon
from vehicle_agent.core import SNAPSHOTS, UPLOAD, Notify, Send, VehicleCore
from vehicle_agent.link import DOWN, SYNCING, UP

T0_NS = 1_000_000_000_000  # the core's start on the monotonic clock
MS = 1_000_000


def via_wire(record):
    """A record as the vehicle receives it: encoded and decoded by the production wire code."""
    return wire.decode(wire.encode(record))


def obj(obj_id: int, x: float) -> ObjectState:
    return ObjectState(obj_id, 2, (x, 1.0, 0.0), (1.0, 0.0, 0.0), 0.8, 0.0, 0.5, ("cav_1",), 3)


def delta(version: int, epoch: str, frames: tuple[str, ...] = (), *changed: ObjectState) -> wire.DeltaMessage:
    return via_wire(wire.DeltaMessage(Delta(version, 0.1 * version, frames, changed, ()), 0, epoch))


def snapshot(version: int, epoch: str, seq: int, *objects: ObjectState) -> wire.SnapshotMessage:
    return via_wire(wire.SnapshotMessage(Snapshot(version, 0.1 * version, objects, {}), 0, epoch, seq))


class Replay:
    """Drives a core as the daemon's loop does, at given times; collects what it sends and writes."""

    def __init__(self, **config):
        self.config = VehicleConfig(vehicle_id="cav_0", source={"type": "trace", "path": "unused"}, heartbeat_s=0.1,
                                    edge_timeout_s=0.5, max_in_flight=2, control={"interval_s": 0.3}, **config)
        self.records: list[dict] = []
        self.sent: list = []  # records sent, and systemd notifications
        self.core = VehicleCore(self.config, LocalMapReplica(), T0_NS, self.records.append,
                                hardware=Hardware("cpu", 2))

    def publish(self, actions: list, now_ns: int) -> None:
        for action in actions:
            if isinstance(action, Notify):
                self.sent.append(action.state)
            else:
                self.sent.append(action.record)
                self.core.sent(action, True, now_ns)

    def message(self, t_ms: float, record) -> None:
        now = T0_NS + int(t_ms * MS)
        self.publish(self.core.on_message(record, now, now), now)

    def tick(self, t_ms: float) -> None:
        now = T0_NS + int(t_ms * MS)
        self.publish(self.core.tick(now), now)

    def frame(self, t_ms: float, k: int, local_ms: float = 4.0) -> str | None:
        """Frame k as the daemon's ``_process`` takes it (with room in flight): upload at the decided y, or
        every stage here for ``local_ms``. Returns the local reason (None: uploaded)."""
        now = T0_NS + int(t_ms * MS)
        core = self.core
        reason = core.local_reason()
        x = core.begin_frame(0.2 * k, np.eye(4))
        if reason is None:
            assert core.has_room()
            inter = Intermediate({"frame_id": f"cav_0:{k}", "vehicle_id": "cav_0", "index": k, "t_s": 0.2 * k,
                                  "y": core.control.y, "stage_ms": {"detect_ms": 1.0}}, {})
            upload = core.upload(inter)
            self.sent.append(("upload", upload.seq, upload.frame_id, inter.y))
            core.sent(Send(UPLOAD, upload, "upload"), True, now + MS)
            core.uploaded(upload, k, 0.2 * k, 500, now, now + MS)
        else:
            core.ledger.local(f"cav_0:{k}", k, 0.2 * k, 3, {"detect_ms": 1.0}, now, now + int(local_ms * MS),
                              reason, x)
        return reason


def rec(k: int, y: int, mode: str, status: str, reason=None, latency_ms=None, size=500) -> dict:
    x = 0 if reason == "not_scheduled" else 1  # the decision in force: only x = 0 keeps a frame off an edge that is up
    return {"vehicle_id": "cav_0", "frame_id": f"cav_0:{k}", "index": k, "t_s": 0.2 * k, "x": x, "y": y, "mode": mode,
            "status": status, "reason": reason, "stage_ms": {"detect_ms": 1.0}, "bytes": size if mode == "edge" else 0,
            "latency_ms": latency_ms}


def report(frames: int, in_flight: int = 0, latency=None, y_last=None, pose: bool = False) -> VehicleReport:
    return VehicleReport("cav_0", 50.0, (0.0, 0.0) if pose else None, 0.0 if pose else None,
                         (0.2 * (frames - 1)) if pose else None, Hardware("cpu", 2), ChannelQuality(), frames,
                         in_flight, latency, y_last)


def test_replay_of_a_recorded_sequence_gives_the_expected_records_and_messages():
    r = Replay()
    core = r.core
    r.tick(0)  # a heartbeat and a control request at once
    assert r.sent == [wire.Heartbeat(1, "cav_0"), wire.ControlRequest(1, report(0))]
    r.message(5, via_wire(wire.Heartbeat(1, epoch="e1", version=2)))  # the edge answers: syncing
    assert core.link.state == SYNCING
    assert r.sent[2:] == ["STATUS=edge heard: resynchronising", wire.SnapshotRequest("cav_0", 1)]
    r.message(6, via_wire(wire.ControlResponse(1, Decision(1, 4), "e1")))
    assert (core.control.x, core.control.y) == (1, 4)
    r.message(8, delta(3, "e1", ("cav_1:0",), obj(1, 3.0)))  # buffered: the snapshot is awaited
    assert r.frame(10, 0) == "syncing"
    r.message(12, snapshot(2, "e1", 1, obj(1, 2.0)))  # loaded, then the buffered delta 3 on top
    assert core.link.state == UP and core.replica.version == 3
    assert core.replica.states[1].position_m == (3.0, 1.0, 0.0)
    assert r.sent[-1] == "STATUS=edge up (epoch e1); y=4"
    assert r.frame(20, 1) is None and r.frame(30, 2) is None and not core.has_room()
    r.message(40, via_wire(wire.Result("cav_0:1", 1, "applied", None, 4, "e1")))  # the delta is still on its way
    r.message(45, delta(4, "e1", ("cav_0:1",), obj(2, 9.0)))  # latency 45 - 20 ms
    r.message(48, via_wire(wire.Result("cav_0:2", 2, "applied", None, 5, "e1")))
    r.message(50, delta(6, "e1", ("cav_1:1",)))  # 5, naming cav_0:2, was missed: a gap
    assert r.sent[-1] == wire.SnapshotRequest("cav_0", 2)
    r.message(60, snapshot(6, "e1", 2, obj(1, 3.0), obj(2, 9.5)))  # covers frame 2: latency 60 - 30 ms
    assert r.frame(70, 3) is None
    r.message(75, via_wire(wire.Result("cav_0:3", 3, "dropped", "deadline", 6, "e1")))
    r.tick(100)  # the next heartbeat, and a control request (the edge was heard at 5 ms: ask at once)
    assert r.sent[-2:] == [wire.Heartbeat(2, "cav_0"), wire.ControlRequest(2, report(4, 0, 30.0, 4, pose=True))]
    r.message(110, via_wire(wire.Heartbeat(2, epoch="e2", version=0)))  # the edge restarted
    assert r.sent[-1] == wire.SnapshotRequest("cav_0", 3) and core.sync.pending and core.link.state == UP
    assert r.frame(120, 4) is None  # uploading carries on while resynchronising; this one is never answered
    r.message(130, delta(1, "e2", ("cav_1:9",), obj(7, 70.0)))
    r.message(140, snapshot(0, "e2", 3))
    assert (core.sync.epoch, core.replica.version, sorted(core.replica.states)) == ("e2", 1, [7])
    r.tick(620)  # heard at 140 ms (480 ms ago); frame 4 in flight since 121 ms (499 ms): still up
    assert core.link.state == UP
    assert r.sent[-2:] == [wire.Heartbeat(3, "cav_0"), wire.ControlRequest(3, report(5, 1, 30.0, 4, pose=True))]
    r.tick(622)  # frame 4 unanswered for 501 ms: down, the frame lost
    assert core.link.state == DOWN and r.sent[-1] == "STATUS=edge down: processing locally"
    assert r.frame(630, 5) == "edge_down"
    r.message(640, via_wire(wire.Result("cav_0:4", 4, "applied", None, 2, "e2")))  # too late: lost already
    assert core.link.state == SYNCING and r.sent[-1] == wire.SnapshotRequest("cav_0", 4)

    assert r.records == [rec(0, 3, "local", "local", "syncing", 4.0), rec(1, 4, "edge", "applied", None, 25.0),
                         rec(2, 4, "edge", "applied", None, 30.0), rec(3, 4, "edge", "dropped", "deadline"),
                         rec(4, 4, "edge", "lost", "edge_down"), rec(5, 3, "local", "local", "edge_down", 4.0)]
    uploads = [s for s in r.sent if isinstance(s, tuple)]
    assert uploads == [("upload", k, f"cav_0:{k}", 4) for k in range(1, 5)]
    c = core.counters
    assert {k: c[k] for k in ("frames", "applied", "dropped", "lost", "local", "uploaded_bytes", "deltas",
                              "deltas_applied", "deltas_buffered", "gaps", "epoch_changes", "snapshot_requests",
                              "snapshots_loaded", "heartbeats_sent", "control_requests", "control_responses",
                              "results_late", "edge_up", "edge_down")} == {
        "frames": 6, "applied": 2, "dropped": 1, "lost": 1, "local": 2, "uploaded_bytes": 2000, "deltas": 4,
        "deltas_applied": 3, "deltas_buffered": 3, "gaps": 1, "epoch_changes": 1, "snapshot_requests": 4,
        "snapshots_loaded": 3, "heartbeats_sent": 3, "control_requests": 3, "control_responses": 1,
        "results_late": 1, "edge_up": 1, "edge_down": 1}


def test_sends_that_fail_are_retried_sooner_and_counted():
    core = Replay(partition=3).core
    t = lambda ms: T0_NS + ms * MS  # noqa: E731
    heartbeat = lambda seq: Send(UPLOAD, wire.Heartbeat(seq, "cav_0"), "heartbeat")  # noqa: E731
    request = lambda seq: Send(SNAPSHOTS, wire.SnapshotRequest("cav_0", seq), "snapshot_request")  # noqa: E731
    assert core.tick(t(0)) == [heartbeat(1)]  # a fixed partition asks nobody
    core.sent(heartbeat(1), False, t(0))  # no connection: again after RETRY_S (50 ms), not heartbeat_s
    assert core.tick(t(49)) == []
    assert core.tick(t(51)) == [heartbeat(2)]
    core.sent(heartbeat(2), True, t(51))
    answer = core.on_message(via_wire(wire.Heartbeat(2, epoch="e1", version=0)), t(60), t(60))
    assert answer == [Notify("STATUS=edge heard: resynchronising"), request(1)]
    core.sent(request(1), False, t(60))
    assert core.tick(t(109)) == []
    assert core.tick(t(111)) == [request(2)]
    core.sent(request(2), True, t(111))  # sent: repeated only after edge_timeout_s
    assert core.tick(t(150)) == [] and core.tick(t(152)) == [heartbeat(3)]
    assert core.sync.next_request_s == pytest.approx((T0_NS + 611 * MS) / 1e9)
    c = core.counters
    assert (c["send_failed"], c["send_failed_heartbeat"], c["send_failed_snapshot_request"], c["heartbeats_sent"],
            c["snapshot_requests"]) == (2, 1, 1, 1, 1)


# --------------------------------------------------------------- a recording of the real daemon, replayed


class RecordingCore(VehicleCore):
    """The daemon's core, recording every call the loop makes into it (and into its ledger) with the result."""

    made: list = []

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.init = (args, kwargs)
        self.calls: list[tuple[str, str, tuple, object]] = []
        RecordingCore.made.append(self)
        for owner, target, names in (("core", self, ("on_message", "tick", "sent", "local_reason", "has_room",
                                                      "begin_frame", "upload", "uploaded")),
                                     ("ledger", self.ledger, ("local", "skipped", "abandon"))):
            for name in names:
                setattr(target, name, self._recorder(owner, name, getattr(target, name)))

    def _recorder(self, owner, name, method):
        def call(*args):
            result = method(*args)
            self.calls.append((owner, name, args, result))
            return result
        return call


def test_a_recording_of_the_daemon_replays_to_the_same_records(small_trace, tmp_path, monkeypatch):
    from test_vehicle_agent import FakeEdge

    monkeypatch.setattr(daemon, "VehicleCore", RecordingCore)
    RecordingCore.made.clear()
    with FakeEdge(small_trace, y=4, gap_after=3, drop=(6,)) as edge:
        config = VehicleConfig(vehicle_id="cav_0", source={"type": "trace", "path": str(small_trace)}, replay="fast",
                               heartbeat_s=0.1, edge_timeout_s=0.5, max_in_flight=2, records=tmp_path / "records.jsonl",
                               endpoints=edge.endpoints(), control={"interval_s": 0.05})
        agent = daemon.VehicleAgent(config, daemon.open_source(config, "<test>"),
                                    data_plane_from_config(config.data_plane))
        assert agent.run() == 0
    written = [json.loads(line) for line in (tmp_path / "records.jsonl").read_text().splitlines()]
    assert sorted(r["index"] for r in written) == list(range(8))
    assert {(r["index"], r["status"], r["reason"]) for r in written if r["status"] != "applied"} <= \
        {(6, "dropped", "deadline")} | {(i, "local", "syncing") for i in range(8)}
    assert any(r["mode"] == "edge" and r["y"] == 4 for r in written)
    (recorded,) = RecordingCore.made
    kinds = collections.Counter(type(args[0]).__name__ for owner, name, args, _ in recorded.calls
                                if name == "on_message")
    assert kinds["DeltaMessage"] >= 5 and kinds["Result"] >= 5 and kinds["SnapshotMessage"] >= 2, kinds

    # The replay: a fresh core (a fresh replica), the same calls with the same arguments and times.
    config_, _, now_ns, _, _, hardware, _ = recorded.init[0]
    replayed: list[dict] = []
    core = VehicleCore(config_, LocalMapReplica(config_.map), now_ns, replayed.append, EdgeChooser(), hardware,
                       ChannelQuality)
    for owner, name, args, result in recorded.calls:
        again = getattr(core if owner == "core" else core.ledger, name)(*args)
        if name == "upload":  # a record around the frame's intermediate: compare what identifies it
            assert (again.seq, again.frame_id) == (result.seq, result.frame_id)
        else:
            assert again == result, (name, args)
    assert replayed == written
    assert core.replica.version == recorded.replica.version
    assert {i: s.position_m for i, s in core.replica.states.items()} == \
        {i: s.position_m for i, s in recorded.replica.states.items()}
    assert {k: v for k, v in core.counters.items() if v} == \
        {k: v for k, v in recorded.counters.items() if v and k != "deltas_dropped" and not k.startswith("rejected")}


# ------------------------------------------------------------------- a realtime replay, a slow decoder


class SlowDecoding:
    """A trace source whose frames take ``decode_s`` to decode; the indices decoded are kept in ``decoded``."""

    live = False

    def __init__(self, trace: TraceSource, decode_s: float):
        self.trace, self.decode_s = trace, decode_s
        self.vehicle_id = trace.vehicle_id
        self.decoded: list[int] = []

    def open(self) -> None:
        pass

    def close(self) -> None:
        pass

    def __iter__(self):
        raise AssertionError("the daemon takes refs(), not decoded frames")

    def refs(self):
        for ref in self.trace.refs():
            yield FrameRef(ref.vehicle_id, ref.index, ref.t_s, ref.cam_to_world, self._slow(ref))

    def _slow(self, ref: FrameRef):
        def load() -> Frame:
            self.decoded.append(ref.index)
            time.sleep(self.decode_s)  # the decoder's cost: this is what it stands for
            return ref.load()
        return load


def test_a_realtime_replay_with_a_slow_decoder_decodes_no_skipped_frame(small_trace, tmp_path):
    """The small trace's cav_0: 8 frames at 5 fps (0.2 s apart) with decoding at 0.3 s a frame, so at least
    every other frame is late. What the replay takes depends on the machine's load; that it decodes exactly the
    frames it takes, records every other one ``skipped``/``late`` and counts them, does not."""
    from test_vehicle_agent import FakeEdge

    with FakeEdge(small_trace) as edge:
        config = VehicleConfig(vehicle_id="cav_0", source={"type": "trace", "path": str(small_trace)},
                               replay="realtime", heartbeat_s=0.1, edge_timeout_s=2.0, max_in_flight=2,
                               records=tmp_path / "records.jsonl", endpoints=edge.endpoints())
        source = SlowDecoding(TraceSource(small_trace, "cav_0"), 0.3)
        agent = daemon.VehicleAgent(config, source, data_plane_from_config(config.data_plane))
        assert agent.run() == 0
    records = [json.loads(line) for line in (tmp_path / "records.jsonl").read_text().splitlines()]
    assert sorted(r["index"] for r in records) == list(range(8))
    skipped = sorted(r["index"] for r in records if r["status"] == "skipped")
    taken = sorted(r["index"] for r in records if r["status"] != "skipped")
    assert {r["reason"] for r in records if r["status"] == "skipped"} <= {"late"}
    assert source.decoded == taken  # in order, once each, and no skipped frame among them
    assert 0 in taken and 7 in taken  # the first is due at once, the last is never skipped
    # Each frame taken but the last is taken before the next one's due time (at most 1.4 s, frame 7's), and
    # decodes take 0.3 s one after another: at most 5 such frames (starting at 0, 0.3, ..., 1.2), 6 in all.
    assert len(skipped) >= 2
    assert (agent.counters["skipped"], agent.counters["skipped_late"]) == (len(skipped), len(skipped))
    assert f"skipped {len(skipped)})" in agent.summary() and f"skipped_late={len(skipped)}" in agent.summary()
