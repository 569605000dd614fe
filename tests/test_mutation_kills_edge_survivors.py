"""Exact expectations for the hardened edge's state machines (edge_server.frames, edge_server.owner) that the
seeded mutation samples (issue 25, docs/mutation-testing.md) found open: each vehicle's share of the queue and of
the workers, the outcome each drop files, a worker's timeout and its late answer, a refused frame's fields, the
owner's stage and queue times (on a scripted clock), the limits its own stages decode with, the log lines of
implausible and dropped frames, and the map's quiet time after it moved."""

from __future__ import annotations

import logging
import types

import numpy as np

import edge_server.owner as owner_module
import livemap.pipeline as pipeline_module
from edge_server.frames import Answer, FrameQueue, Pending, WorkerOutcome
from edge_server.owner import MapOwner, Reply
from edge_server.stats import Stats
from livemap import wire
from livemap.config import EdgeConfig
from livemap.pipeline import DataPlane, Extraction, Intermediate
from tests.test_edge_replay import upload
from tests.test_hardening_map import EPOCH, NoWorkers, feed, feed_wall, owner, results, y3

# ------------------------------------------------------------------------------------------- the queue


class SlotWorkers:
    """A pool of ``slots`` frames in all (what ``WorkerPool.slots`` tells the queue); records the seqs handed out.
    ``refuse``: every submission fails (a worker that died)."""

    def __init__(self, slots: int, refuse: bool = False):
        self.slots, self.refuse = slots, refuse
        self.seqs: list[int] = []

    def least_loaded(self):
        return "w" if len(self.seqs) < self.slots else None

    def submit(self, worker, seq, received_s, deadline_s, inter) -> bool:
        if self.refuse:
            return False
        self.seqs.append(seq)
        return True


def put(q: FrameQueue, vehicle: str, now: float = 0.0, nbytes: int = 0, y: int = 1) -> Answer | None:
    n = q.received + 1
    return q.receive(vehicle.encode(), vehicle, f"{vehicle}:{n}", n, object(), now, nbytes=nbytes, y=y)


def test_a_vehicle_alone_uses_every_worker_slot_and_with_another_its_share_of_them():
    q, workers = FrameQueue(10, 5.0), SlotWorkers(4)
    put(q, "a"), put(q, "a")
    assert q.dispatch(0.0, workers) == [] and workers.seqs == [1, 2]  # alone: up to all 4 slots
    for vehicle in ("b", "b", "a", "a"):  # seqs 3, 4 (b), 5, 6 (a)
        put(q, vehicle)
    # two vehicles, 4 slots: 2 each; a's two at the workers count (they are not in a lane any more)
    q.dispatch(0.0, workers)
    assert workers.seqs == [1, 2, 3, 4] and q.at_workers == {"a": 2, "b": 2}
    assert [p.seq for p in q.fifo] == [5, 6]


def test_a_lane_at_its_share_waits_and_the_next_lane_is_served_in_the_same_pass():
    q, workers = FrameQueue(10, 5.0), SlotWorkers(2)
    put(q, "a")
    q.dispatch(0.0, workers)
    put(q, "a"), put(q, "b")  # a's lane first in the round robin, and a holds its share (1 of 2 slots) already
    q.dispatch(0.0, workers)
    assert workers.seqs == [1, 3] and [p.seq for p in q.fifo] == [2]


def test_a_deadline_drop_and_a_failed_submission_file_their_outcome_under_their_seq():
    q = FrameQueue(10, 5.0)
    put(q, "a", now=0.0)
    put(q, "b", now=2.0)
    q.dispatch(6.0, SlotWorkers(2, refuse=True))  # a's is 6 s old (deadline 5 s); b's goes to a worker that fails
    answers = q.ready()
    assert [(a.frame.seq, a.reason, a.outcome) for a in answers] == [
        (1, "deadline", WorkerOutcome(1, "deadline")), (2, "worker_failed", WorkerOutcome(2, "worker_failed"))]


def test_a_frame_at_a_worker_past_its_timeout_is_dropped_and_its_late_answer_counted():
    q, workers = FrameQueue(10, 5.0, worker_timeout_s=1.0), SlotWorkers(1)
    put(q, "a", now=0.0)
    q.dispatch(0.0, workers)
    q.dispatch(1.0, workers)  # exactly its timeout: still waiting
    assert q.ready() == [] and q.at_workers == {"a": 1}
    q.dispatch(1.5, workers)
    (answer,) = q.ready()
    assert (answer.frame.seq, answer.reason) == (1, "worker_timeout")
    assert answer.outcome == WorkerOutcome(1, "worker_timeout")
    assert q.at_workers == {} and len(q) == 0
    assert q.finish(1, WorkerOutcome(1, None)) is False  # its worker answers after all: expected, not stray
    assert (q.late_outcomes, q.stray_outcomes) == (1, 0)
    assert q.finish(1, WorkerOutcome(1, None)) is False  # a second answer is stray
    assert (q.late_outcomes, q.stray_outcomes) == (1, 1)


def test_a_vehicles_share_of_the_queues_frames_is_at_least_one_frame():
    q = FrameQueue(4, 5.0, vehicle_share=0.1)  # 0.4 of a frame: one
    assert q.vehicle_frames == 1
    assert put(q, "a") is None
    assert put(q, "a").reason == "vehicle_queue_full"
    assert put(q, "b") is None and q.queued == 2


def test_a_vehicles_share_of_the_queues_bytes_takes_a_first_frame_of_exactly_that_size():
    q = FrameQueue(10, 5.0, max_bytes=100, vehicle_share=0.5)
    assert q.vehicle_bytes == 50
    assert put(q, "a", nbytes=50) is None  # exactly its share
    assert put(q, "a", nbytes=1).reason == "vehicle_queue_full"
    assert put(q, "b", nbytes=49) is None and (q.queued, q.queued_bytes) == (2, 99)


def test_a_refused_frame_keeps_every_field_and_no_arrival_number():
    q = FrameQueue(10, 5.0)
    answer = q.refuse(b"conn", "v3", "v3:7", 41, 2, "stale", 5.0)
    assert answer == Answer(Pending(0, b"conn", "v3", "v3:7", 41, 2, 5.0, None), "stale")
    assert (answer.frame.nbytes, answer.frame.arrived_s, q.next_seq) == (0, None, 1)


# ------------------------------------------------------------------------------------------- the owner


def test_a_refused_upload_counts_as_its_vehicles_drop():
    o = owner()
    o.refuse(b"conn", "v3", "v3:7", 41, 1, "rate_limited", 5.0)
    assert o.stats.as_dict(now_s=5.0)["vehicles"]["v3"]["dropped"] == 1


def test_the_worker_timeout_is_the_configured_one_or_else_the_deadline():
    assert owner(deadline_s=2.0, limits={"worker_timeout_s": 0.5}).queue.worker_timeout_s == 0.5
    assert owner(deadline_s=2.0).queue.worker_timeout_s == 2.0


class Clock:
    """``perf_counter``: 0.25 s more at each call (exact in binary); ``monotonic``: fixed."""

    def __init__(self, monotonic_s: float):
        self.calls, self.monotonic_s = 0, monotonic_s

    def perf_counter(self) -> float:
        self.calls += 1
        return 0.25 * self.calls

    def monotonic(self) -> float:
        return self.monotonic_s


class Metrics:
    def __init__(self):
        self.calls = []

    def applied(self, y, stage_ms, latency_s):
        self.calls.append((y, stage_ms, latency_s))


def test_the_owners_stage_times_on_a_scripted_clock_reach_its_metrics_and_result(monkeypatch):
    clock = Clock(monotonic_s=10.0)
    monkeypatch.setattr(owner_module, "time", types.SimpleNamespace(perf_counter=clock.perf_counter,
                                                                     monotonic=clock.monotonic))
    monkeypatch.setattr(pipeline_module, "time", types.SimpleNamespace(perf_counter=clock.perf_counter))
    o = owner()
    o.metrics = Metrics()
    msg = y3("v0", 1, 0.1, [[10.0, 0.0, 0.0]])
    assert o.upload(b"v0", "v0", msg, 4.0) == []
    out = o.step(4.5, NoWorkers())
    # perf_counter calls: the owner's t0 (0.25), its decode (0.5), the plane's t0 and decode (0.75, 1.0: 250 ms,
    # y = 3 has no stage after it), the owner's end (1.25); the combination's start and end (1.5, 1.75)
    assert o.metrics.calls == [(3, 1000.0, 6.0)]  # stage_ms 1.25 - 0.25 s; latency: monotonic 10 - received 4
    (reply,) = [r for r in out if isinstance(r, Reply)]
    assert reply.record.edge_ms == {"decode": 500.0, "combine": 250.0}  # 250 (owner) + 250 (plane)
    assert reply.record.queue_ms == 500.0  # arrived at 4.0, its turn at 4.5: the owner's stages run after it


def latent_owner() -> MapOwner:
    encoder = type("Encoder", (), {"latent_dim": 2, "extract": lambda self, crops: None})()
    return MapOwner(EdgeConfig(), DataPlane(lambda acq: None, Extraction.vae(encoder)), EPOCH, Stats(EPOCH, now_s=0.0))


def with_features(msg: wire.Upload, features) -> wire.Upload:
    arrays = dict(msg.intermediate.arrays, features=np.asarray(features, np.float32))
    inter = Intermediate(msg.intermediate.header, arrays)
    return wire.decode(wire.encode(wire.Upload(msg.seq, inter, pose_m=(0.0, 0.0, 0.0))))


def test_a_frame_of_the_wrong_latent_size_is_dropped_with_the_owners_stage_times(monkeypatch):
    clock = Clock(monotonic_s=10.0)
    monkeypatch.setattr(owner_module, "time", types.SimpleNamespace(perf_counter=clock.perf_counter,
                                                                     monotonic=clock.monotonic))
    monkeypatch.setattr(pipeline_module, "time", types.SimpleNamespace(perf_counter=clock.perf_counter))
    o = latent_owner()
    o.upload(b"v0", "v0", with_features(y3("v0", 1, 0.1, [[10.0, 0.0, 0.0]]), [[0.1, 0.2, 0.3]]), 1.0)
    (reply,) = o.step(1.25, NoWorkers())
    assert (reply.record.status, reply.record.reason) == ("dropped", "bad_feature_dim")
    assert (reply.record.edge_ms, reply.record.queue_ms) == ({"decode": 500.0}, 250.0)  # no combination


def test_a_worker_frames_queue_time_leaves_out_its_stages_and_is_clamped():
    o, workers = owner(), SlotWorkers(3)
    for index, now in ((1, 0.0), (2, 0.0), (3, 0.0)):
        _, vehicle, frames = upload("v0", index, 1)  # y = 1: worker frames
        assert o.upload(b"v0", vehicle, wire.decode(frames), now) == []
    o.step(0.0, workers)
    assert workers.seqs == [1, 2, 3]
    o.worker_done(1, WorkerOutcome(1, "stage_error", 3.0, edge_ms={"decode": 20.0, "detect": 100.0}))
    o.worker_done(2, WorkerOutcome(2, "stage_error", 3.0, edge_ms={"decode": 400.0, "detect": 400.0}))
    o.worker_done(3, WorkerOutcome(3, "stage_error", 3.0))
    out = o.step(0.5, workers)
    assert [(r.record.frame_id, r.record.edge_ms, r.record.queue_ms) for r in out] == [
        ("v0:1", {"decode": 20.0, "detect": 100.0}, 380.0),  # 500 ms at the edge less 120 at the worker
        ("v0:2", {"decode": 400.0, "detect": 400.0}, 0.0),  # the worker's clock ran ahead: not below 0
        ("v0:3", None, 500.0)]
    o2 = owner()
    _, vehicle, frames = upload("v0", 1, 1)
    o2.upload(b"v0", vehicle, wire.decode(frames), 0.0)
    o2.step(0.0, workers := SlotWorkers(1))
    o2.worker_done(1, WorkerOutcome(1, "stage_error"))
    (reply,) = o2.step(1e4, workers)  # 10,000 s: more than any time a Result may tell
    assert reply.record.queue_ms == wire.MAX_EDGE_MS


def test_a_frames_deadline_counts_from_its_sending():
    o = owner(deadline_s=0.5)
    for index, sent in ((1, 999.7), (2, 999.9)):  # 0.3 s and 0.1 s on the way when they arrive at 1000.0
        msg = y3("v0", index, 0.1 * index, [[5.0, 0.0, 0.0]])
        late = wire.Upload(msg.seq, msg.intermediate, sent_unix_s=sent, pose_m=msg.pose_m)
        assert o.upload(b"v0", "v0", late, 0.0, now_unix=1000.0) == []
    # 0.3 s later: the first was sent 0.6 s ago (over the deadline), the second 0.4 s ago
    assert results(o.step(0.3, NoWorkers())) == [("v0:1", "dropped", "deadline"), ("v0:2", "applied", None)]


def test_the_owners_own_stages_decode_with_the_configured_limits():
    o = owner(limits={"max_decompressed_bytes": 1024})
    out = feed(o, y3("v0", 1, 0.1, [[10.0, 0.0, float(i)] for i in range(40)]))  # 40 rows x 36 bytes
    assert results(out) == [("v0:1", "dropped", "oversized")]
    assert results(feed(o, y3("v0", 2, 0.2, [[10.0, 0.0, 0.0]]))) == [("v0:2", "applied", None)]  # 36 bytes


def test_nonfinite_features_on_the_owners_stages_are_charged_to_the_frames_vehicle():
    o = latent_owner()
    msg = with_features(y3("v0", 1, 0.1, [[10.0, 0.0, 0.0], [0.0, 10.0, 0.0], [0.0, 0.0, 10.0]]),
                        [[0.1, 0.2], [np.nan, 0.0], [np.inf, 1.0]])
    assert results(feed(o, msg)) == [("v0:1", "applied", None)]
    s = o.stats.as_dict(now_s=0.0)
    assert s["objects_rejected"] == {"nonfinite": 2} and s["vehicles"]["v0"]["rejected"] == {"nonfinite": 2}


def test_the_future_window_grows_with_the_time_since_the_map_last_moved():
    o = owner()
    assert results(feed(o, y3("v0", 1, 10.0, [[5.0, 0.0, 0.0]]), now=100.0)) == [("v0:1", "applied", None)]
    # a frame of the same time 4 s later: applied, and the map's time has not moved
    assert results(feed(o, y3("v0", 2, 10.0, [[5.0, 0.0, 0.0]]), now=104.0)) == [("v0:2", "applied", None)]
    # 5 s of the edge's clock after it moved: 10 s (future_window_s) + 5 s past the map's time 10
    assert results(feed(o, y3("v0", 3, 25.5, [[5.0, 0.0, 0.0]]), now=105.0)) == [
        ("v0:3", "dropped", "future_timestamp")]
    assert results(feed(o, y3("v0", 4, 24.5, [[5.0, 0.0, 0.0]]), now=105.0)) == [("v0:4", "applied", None)]


# ------------------------------------------------------------------------------------------- log lines


def edge_lines(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == "livemap.edge"]


def test_a_frame_from_the_future_is_logged_once_as_rejected(caplog):
    caplog.set_level(logging.INFO)
    o = owner()
    feed(o, y3("v0", 1, 10.0, [[5.0, 0.0, 0.0]]))
    feed(o, y3("v1", 2, 1e9, [[5.0, 0.0, 0.0]]))
    assert edge_lines(caplog) == ["frame v1:2 from v1: rejected future_timestamp"]


def test_a_frame_stamped_ahead_of_the_edges_clock_is_logged_once_as_rejected(caplog):
    caplog.set_level(logging.INFO)
    o = owner()
    assert results(feed_wall(o, y3("v0", 1, 2000.0, [[5.0, 0.0, 0.0]]), now_unix=1500.0)) == [
        ("v0:1", "dropped", "frame_time_future")]
    # within the tolerance (1 s) it is applied, and the map's time is the edge's clock, not the frame's stamp
    assert results(feed_wall(o, y3("v0", 2, 1500.5, [[5.0, 0.0, 0.0]]), now_unix=1500.0)) == [
        ("v0:2", "applied", None)]
    assert o.live.time_s == 1500.0
    feed_wall(o, y3("v1", 3, 2000.0, [[5.0, 0.0, 0.0]]), now_unix=1500.0)  # another vehicle: its own line
    assert edge_lines(caplog) == [f"frame {f} from {v}: rejected frame_time_future (t_s 2000.000, edge 1500.000)"
                                  for f, v in (("v0:1", "v0"), ("v1:3", "v1"))]  # one line each, nothing more
    s = o.stats.as_dict(now_s=0.0)
    assert s["frames_dropped"] == {"frame_time_future": 2}
    assert s["vehicles"]["v1"]["rejected"] == {"frame_time_future": 1}


def test_a_dropped_frames_log_line_carries_its_event_fields(caplog):
    caplog.set_level(logging.INFO)
    o = owner(deadline_s=0.5)
    msg = y3("v5", 1, 0.1, [[5.0, 0.0, 0.0]])
    stale = wire.Upload(msg.seq, msg.intermediate, sent_unix_s=1000.0, pose_m=msg.pose_m)
    o.upload(b"v5", "v5", stale, 0.0, now_unix=1001.0)
    (record,) = [r for r in caplog.records if r.name == "livemap.edge"]
    assert record.getMessage() == "frame v5:1 from v5 dropped: stale"
    assert (record.event, record.vehicle_id, record.frame_id, record.reason) == ("frame_dropped", "v5", "v5:1", "stale")


def test_each_vehicles_implausible_frame_is_logged_with_its_rejections(caplog):
    caplog.set_level(logging.INFO)
    o = owner()
    feed(o, y3("v0", 1, 0.1, [[10.0, 0.0, 0.0], [3.4e38, 0.0, 0.0]]))
    feed(o, y3("v1", 2, 0.2, [[3.4e38, 0.0, 0.0]]))  # within the limiter's second: another vehicle, its own line
    assert edge_lines(caplog) == ["frame v0:1 from v0: rejected {'outside_area': 1}",
                                  "frame v1:2 from v1: rejected {'outside_area': 1}"]


def test_each_kind_of_queue_drop_is_logged_under_its_own_key(caplog):
    caplog.set_level(logging.INFO)
    o = owner(queue_size=2, limits={"vehicle_queue_share": 0.5})  # one frame a vehicle
    for vehicle, index in (("v0", 1), ("v0", 2), ("v1", 3), ("v2", 4)):
        o.upload(vehicle.encode(), vehicle, y3(vehicle, index, 0.1 * index, [[5.0, 0.0, 0.0]]), 0.0)
    lines = edge_lines(caplog)
    assert len(lines) == 2
    assert lines[0].endswith("vehicle_queue_full): frame v0:2 dropped")
    assert lines[1].endswith("queue_full): frame v2:4 dropped") and "vehicle" not in lines[1]


def test_one_nonfinite_position_a_worker_reports_is_one_rejection():
    o, workers = owner(), SlotWorkers(1)
    _, vehicle, frames = upload("v5", 1, 1)
    o.upload(b"v5", vehicle, wire.decode(frames), 0.0)
    o.step(0.0, workers)
    o.worker_done(1, WorkerOutcome(1, "stage_error", counters={"data_plane.nonfinite_positions": 1}))
    assert o.stats.as_dict(now_s=0.0)["vehicles"]["v5"]["rejected"] == {"nonfinite": 1}
