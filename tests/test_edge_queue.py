"""The edge's queue and ordering logic (``edge_server.frames.FrameQueue``) without sockets or a clock: the FIFO,
arrival numbers, the deadline drop at the queue head, the hand-off to workers or to the owner's own stages,
the reorder buffer and shutdown, each with exact expectations."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from edge_server.frames import FrameQueue, WorkerOutcome
from livemap.pipeline import Intermediate


class FakeWorkers:
    """``capacity`` frames at a time in all; records every submission; ``fail`` seqs are refused."""

    def __init__(self, capacity: int, fail: tuple[int, ...] = ()):
        self.capacity = capacity
        self.fail = set(fail)
        self.submitted: list[tuple[int, float, float]] = []  # (seq, received_s, deadline_s)
        self.busy: set[int] = set()

    def least_loaded(self):
        return "w" if len(self.busy) < self.capacity else None

    def submit(self, worker, seq, received_s, deadline_s, inter) -> bool:
        assert worker == "w" and isinstance(inter, Intermediate)
        if seq in self.fail:
            return False
        self.submitted.append((seq, received_s, deadline_s))
        self.busy.add(seq)
        return True

    def done(self, queue: FrameQueue, seq: int, reason: str | None = None) -> None:
        self.busy.discard(seq)
        assert queue.finish(seq, WorkerOutcome(seq, reason))


def inter(y: int) -> Intermediate:
    return Intermediate({"y": y, "frame_id": "f"}, {})


def receive(q: FrameQueue, y: int, now: float, name: str | None = None):
    n = q.received
    return q.receive(b"v0", "v0", name or f"f{n + 1}", n + 1, inter(y), now)


def fates(answers) -> list[tuple[int, str, str | None]]:
    return [(a.frame.seq, a.frame.frame_id, a.reason) for a in answers]


def test_frames_get_arrival_numbers_and_wait_while_every_worker_is_busy():
    q, w = FrameQueue(queue_size=10, deadline_s=1.0), FakeWorkers(capacity=2)
    for k in range(4):
        assert receive(q, 1, 0.0) is None
    assert q.dispatch(0.0, w) == []
    assert w.submitted == [(1, 0.0, 1.0), (2, 0.0, 1.0)]  # each job carries its receipt time and the deadline
    assert [p.seq for p in q.fifo] == [3, 4] and q.queued == 2 and len(q) == 4
    assert all(p.inter is None for p in q.handed_out.values())  # the intermediate went with the job
    w.done(q, 1)
    assert q.dispatch(0.1, w) == [] and [s for s, _, _ in w.submitted] == [1, 2, 3]
    assert fates(q.ready()) == [(1, "f1", None)]
    assert (q.received, q.answered, len(q)) == (4, 1, 3)


def test_a_frame_older_than_the_deadline_at_the_head_is_dropped_without_reaching_a_worker():
    q, w = FrameQueue(queue_size=10, deadline_s=0.5), FakeWorkers(capacity=1)
    for t_s in (0.0, 0.0, 0.25, 0.5, 0.75):
        receive(q, 1, t_s)
    q.dispatch(0.0, w)  # frame 1 to the only worker; 2..5 wait
    w.done(q, 1)
    q.dispatch(1.0, w)  # ages 1.0 and 0.75 > 0.5: dropped; frame 4's age is exactly the deadline: kept
    assert [s for s, _, _ in w.submitted] == [1, 4]
    assert fates(q.ready()) == [(1, "f1", None), (2, "f2", "deadline"), (3, "f3", "deadline")]
    assert [p.seq for p in q.fifo] == [5] and q.fifo[0].inter == inter(1)  # still held: not handed out


def test_an_owner_frame_waits_behind_a_blocked_head_and_is_dropped_by_the_deadline_too():
    q, w = FrameQueue(queue_size=10, deadline_s=0.5), FakeWorkers(capacity=0)
    receive(q, 1, 0.0)
    receive(q, 3, 0.0)
    receive(q, 3, 0.75)
    assert q.dispatch(0.25, w) == []  # strictly first in, first out: the y = 3 frames wait behind frame 1
    w.capacity = 1
    owner = q.dispatch(1.0, w)
    assert [p.seq for p in owner] == [3] and w.submitted == []
    assert fates(q.ready()) == [(1, "f1", "deadline"), (2, "f2", "deadline")]


def test_outcomes_are_answered_in_arrival_order_whatever_order_the_workers_finish_in():
    q, w = FrameQueue(queue_size=10, deadline_s=1.0), FakeWorkers(capacity=3)
    for _ in range(3):
        receive(q, 1, 0.0)
    q.dispatch(0.0, w)
    w.done(q, 3)
    assert q.ready() == []
    w.done(q, 1)
    assert fates(q.ready()) == [(1, "f1", None)]
    w.done(q, 2, "stage_error")
    assert fates(q.ready()) == [(2, "f2", "stage_error"), (3, "f3", None)]
    assert (q.received, q.answered, len(q)) == (3, 3, 0)


def test_frames_without_a_worker_stage_go_to_the_owner_and_still_wait_their_turn():
    q, w = FrameQueue(queue_size=10, deadline_s=1.0), FakeWorkers(capacity=2)
    for y in (1, 3, 1, 4, 0):
        receive(q, y, 0.0)
    owner = q.dispatch(0.0, w)
    assert [p.seq for p in owner] == [2, 4] and [p.inter for p in owner] == [inter(3), inter(4)]
    assert [s for s, _, _ in w.submitted] == [1, 3] and [p.seq for p in q.fifo] == [5]
    for p in owner:  # the owner runs its stages at once, long before the workers answer
        assert q.finish(p.seq, WorkerOutcome(p.seq, None))
    assert q.ready() == []
    w.done(q, 3)
    assert q.ready() == []
    w.done(q, 1)
    assert fates(q.ready()) == [(1, "f1", None), (2, "f2", None), (3, "f3", None), (4, "f4", None)]


def test_a_full_fifo_refuses_at_once_without_an_arrival_number():
    q, w = FrameQueue(queue_size=2, deadline_s=1.0), FakeWorkers(capacity=0)
    assert receive(q, 1, 0.0) is None and receive(q, 1, 0.0) is None
    refused = receive(q, 1, 0.0)
    assert fates([refused]) == [(0, "f3", "queue_full")] and refused.frame.inter is None
    assert (q.received, q.answered, len(q), q.next_seq) == (3, 1, 2, 3)
    w.capacity = 1
    q.dispatch(0.0, w)
    assert receive(q, 1, 0.0) is None and q.fifo[-1].seq == 3  # numbers stay contiguous for the reorder buffer


def test_a_refused_submission_is_answered_worker_failed_in_its_turn():
    q, w = FrameQueue(queue_size=10, deadline_s=1.0), FakeWorkers(capacity=5, fail=(2,))
    for _ in range(3):
        receive(q, 1, 0.0)
    q.dispatch(0.0, w)
    assert [s for s, _, _ in w.submitted] == [1, 3]
    assert q.ready() == []
    w.done(q, 1)
    assert fates(q.ready()) == [(1, "f1", None), (2, "f2", "worker_failed")]


def test_outcomes_for_frames_not_handed_out_are_ignored_and_counted():
    q, w = FrameQueue(queue_size=10, deadline_s=1.0), FakeWorkers(capacity=1)
    receive(q, 1, 0.0)
    receive(q, 1, 0.0)
    q.dispatch(0.0, w)
    assert not q.finish(2, WorkerOutcome(2, None))  # still in the FIFO
    assert not q.finish(9, WorkerOutcome(9, None))  # never received
    assert q.finish(1, WorkerOutcome(1, None))
    assert not q.finish(1, WorkerOutcome(1, "deadline"))  # a second answer
    assert q.stray_outcomes == 3
    assert fates(q.ready()) == [(1, "f1", None)]


def test_shutdown_answers_every_frame_still_here_with_shutdown():
    q, w = FrameQueue(queue_size=10, deadline_s=1.0), FakeWorkers(capacity=2)
    for _ in range(5):
        receive(q, 1, 0.0)
    q.dispatch(0.0, w)  # 1, 2 at the worker; 3, 4, 5 queued
    w.done(q, 1)
    assert fates(q.ready()) == [(1, "f1", None)]
    q.dispatch(0.0, w)  # 3 to the worker
    w.done(q, 3)  # finished, waiting for 2
    assert fates(q.shutdown()) == [(2, "f2", "shutdown"), (3, "f3", "shutdown"), (4, "f4", "shutdown"),
                                   (5, "f5", "shutdown")]
    assert (q.received, q.answered, len(q), q.queued) == (5, 5, 0, 0)
    assert not q.finish(2, WorkerOutcome(2, None)) and q.ready() == [] and q.shutdown() == []


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(["receive1", "receive3", "dispatch", "finish", "free"]),
                          st.integers(0, 1000)), max_size=60),
       st.integers(1, 4), st.integers(0, 3))
def test_every_received_frame_is_answered_exactly_once_and_queued_ones_in_arrival_order(ops, queue_size, capacity):
    q, w = FrameQueue(queue_size=queue_size, deadline_s=0.05), FakeWorkers(capacity=capacity)
    answered, now = [], 0.0
    for op, k in ops:
        now += k / 10_000  # 0..100 ms between events
        if op.startswith("receive"):
            answer = receive(q, int(op[-1]), now, f"f{q.received + 1}")
            answered += [answer] if answer else []
        elif op == "dispatch":
            for p in q.dispatch(now, w):
                assert q.finish(p.seq, WorkerOutcome(p.seq, None))
        elif w.busy:
            seq = sorted(w.busy)[k % len(w.busy)]
            w.busy.discard(seq)
            if op == "finish":
                assert q.finish(seq, WorkerOutcome(seq, None))
            else:  # the worker's frame lost (it crashed): the pool answers worker_failed
                assert q.finish(seq, WorkerOutcome(seq, "worker_failed"))
        answered += q.ready()
        assert q.received == q.answered + len(q) and q.answered == len(answered)
    answered += q.shutdown()
    assert sorted(a.frame.frame_id for a in answered) == sorted(f"f{i + 1}" for i in range(q.received))
    seqs = [a.frame.seq for a in answered if a.frame.seq]
    assert seqs == list(range(1, len(seqs) + 1))
    assert all(a.reason == "queue_full" for a in answered if a.frame.seq == 0)
