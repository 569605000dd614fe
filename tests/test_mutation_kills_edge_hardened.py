"""Exact expectations for the hardened edge state machines (edge_server.owner, edge_server.frames) that their
mutation run (issue 25, docs/mutation-testing.md) found open: an upload refused at receipt (the daemon's rate
limit before decoding), and the NaN/Inf rows a worker's counters report, charged to the frame's vehicle."""

from __future__ import annotations

import pytest

from edge_server.frames import WorkerOutcome
from edge_server.owner import Reply
from livemap import wire
from tests.test_edge_replay import upload
from tests.test_hardening_map import EPOCH, owner


class OneWorker:
    """Takes every frame; records the seqs handed to it."""

    def __init__(self):
        self.seqs: list[int] = []

    def least_loaded(self):
        return "w"

    def submit(self, worker, seq, received_s, deadline_s, inter) -> bool:
        self.seqs.append(seq)
        return True


def test_an_upload_refused_at_receipt_is_answered_counted_and_charged_to_its_vehicle():
    o = owner()
    out = o.refuse(b"conn-3", "v3", "v3:7", 41, 1, "rate_limited", 5.0)
    assert out == [Reply(b"conn-3", wire.Result("v3:7", 41, "dropped", "rate_limited", 0, EPOCH))]
    assert (o.queue.received, o.queue.answered) == (1, 1)
    o.refuse(b"conn-3", "v3", "v3:8", 42, 1, "rate_limited", 5.5)
    assert (o.queue.received, o.queue.answered, o.queue.queued) == (2, 2, 0)  # never queued
    s = o.stats.as_dict(now_s=6.0)
    assert (s["frames_received"], s["frames_dropped"]) == (2, {"rate_limited": 2})
    v = s["vehicles"]["v3"]
    assert (v["frames"], v["last_seen_s_ago"]) == (2, 0.5)


def test_nonfinite_rows_a_worker_reports_are_charged_to_the_frames_vehicle():
    o, workers = owner(), OneWorker()
    _, vehicle, frames = upload("v5", 1, 1)
    assert o.upload(b"v5", vehicle, wire.decode(frames), 0.0) == []
    assert o.step(0.0, workers) == [] and workers.seqs == [1]
    o.worker_done(1, WorkerOutcome(1, "stage_error", counters={"data_plane.nonfinite_positions": 2,
                                                               "data_plane.nonfinite_features": 1}))
    (reply,) = o.step(0.1, workers)
    assert (reply.record.frame_id, reply.record.status, reply.record.reason) == ("v5:1", "dropped", "stage_error")
    s = o.stats.as_dict(now_s=0.1)
    assert s["objects_rejected"] == {"nonfinite": 3} and s["vehicles"]["v5"]["rejected"] == {"nonfinite": 3}
    assert o.live.trust["v5"] == pytest.approx(0.95 ** 3)  # one disagreement per row (trust_rate 0.05)


def test_a_worker_outcome_without_counters_or_for_an_unknown_frame_charges_nobody():
    o, workers = owner(), OneWorker()
    _, vehicle, frames = upload("v5", 1, 1)
    o.upload(b"v5", vehicle, wire.decode(frames), 0.0)
    o.step(0.0, workers)
    o.worker_done(9, WorkerOutcome(9, "stage_error", counters={"data_plane.nonfinite_positions": 4}))  # stray
    o.worker_done(1, WorkerOutcome(1, "stage_error", counters={"data_plane.nonfinite_features": 2}))
    assert o.stats.as_dict(now_s=0.0)["vehicles"]["v5"]["rejected"] == {"nonfinite": 2}


class Workers:
    """``capacity`` frames at a time; records the seqs handed out."""

    def __init__(self, capacity: int):
        self.capacity, self.seqs = capacity, []

    def least_loaded(self):
        return "w" if len(self.seqs) < self.capacity else None

    def submit(self, worker, seq, received_s, deadline_s, inter) -> bool:
        self.seqs.append(seq)
        return True


def test_the_queue_counts_each_uploads_wire_bytes_until_it_is_handed_out():
    o, workers = owner(), Workers(capacity=1)
    sizes = []
    for index in (1, 2, 3):  # three frames of one vehicle
        _, vehicle, frames = upload("v5", index, 1)
        sizes.append(sum(len(f) for f in frames))
        assert o.upload(b"v5", vehicle, wire.decode(frames), 0.0, frames=frames) == []
    assert (o.queue.queued, o.queue.queued_bytes, o.queue.lane_bytes) == (3, sum(sizes), {"v5": sum(sizes)})
    o.step(0.0, workers)  # the first to the worker
    assert workers.seqs == [1]
    assert (o.queue.queued, o.queue.queued_bytes, o.queue.lane_bytes) == (2, sizes[1] + sizes[2],
                                                                          {"v5": sizes[1] + sizes[2]})


def test_a_vehicles_tokens_refill_at_its_rate_from_the_last_upload():
    o = owner(limits={"vehicle_max_fps": 4.0, "vehicle_burst_frames": 2})
    assert [o.take_token("v", 100.0) for _ in range(3)] == [True, True, False]  # the burst, then nothing
    assert [o.take_token("v", 100.25) for _ in range(2)] == [True, False]  # 0.25 s x 4/s: one more
    assert o.take_token("v", 101.0) and o.take_token("v", 101.0) and not o.take_token("v", 101.0)  # full: 2


def test_an_upload_exactly_its_deadline_old_is_queued_and_one_older_is_stale():
    o = owner(deadline_s=0.5)
    _, vehicle, frames = upload("v5", 1, 1)
    msg = wire.decode(frames)
    fresh = wire.Upload(msg.seq, msg.intermediate, sent_unix_s=1000.0, pose_m=msg.pose_m)
    assert o.upload(b"conn", vehicle, fresh, 0.0, now_unix=1000.5) == []  # 0.5 s on the way: not over
    late = wire.Upload(msg.seq, msg.intermediate, sent_unix_s=1000.0, pose_m=msg.pose_m)
    assert o.upload(b"conn", vehicle, late, 0.0, now_unix=1000.5001) == [
        Reply(b"conn", wire.Result("v5:1", 1, "dropped", "stale", 0, EPOCH))]


def test_the_pose_of_an_upload_without_one_is_its_cameras_position():
    from edge_server.owner import pose_of

    _, _, frames = upload("v5", 1, 1)
    msg = wire.decode(frames)
    cam = msg.intermediate.arrays["cam_to_world"]
    bare = wire.Upload(msg.seq, msg.intermediate)
    assert pose_of(bare) == tuple(float(v) for v in cam[:3, 3])
    assert pose_of(wire.Upload(msg.seq, msg.intermediate, pose_m=(1.0, 2.0, 3.0))) == (1.0, 2.0, 3.0)
