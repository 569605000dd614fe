"""The map owner's logic, without sockets (docs/design.md, "Edge server"): valid uploads in, ``Result`` replies
and ``DeltaMessage`` broadcasts out, in arrival order.

``MapOwner`` holds the ``FrameQueue``, the ``LiveMap`` and the owner's own ``DataPlane`` (the stages of frames
no worker needs: ``partition(y).edge_plane_stages`` empty). The daemon decodes and validates messages, calls
``upload`` / ``worker_done`` / ``step`` / ``shutdown`` with the time, and sends what they return: a ``Reply``
(to one vehicle's connection) or a ``wire.DeltaMessage`` (to every vehicle).

On receipt (docs/design.md, "Hardening"): a vehicle over its rate (``limits.vehicle_max_fps``, a token bucket of
``vehicle_burst_frames``) is answered ``rate_limited``; a frame older than the deadline when it arrives (its send
time, ``Upload.sent_unix_s``, against the edge's wall clock) is answered ``stale``; the rest wait in the queue as
they arrived, compressed, with the deadline counted from their sending; a frame stamped ahead of the edge's wall
clock (``plausibility.clock_tolerance_s``) is answered ``frame_time_future``. Before the map: ``Plausibility``,
each rejection counted by reason and vehicle, and each rejected object lowers its vehicle's trust. The map's time
and expiry never run ahead of the edge's wall clock (``LiveMap.apply``'s ``clock_s``).
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np

from edge_server.counters import plane_counters
from edge_server.frames import Answer, FrameQueue, Pending, WorkerOutcome, Workers
from edge_server.plausibility import Plausibility
from edge_server.stats import LogLimiter, Stats
from livemap import wire
from livemap.codec import Limits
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


def upload_limits(config: EdgeConfig) -> Limits:
    """What an upload may decompress to (the owner checks with these; its workers decode what passed)."""
    total = config.limits.max_decompressed_bytes
    return Limits(max_array_bytes=min(Limits.max_array_bytes, total), max_total_bytes=total)


def pose_of(msg: wire.Upload) -> tuple[float, float, float] | None:
    """Where the frame was taken: the upload's pose, or the camera pose it ships (y = 0, 1)."""
    if msg.pose_m is not None:
        return msg.pose_m
    cam = msg.intermediate.arrays.get("cam_to_world")
    return None if cam is None else tuple(float(v) for v in cam[:3, 3])


class MapOwner:
    def __init__(self, config: EdgeConfig, plane: DataPlane, epoch: str, stats: Stats):
        self.config = config
        self.plane = plane
        self.kind, self.latent_dim = plane.extraction.kind, int(plane.extraction.latent_dim)
        self.live = LiveMap(config.map, self.kind, self.latent_dim)
        lim = config.limits
        self.queue = FrameQueue(config.queue_size, config.deadline_s, lim.max_queue_bytes, lim.vehicle_queue_share,
                                lim.worker_timeout_s or config.deadline_s)
        self.limits = upload_limits(config)
        self.plausibility = Plausibility(config.plausibility)
        self.buckets: dict[str, tuple[float, float]] = {}  # vehicle -> (tokens, when) for vehicle_max_fps
        self.epoch = epoch
        self.stats = stats
        self.limiter = LogLimiter(log)
        self.now = 0.0  # the latest ``now`` the daemon gave (monotonic)
        self._time_moved_s: float | None = None  # when the map's time last moved forward (monotonic)
        self._wall_minus_mono_s: float | None = None  # the edge's wall clock less its monotonic one (None: unknown)
        stats.set_owner_counters(plane_counters(plane))
        self.metrics = None  # an EdgeMetrics: the daemon's (the owner's tests need none)

    def result(self, identity: bytes, frame_id: str, upload_seq: int, status: str, reason: str | None,
               edge_ms: dict[str, float] | None = None, queue_ms: float | None = None) -> Reply:
        return Reply(identity, wire.Result(frame_id, upload_seq, status, reason, self.live.version, self.epoch,
                                           edge_ms, queue_ms))

    def take_token(self, vehicle_id: str, now: float) -> bool:
        """One upload's worth of ``vehicle_id``'s rate (False: over it)."""
        lim = self.config.limits
        tokens, then = self.buckets.get(vehicle_id, (float(lim.vehicle_burst_frames), now))
        tokens = min(float(lim.vehicle_burst_frames), tokens + (now - then) * lim.vehicle_max_fps)
        ok = tokens >= 1.0
        self.buckets[vehicle_id] = (tokens - 1.0 if ok else tokens, now)
        return ok

    def refuse(self, identity: bytes, vehicle_id: str, frame_id: str, upload_seq: int, y: int, reason: str,
               now: float) -> list[Outgoing]:
        """An upload answered at once, dropped with ``reason`` (a received frame all the same)."""
        self.stats.seen(vehicle_id, now)
        self.stats.received(vehicle_id)
        return self._publish(self.queue.refuse(identity, vehicle_id, frame_id, upload_seq, y, reason, now))

    def upload(self, identity: bytes, vehicle_id: str, msg: wire.Upload, now: float,
               frames: list[bytes] | None = None, now_unix: float | None = None,
               token_taken: bool = False) -> list[Outgoing]:
        """A valid upload from ``vehicle_id`` (its connection checked): queued, or answered at once. ``frames``: the
        message as it arrived, what the queue holds (None: encoded again, uncompressed, for callers without it)."""
        self.now = now
        self.stats.seen(vehicle_id, now)
        self.stats.received(vehicle_id)
        payload = tuple(frames) if frames is not None else tuple(wire.encode(msg, compress=False))
        # How long it was on the way: the vehicle's send time against the edge's wall clock (a vehicle whose clock
        # runs ahead counts as just sent). Without ``now_unix`` (a replay on a scripted clock): just sent.
        age_s = max(0.0, now_unix - msg.sent_unix_s) if now_unix is not None and msg.sent_unix_s is not None else 0.0
        if now_unix is not None:
            self._wall_minus_mono_s = now_unix - now
        y = msg.intermediate.y
        reason = None
        if not token_taken and not self.take_token(vehicle_id, now):
            reason = "rate_limited"
        elif age_s > self.config.deadline_s:
            reason = "stale"  # it spent its deadline on the way (socket buffers, a stopped edge)
        elif (reason := self.plausibility.received(msg.intermediate.header["t_s"], now_unix)) is not None:
            # stamped ahead of the edge's clock: it would move the map's time forward and expire the others
            self.stats.implausible(vehicle_id, Counter(), reason)
            self.live.observe_trust(vehicle_id, agreed=False)
            self.limiter.warning(f"implausible:{vehicle_id}", "frame %s from %s: rejected %s (t_s %.3f, edge %.3f)",
                                 msg.frame_id, vehicle_id, reason, msg.intermediate.header["t_s"], now_unix)
        if reason is not None:
            return self._publish(self.queue.refuse(identity, vehicle_id, msg.frame_id, msg.seq, y, reason, now))
        answer = self.queue.receive(identity, vehicle_id, msg.frame_id, msg.seq, payload, now,
                                    nbytes=sum(len(f) for f in payload), sent_s=now - age_s, y=y, pose_m=pose_of(msg))
        if answer is None:
            self.stats.set_queue(self.queue.queued)
            return []
        self.limiter.warning(f"drop:{answer.reason}", "queue full (%d frames, %d bytes; %s): frame %s dropped",
                             self.queue.queued, self.queue.queued_bytes, answer.reason, msg.frame_id)
        return self._publish(answer)

    def forget(self, vehicle_id: str) -> None:
        """A vehicle silent for ``limits.stats_forget_s``: its rate state and trust go (it starts afresh)."""
        self.buckets.pop(vehicle_id, None)
        self.live.forget_vehicle(vehicle_id)

    def forget_idle(self, now: float, forget_s: float) -> list[str]:
        """Every vehicle that has not uploaded for ``forget_s`` forgotten, also those ``/stats`` does not track."""
        idle = [vid for vid, (_, then) in self.buckets.items() if now - then > forget_s]
        for vid in idle:
            self.forget(vid)
        return idle

    def worker_done(self, seq: int, outcome: WorkerOutcome) -> None:
        """A worker's outcome (the pool's ``on_done``), checked, into the reorder buffer."""
        p = self.queue.handed_out.get(seq)
        if p is not None and outcome.counters:  # the stages dropped NaN/Inf rows: the frame's vehicle's doing
            self._count_nonfinite(p.vehicle_id, outcome.counters.get("data_plane.nonfinite_positions", 0)
                                  + outcome.counters.get("data_plane.nonfinite_features", 0))
        self.queue.finish(seq, self._checked(outcome))

    def _count_nonfinite(self, vehicle_id: str, rows: int) -> None:
        if rows > 0:
            self.stats.implausible(vehicle_id, Counter(nonfinite=rows), None)
            for _ in range(rows):
                self.live.observe_trust(vehicle_id, agreed=False)

    def step(self, now: float, workers: Workers) -> list[Outgoing]:
        """Serve the queue (deadline drops, hand-offs, the owner's own stages) and publish every frame whose turn
        has come, in arrival order per vehicle."""
        self.now = now
        for p in self.queue.dispatch(now, workers):
            counters = self.plane.counters
            before = counters["nonfinite_positions"] + counters["nonfinite_features"]
            outcome = self._owner_stages(p)
            self._count_nonfinite(p.vehicle_id, counters["nonfinite_positions"] + counters["nonfinite_features"] - before)
            self.queue.finish(p.seq, self._checked(outcome))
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
        frames, p.inter = p.inter, None
        t0 = time.perf_counter()
        try:
            inter = wire.decode(list(frames), self.limits, expect=(wire.Upload,)).intermediate
            decode_ms = (time.perf_counter() - t0) * 1e3
            obs, proposals, version = self.plane.edge_stages(inter)
            edge_ms = {**self.plane.last_edge_ms, "decode": decode_ms + self.plane.last_edge_ms.get("decode", 0.0)}
        except (PipelineError, wire.WireError) as exc:
            return WorkerOutcome(p.seq, exc.reason)
        except Exception:  # noqa: BLE001 -- as in a worker: one frame's failure is its drop, never the edge's end
            self.limiter.log(logging.ERROR, "stage_error", "the owner's stages failed on frame %s", p.frame_id,
                             exc_info=True)
            return WorkerOutcome(p.seq, "stage_error")
        return WorkerOutcome(p.seq, None, (time.perf_counter() - t0) * 1e3, obs, proposals, version,
                             edge_ms=edge_ms)

    def _checked(self, outcome: WorkerOutcome) -> WorkerOutcome:
        """What the map needs that the wire checks cannot know: the latent size this edge's map uses."""
        feats = outcome.obs.features if outcome.reason is None else None
        if self.kind == FEATURE_LATENT and feats is not None and np.shape(feats)[1:] != (self.latent_dim,):
            return WorkerOutcome(outcome.seq, "bad_feature_dim", outcome.stage_ms, edge_ms=outcome.edge_ms)
        return outcome

    def _publish(self, answer: Answer) -> list[Outgoing]:
        p = answer.frame
        reason = answer.reason
        o = answer.outcome
        edge_ms = dict(o.edge_ms) if o is not None and o.edge_ms else None
        combine_t0 = time.perf_counter()
        if reason is None:
            idle_s = 0.0 if self._time_moved_s is None else max(0.0, self.now - self._time_moved_s)
            checked = self.plausibility.check(o.obs, o.proposals, p.pose_m, self.live.time_s, idle_s)
            if checked.rows or checked.frame_reason:
                self.stats.implausible(p.vehicle_id, checked.rows, checked.frame_reason)
                for _ in range(sum(checked.rows.values()) + int(checked.frame_reason is not None)):
                    self.live.observe_trust(p.vehicle_id, agreed=False)
                self.limiter.warning(f"implausible:{p.vehicle_id}", "frame %s from %s: rejected %s", p.frame_id,
                                     p.vehicle_id, checked.frame_reason or dict(checked.rows))
            reason = checked.frame_reason
        if reason is None:
            # Not guarded: the observations are checked, so a failure here is a bug that may have left the map
            # half-changed; the daemon exits and systemd restarts it with a new epoch (vehicles then reload a
            # snapshot) rather than publishing deltas that no longer describe its map.
            before = self.live.time_s
            clock_s = None if self._wall_minus_mono_s is None else self.now + self._wall_minus_mono_s
            delta = self.live.apply(checked.obs, checked.proposals, o.proposals_version, clock_s=clock_s)
            if self.live.time_s > before:
                self._time_moved_s = self.now
            self.stats.count("deltas_published")
            self.stats.applied(p.vehicle_id, self.live.version, len(self.live), self.live.counters, self.live.trust)
            if self.metrics is not None:
                self.metrics.applied(p.y, o.stage_ms, time.monotonic() - p.received_s)
            edge_ms = {**(edge_ms or {}), "combine": (time.perf_counter() - combine_t0) * 1e3}
            return [wire.DeltaMessage(delta, self.latent_dim, self.epoch),
                    self.result(p.identity, p.frame_id, p.upload_seq, "applied", None, edge_ms,
                                self._queue_ms(p, edge_ms))]
        self.stats.dropped(p.vehicle_id, reason)
        if reason not in ("queue_full", "queue_bytes", "vehicle_queue_full", "future_timestamp",
                          "frame_time_future"):  # logged already
            self.limiter.log(logging.WARNING, f"drop:{reason}", "frame %s from %s dropped: %s", p.frame_id,
                             p.vehicle_id, reason, extra=fields(event="frame_dropped", vehicle_id=p.vehicle_id,
                                                                frame_id=p.frame_id, reason=reason))
        return [self.result(p.identity, p.frame_id, p.upload_seq, "dropped", reason, edge_ms,
                            self._queue_ms(p, edge_ms))]

    def _queue_ms(self, p: Pending, edge_ms: dict[str, float] | None) -> float | None:
        """The frame's time at the edge from its arrival to ``now`` (the daemon's clock), less the stages that ran
        in it: a worker's ran before ``now``; the owner's own stages and combination run after it."""
        if p.arrived_s is None:
            return None
        ran_ms = sum(v for k, v in (edge_ms or {}).items() if k != "combine") if p.dispatched_s is not None else 0.0
        return min(max(0.0, (self.now - p.arrived_s) * 1e3 - ran_ms), wire.MAX_EDGE_MS)
