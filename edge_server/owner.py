"""The map owner's logic, without sockets (docs/design.md, "Edge server"): valid uploads in, ``Result`` replies
and ``DeltaMessage`` broadcasts out, in arrival order.

``MapOwner`` holds the ``FrameQueue``, the ``LiveMap`` and the owner's own ``DataPlane`` (the stages of frames
no worker needs: ``partition(y).edge_plane_stages`` empty). The daemon decodes and validates messages, calls
``upload`` / ``worker_done`` / ``step`` / ``shutdown`` with the time, and sends what they return: a ``Reply``
(to one vehicle's connection) or a ``wire.DeltaMessage`` (to every vehicle).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from edge_server.counters import plane_counters
from edge_server.frames import Answer, FrameQueue, Pending, WorkerOutcome, Workers
from edge_server.stats import LogLimiter, Stats
from livemap import wire
from livemap.config import EdgeConfig
from livemap.logs import fields
from livemap.map import FEATURE_LATENT, LiveMap
from livemap.pipeline import DataPlane, PipelineError

log = logging.getLogger("livemap.edge")


@dataclass(frozen=True)
class Reply:
    """A record for one vehicle, on the connection ``identity`` names."""

    identity: bytes
    record: wire.Result


Outgoing = Reply | wire.DeltaMessage


class MapOwner:
    def __init__(self, config: EdgeConfig, plane: DataPlane, epoch: str, stats: Stats):
        self.plane = plane
        self.kind, self.latent_dim = plane.extraction.kind, int(plane.extraction.latent_dim)
        self.live = LiveMap(config.map, self.kind, self.latent_dim)
        self.queue = FrameQueue(config.queue_size, config.deadline_s)
        self.epoch = epoch
        self.stats = stats
        self.limiter = LogLimiter(log)
        stats.set_owner_counters(plane_counters(plane))
        self.metrics = None  # an EdgeMetrics: the daemon's (the owner's tests need none)

    def result(self, identity: bytes, frame_id: str, upload_seq: int, status: str, reason: str | None) -> Reply:
        return Reply(identity, wire.Result(frame_id, upload_seq, status, reason, self.live.version, self.epoch))

    def upload(self, identity: bytes, vehicle_id: str, msg: wire.Upload, now: float) -> list[Outgoing]:
        """A valid upload from ``vehicle_id`` (its connection checked): queued, or answered at once."""
        self.stats.seen(vehicle_id, now)
        self.stats.received(vehicle_id)
        answer = self.queue.receive(identity, vehicle_id, msg.frame_id, msg.seq, msg.intermediate, now)
        if answer is None:
            self.stats.set_queue(self.queue.queued)
            return []
        self.limiter.warning("drop:queue_full", "queue full (%d): frame %s dropped", self.queue.queued, msg.frame_id)
        return self._publish(answer)

    def worker_done(self, seq: int, outcome: WorkerOutcome) -> None:
        """A worker's outcome (the pool's ``on_done``), checked, into the reorder buffer."""
        self.queue.finish(seq, self._checked(outcome))

    def step(self, now: float, workers: Workers) -> list[Outgoing]:
        """Serve the queue (deadline drops, hand-offs, the owner's own stages) and publish every frame whose turn
        has come, in arrival order."""
        for p in self.queue.dispatch(now, workers):
            self.queue.finish(p.seq, self._checked(self._owner_stages(p)))
        self.stats.set_queue(self.queue.queued)
        out: list[Outgoing] = []
        for answer in self.queue.ready():
            out += self._publish(answer)
        if out:
            self.stats.set_owner_counters(plane_counters(self.plane))
        return out

    def shutdown(self) -> list[Outgoing]:
        """Every frame still here answered ``shutdown``."""
        answers = self.queue.shutdown()
        if answers:
            log.info("%d frame(s) still queued or in progress at shutdown", len(answers))
        self.stats.set_queue(0)
        return [out for answer in answers for out in self._publish(answer)]

    def _owner_stages(self, p: Pending) -> WorkerOutcome:
        inter, p.inter = p.inter, None
        t0 = time.perf_counter()
        try:
            obs, proposals, version = self.plane.edge_stages(inter)
        except PipelineError as exc:
            return WorkerOutcome(p.seq, exc.reason)
        except Exception:  # noqa: BLE001 -- as in a worker: one frame's failure is its drop, never the edge's end
            self.limiter.log(logging.ERROR, "stage_error", "the owner's stages failed on frame %s", p.frame_id,
                             exc_info=True)
            return WorkerOutcome(p.seq, "stage_error")
        return WorkerOutcome(p.seq, None, (time.perf_counter() - t0) * 1e3, obs, proposals, version)

    def _checked(self, outcome: WorkerOutcome) -> WorkerOutcome:
        """What the map needs that the wire checks cannot know: the latent size this edge's map uses."""
        feats = outcome.obs.features if outcome.reason is None else None
        if self.kind == FEATURE_LATENT and feats is not None and np.shape(feats)[1:] != (self.latent_dim,):
            return WorkerOutcome(outcome.seq, "bad_feature_dim", outcome.stage_ms)
        return outcome

    def _publish(self, answer: Answer) -> list[Outgoing]:
        p = answer.frame
        if answer.reason is None:
            # Not guarded: the observations are checked, so a failure here is a bug that may have left the map
            # half-changed; the daemon exits and systemd restarts it with a new epoch (vehicles then reload a
            # snapshot) rather than publishing deltas that no longer describe its map.
            o = answer.outcome
            delta = self.live.apply(o.obs, o.proposals, o.proposals_version)
            self.stats.count("deltas_published")
            self.stats.applied(p.vehicle_id, self.live.version, len(self.live), self.live.counters)
            if self.metrics is not None:
                self.metrics.applied(p.y, o.stage_ms, time.monotonic() - p.received_s)
            return [wire.DeltaMessage(delta, self.latent_dim, self.epoch),
                    self.result(p.identity, p.frame_id, p.upload_seq, "applied", None)]
        self.stats.dropped(p.vehicle_id, answer.reason)
        if answer.reason != "queue_full":  # logged where it happens, with the queue's length
            self.limiter.log(logging.WARNING, f"drop:{answer.reason}", "frame %s from %s dropped: %s", p.frame_id,
                             p.vehicle_id, answer.reason, extra=fields(event="frame_dropped", vehicle_id=p.vehicle_id,
                                                                       frame_id=p.frame_id, reason=answer.reason))
        return [self.result(p.identity, p.frame_id, p.upload_seq, "dropped", answer.reason)]
