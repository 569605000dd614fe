"""The edge's frames from receipt to their answer, without sockets or a clock of its own (docs/design.md,
"Edge server" and "Hardening"): the bounded queue, arrival sequence numbers, the deadline drop, the hand-off to a
worker or to the map owner's own stages, the per-frame worker timeout, the reorder buffer, and shutdown.

Every received frame ends in exactly one ``Answer``: applied (its observations go to the map) or dropped with a
reason. The queue is one FIFO lane per vehicle, served round robin, so a vehicle that floods the edge waits behind
itself, not in front of the others; one vehicle may hold at most ``vehicle_share`` of the queue's frames and
bytes. Answers come out in arrival order per vehicle (the order the map's correctness needs: a vehicle's views
of an object in time order), whatever order the workers finish in; a frame stuck at a worker holds back only
its own vehicle's later frames, and only until ``worker_timeout_s``, when it is dropped (``worker_timeout``). A
frame refused at receipt gets no arrival number and is answered at once: the map never waits for it.

Methods take ``now`` (monotonic seconds) where time matters and return what the caller publishes; the
caller (``edge_server.owner.MapOwner``) applies observations and sends results.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Protocol

from livemap import wire
from livemap.partition import partition

log = logging.getLogger("livemap.edge.frames")

WorkerOutcome = wire.WorkerResult  # a frame's outcome: processed (``reason`` None, ``obs`` set) or why dropped


@dataclass
class Pending:
    """A received frame, from the queue until it is answered."""

    seq: int  # arrival order (1, 2, ...); 0: never queued (refused at receipt)
    identity: bytes  # the vehicle's connection, where its RESULT goes
    vehicle_id: str
    frame_id: str
    upload_seq: int  # the vehicle's own sequence number, echoed in the RESULT
    y: int
    received_s: float  # monotonic: when the vehicle sent it, on the edge's clock (the deadline counts from here)
    inter: object | None  # the payload (the upload as it arrived); released once handed out
    nbytes: int = 0  # the payload's size, what max_bytes counts
    dispatched_s: float | None = None  # when it went to a worker
    pose_m: tuple[float, float, float] | None = None  # where the frame was taken (plausibility)
    # monotonic: when it arrived (its answer's queue_ms counts from here); timing, not the frame's identity
    arrived_s: float | None = field(default=None, compare=False)


@dataclass(frozen=True)
class Answer:
    """A frame's fate, ready to publish: ``reason`` None: apply ``outcome``'s observations; else dropped."""

    frame: Pending
    reason: str | None
    outcome: WorkerOutcome | None = None


class Workers(Protocol):
    """What the queue needs of a worker pool (``edge_server.workers.WorkerPool``, or a fake in tests)."""

    def least_loaded(self): ...  # a worker with room for one more frame, or None

    def submit(self, worker, seq: int, received_s: float, deadline_s: float, inter) -> bool: ...


class FrameQueue:
    """The per-vehicle lanes, the frames handed out and the reorder buffer. Invariant, at any moment:
    ``received == answered + len(self)``."""

    def __init__(self, queue_size: int, deadline_s: float, max_bytes: int | None = None, vehicle_share: float = 1.0,
                 worker_timeout_s: float = math.inf):
        self.queue_size = queue_size
        self.deadline_s = deadline_s
        self.max_bytes = max_bytes
        self.vehicle_frames = max(1, int(queue_size * vehicle_share))
        self.vehicle_bytes = None if max_bytes is None else max(1, int(max_bytes * vehicle_share))
        self.worker_timeout_s = worker_timeout_s
        self.lanes: dict[str, deque[Pending]] = {}  # vehicle -> its queued frames; dict order: the round robin
        self.lane_bytes: dict[str, int] = {}
        self.queued = 0
        self.queued_bytes = 0
        self.handed_out: dict[int, Pending] = {}  # arrival seq -> frame at a worker or the owner, not answered
        self.finished: dict[int, WorkerOutcome] = {}  # the reorder buffer: outcomes waiting for their turn
        self.unanswered: dict[str, deque[int]] = {}  # vehicle -> its frames' seqs not yet answered, in order
        self._touched: set[str] = set()  # vehicles with an outcome in since the last ready()
        self.at_workers: dict[str, int] = {}  # vehicle -> its frames at workers (not finished)
        self.next_seq = 1  # the next arrival sequence number to hand out
        self.received = 0
        self.answered = 0
        self.stray_outcomes = 0  # outcomes for frames not handed out (a second answer, or after shutdown)
        self.late_outcomes = 0  # outcomes for frames already dropped as worker_timeout
        self._timed_out: set[int] = set()  # frames dropped as worker_timeout whose worker has not answered yet

    def __len__(self) -> int:
        """Frames received and not yet answered."""
        return self.queued + len(self.handed_out)

    @property
    def fifo(self) -> list[Pending]:
        """Every queued frame, in arrival order."""
        return sorted((p for lane in self.lanes.values() for p in lane), key=lambda p: p.seq)

    def refuse(self, identity: bytes, vehicle_id: str, frame_id: str, upload_seq: int, y: int, reason: str,
               now: float) -> Answer:
        """A valid upload answered at once without queueing (``rate_limited``, ``stale``)."""
        self.received += 1
        self.answered += 1
        return Answer(Pending(0, identity, vehicle_id, frame_id, upload_seq, y, now, None), reason)

    def receive(self, identity: bytes, vehicle_id: str, frame_id: str, upload_seq: int, inter, now: float,
                nbytes: int = 0, sent_s: float | None = None, y: int | None = None,
                pose_m: tuple[float, float, float] | None = None) -> Answer | None:
        """A valid upload into its vehicle's lane (None), or its answer at once when there is no room:
        ``queue_full`` (frames), ``queue_bytes`` (bytes) or ``vehicle_queue_full`` (this vehicle's share).
        ``sent_s``: when the vehicle sent it (monotonic, the edge's clock); ``now`` when unknown."""
        self.received += 1
        sent_s = now if sent_s is None else sent_s
        lane = self.lanes.get(vehicle_id, ())
        reason = None
        if self.queued >= self.queue_size:
            reason = "queue_full"
        elif self.max_bytes is not None and self.queued_bytes + nbytes > self.max_bytes:
            reason = "queue_bytes"
        elif len(lane) >= self.vehicle_frames or (self.vehicle_bytes is not None and self.lane_bytes.get(
                vehicle_id, 0) + nbytes > self.vehicle_bytes):
            reason = "vehicle_queue_full"
        y = int(inter.y) if y is None else y
        if reason is not None:
            self.answered += 1
            return Answer(Pending(0, identity, vehicle_id, frame_id, upload_seq, y, sent_s, None, nbytes,
                                  arrived_s=now), reason)
        p = Pending(self.next_seq, identity, vehicle_id, frame_id, upload_seq, y, sent_s, inter, nbytes, pose_m=pose_m,
                    arrived_s=now)
        self.next_seq += 1
        self.lanes.setdefault(vehicle_id, deque()).append(p)
        self.lane_bytes[vehicle_id] = self.lane_bytes.get(vehicle_id, 0) + nbytes
        self.queued += 1
        self.queued_bytes += nbytes
        self.unanswered.setdefault(vehicle_id, deque()).append(p.seq)
        return None

    def dispatch(self, now: float, workers: Workers) -> list[Pending]:
        """Serve the lanes round robin, one frame per lane per pass: a frame older than the deadline is dropped
        (``deadline``) without reaching a worker; one with no stage for a worker (``partition(y).edge_plane_stages``
        empty) is returned for the owner's own stages (the caller runs them and calls ``finish``); the rest go to
        the least-loaded worker while one has room and the vehicle holds less than its share of the workers' ``slots``
        (where ``workers`` says how many: a vehicle alone may use them all; of n vehicles with frames, each its
        n-th); a lane whose head waits for a worker waits whole. Frames at a worker for longer than
        ``worker_timeout_s`` are dropped first (``worker_timeout``)."""
        self._time_out(now)
        owner: list[Pending] = []
        blocked: set[str] = set()
        # A vehicle's share of the workers' slots: no more than its part of them at once (all of them when alone).
        slots = getattr(workers, "slots", None)
        active = set(self.lanes) | {p.vehicle_id for p in self.handed_out.values() if p.dispatched_s is not None}
        share = math.inf if not slots else max(1, -(-slots // max(1, len(active))))
        progress = True
        while progress:
            progress = False
            for vehicle in list(self.lanes):
                if vehicle in blocked:
                    continue
                head = self.lanes[vehicle][0]
                if now - head.received_s > self.deadline_s:
                    self._take(vehicle).inter = None
                    self._finished(head.seq, WorkerOutcome(head.seq, "deadline"))
                elif not partition(head.y).edge_plane_stages:
                    owner.append(self._take(vehicle))
                else:
                    worker = workers.least_loaded() if self.at_workers.get(vehicle, 0) < share else None
                    if worker is None:
                        blocked.add(vehicle)
                        continue
                    self._take(vehicle)
                    head.dispatched_s = now
                    self.at_workers[vehicle] = self.at_workers.get(vehicle, 0) + 1
                    inter, head.inter = head.inter, None
                    if not workers.submit(worker, head.seq, head.received_s, self.deadline_s, inter):
                        self.finish(head.seq, WorkerOutcome(head.seq, "worker_failed"))
                progress = True
        return owner

    def _take(self, vehicle: str) -> Pending:
        """The head of ``vehicle``'s lane, handed out; the lane goes to the back of the round robin."""
        lane = self.lanes.pop(vehicle)
        head = lane.popleft()
        if lane:
            self.lanes[vehicle] = lane
            self.lane_bytes[vehicle] -= head.nbytes
        else:
            del self.lane_bytes[vehicle]
        self.queued -= 1
        self.queued_bytes -= head.nbytes
        self.handed_out[head.seq] = head
        return head

    def _time_out(self, now: float) -> None:
        for seq, p in self.handed_out.items():
            if p.dispatched_s is not None and seq not in self.finished and now - p.dispatched_s > self.worker_timeout_s:
                self._finished(seq, WorkerOutcome(seq, "worker_timeout"))
                self._timed_out.add(seq)

    def _finished(self, seq: int, outcome: WorkerOutcome) -> None:
        self.finished[seq] = outcome
        p = self.handed_out[seq]
        self._touched.add(p.vehicle_id)
        if p.dispatched_s is not None:  # its worker slot counts no more for the vehicle's share
            left = self.at_workers[p.vehicle_id] - 1
            if left:
                self.at_workers[p.vehicle_id] = left
            else:
                del self.at_workers[p.vehicle_id]

    def finish(self, seq: int, outcome: WorkerOutcome) -> bool:
        """A handed-out frame's outcome into the reorder buffer; False (and ignored) for any other frame."""
        if seq in self._timed_out:  # its worker came back (or failed) after the frame was given up on: expected
            self._timed_out.discard(seq)
            self.late_outcomes += 1
            return False
        if seq in self.finished or seq not in self.handed_out:
            self.stray_outcomes += 1
            log.error("outcome for frame %d, which is not waiting for one; ignored (%s)", seq, outcome.reason)
            return False
        self._finished(seq, outcome)
        return True

    def ready(self) -> list[Answer]:
        """The outcomes whose turn has come, in arrival order per vehicle: each frame only after every earlier one
        of its vehicle (sorted by arrival across vehicles)."""
        out = []
        for vehicle in self._touched:
            order = self.unanswered.get(vehicle)
            while order and order[0] in self.finished:
                seq = order.popleft()
                outcome = self.finished.pop(seq)
                out.append(Answer(self.handed_out.pop(seq), outcome.reason, outcome))
            if order is not None and not order:
                del self.unanswered[vehicle]
        self._touched.clear()
        self.answered += len(out)
        out.sort(key=lambda a: a.frame.seq)
        return out

    def shutdown(self) -> list[Answer]:
        """Every frame still here (queued, at a worker, or finished and waiting for an earlier one) answered
        ``shutdown``, in arrival order; outcomes arriving later are stray."""
        frames = sorted([*self.handed_out.values(), *(p for lane in self.lanes.values() for p in lane)],
                        key=lambda p: p.seq)
        self.lanes.clear()
        self.lane_bytes.clear()
        self.queued = self.queued_bytes = 0
        self.handed_out.clear()
        self.finished.clear()
        self.unanswered.clear()
        self._touched.clear()
        self._timed_out.clear()
        self.at_workers.clear()
        self.answered += len(frames)
        return [Answer(p, "shutdown") for p in frames]
