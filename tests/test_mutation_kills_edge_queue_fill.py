"""Exact expectations for the edge's queue (edge_server.frames) that the seeded mutation sample of issue 25 found
open after tests/test_mutation_kills_edge_survivors.py: the byte limit's boundary, the arrival time a frame
refused for room keeps (its answer's queue_ms), and the per-vehicle order a fully answered vehicle leaves."""

from __future__ import annotations

from edge_server.frames import FrameQueue, WorkerOutcome
from livemap import wire
from tests.test_hardening_map import owner, y3
from tests.test_mutation_kills_edge_survivors import SlotWorkers, put


def test_the_queue_takes_frames_up_to_exactly_its_byte_limit():
    q = FrameQueue(10, 5.0, max_bytes=100, vehicle_share=0.5)
    assert put(q, "a", nbytes=50) is None and put(q, "b", nbytes=49) is None
    assert put(q, "c", nbytes=1) is None and q.queued_bytes == 100  # exactly max_bytes
    assert put(q, "d", nbytes=1).reason == "queue_bytes"


def test_a_frame_refused_for_room_keeps_its_arrival_time_and_its_answer_tells_its_queue_time():
    q = FrameQueue(1, 5.0)
    put(q, "a", now=1.0)
    answer = put(q, "b", now=2.5)
    assert (answer.reason, answer.frame.arrived_s, answer.frame.received_s) == ("queue_full", 2.5, 2.5)
    o = owner(queue_size=1)
    o.upload(b"v0", "v0", y3("v0", 1, 0.1, [[5.0, 0.0, 0.0]]), 3.0)
    (reply,) = o.upload(b"v1", "v1", y3("v1", 2, 0.2, [[5.0, 0.0, 0.0]]), 3.0)
    assert (reply.record.reason, reply.record.queue_ms) == ("queue_full", 0.0)
    assert isinstance(reply.record, wire.Result)


def test_a_vehicle_whose_frames_are_all_answered_leaves_no_order_behind():
    q, workers = FrameQueue(10, 5.0), SlotWorkers(2)
    put(q, "a"), put(q, "a")
    q.dispatch(0.0, workers)
    q.finish(2, WorkerOutcome(2, None))
    assert q.ready() == [] and list(q.unanswered["a"]) == [1, 2]  # 2 waits for 1
    q.finish(1, WorkerOutcome(1, None))
    assert [a.frame.seq for a in q.ready()] == [1, 2] and q.unanswered == {}
