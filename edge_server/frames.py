"""The edge's frames from receipt to their answer, without sockets or a clock of its own (docs/design.md,
"Edge server"): the bounded FIFO, arrival sequence numbers, the deadline drop at the queue head, the hand-off
to a worker or to the map owner's own stages, the reorder buffer, and shutdown.

Every received frame ends in exactly one ``Answer``: applied (its observations go to the map) or dropped
with a reason. Answers come out strictly in arrival order, whatever order the workers finish in, so the map
applies frames in the order the edge received them. A frame refused because the FIFO is full gets no
arrival number and is answered at once: the map never waits for it.

Methods take ``now`` (monotonic seconds) where time matters and return what the caller publishes; the
caller (``edge_server.owner.MapOwner``) applies observations and sends results.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass
from typing import Protocol

from livemap import wire
from livemap.partition import partition
from livemap.pipeline import Intermediate

log = logging.getLogger("livemap.edge.frames")

WorkerOutcome = wire.WorkerResult  # a frame's outcome: processed (``reason`` None, ``obs`` set) or why dropped


@dataclass
class Pending:
    """A received frame, from the FIFO until it is answered."""

    seq: int  # arrival order (1, 2, ...); 0: never queued (refused with queue_full)
    identity: bytes  # the vehicle's connection, where its RESULT goes
    vehicle_id: str
    frame_id: str
    upload_seq: int  # the vehicle's own sequence number, echoed in the RESULT
    y: int
    received_s: float  # monotonic, at receipt
    inter: Intermediate | None  # released once handed to a worker or to the owner's stages


@dataclass(frozen=True)
class Answer:
    """A frame's fate, ready to publish: ``reason`` None: apply ``outcome``'s observations; else dropped."""

    frame: Pending
    reason: str | None
    outcome: WorkerOutcome | None = None


class Workers(Protocol):
    """What the queue needs of a worker pool (``edge_server.workers.WorkerPool``, or a fake in tests)."""

    def least_loaded(self): ...  # a worker with room for one more frame, or None

    def submit(self, worker, seq: int, received_s: float, deadline_s: float, inter: Intermediate) -> bool: ...


class FrameQueue:
    """The FIFO, the frames handed out and the reorder buffer. Invariant, at any moment:
    ``received == answered + len(self)``."""

    def __init__(self, queue_size: int, deadline_s: float):
        self.queue_size = queue_size
        self.deadline_s = deadline_s
        self.fifo: deque[Pending] = deque()
        self.handed_out: dict[int, Pending] = {}  # arrival seq -> frame at a worker or the owner, not answered
        self.finished: dict[int, WorkerOutcome] = {}  # the reorder buffer: outcomes waiting for their turn
        self.next_seq = 1  # the next arrival sequence number to hand out
        self.next_answer = 1  # the next arrival sequence number to answer
        self.received = 0
        self.answered = 0
        self.stray_outcomes = 0  # outcomes for frames not handed out (a second answer, or after shutdown)

    def __len__(self) -> int:
        """Frames received and not yet answered."""
        return len(self.fifo) + len(self.handed_out)

    @property
    def queued(self) -> int:
        return len(self.fifo)

    def receive(self, identity: bytes, vehicle_id: str, frame_id: str, upload_seq: int, inter: Intermediate,
                now: float) -> Answer | None:
        """A valid upload into the FIFO (None), or its answer at once when the FIFO is full."""
        self.received += 1
        if len(self.fifo) >= self.queue_size:
            self.answered += 1
            return Answer(Pending(0, identity, vehicle_id, frame_id, upload_seq, inter.y, now, None), "queue_full")
        self.fifo.append(Pending(self.next_seq, identity, vehicle_id, frame_id, upload_seq, inter.y, now, inter))
        self.next_seq += 1
        return None

    def dispatch(self, now: float, workers: Workers) -> list[Pending]:
        """Serve the FIFO from its head: a frame older than the deadline is dropped (``deadline``) without
        reaching a worker; one with no stage for a worker (``partition(y).edge_plane_stages`` empty) is
        returned for the owner's own stages (the caller runs them and calls ``finish``); the rest go to the
        least-loaded worker while one has room. A frame waits in the FIFO while every worker is busy."""
        owner: list[Pending] = []
        while self.fifo:
            head = self.fifo[0]
            if now - head.received_s > self.deadline_s:
                self._hand_out().inter = None
                self.finished[head.seq] = WorkerOutcome(head.seq, "deadline")
                continue
            if not partition(head.y).edge_plane_stages:
                owner.append(self._hand_out())
                continue
            worker = workers.least_loaded()
            if worker is None:
                break
            self._hand_out()
            inter, head.inter = head.inter, None
            if not workers.submit(worker, head.seq, head.received_s, self.deadline_s, inter):
                self.finish(head.seq, WorkerOutcome(head.seq, "worker_failed"))
        return owner

    def _hand_out(self) -> Pending:
        head = self.fifo.popleft()
        self.handed_out[head.seq] = head
        return head

    def finish(self, seq: int, outcome: WorkerOutcome) -> bool:
        """A handed-out frame's outcome into the reorder buffer; False (and ignored) for any other frame."""
        if seq in self.finished or seq not in self.handed_out:
            self.stray_outcomes += 1
            log.error("outcome for frame %d, which is not waiting for one; ignored (%s)", seq, outcome.reason)
            return False
        self.finished[seq] = outcome
        return True

    def ready(self) -> list[Answer]:
        """The outcomes whose turn has come, in arrival order: each frame only after every earlier one."""
        out = []
        while self.next_answer in self.finished:
            seq = self.next_answer
            self.next_answer += 1
            outcome = self.finished.pop(seq)
            out.append(Answer(self.handed_out.pop(seq), outcome.reason, outcome))
        self.answered += len(out)
        return out

    def shutdown(self) -> list[Answer]:
        """Every frame still here (queued, at a worker, or finished and waiting for an earlier one) answered
        ``shutdown``, in arrival order; outcomes arriving later are stray."""
        frames = sorted([*self.handed_out.values(), *self.fifo], key=lambda p: p.seq)
        self.fifo.clear()
        self.handed_out.clear()
        self.finished.clear()
        self.next_answer = self.next_seq
        self.answered += len(frames)
        return [Answer(p, "shutdown") for p in frames]
