"""The vehicle daemon ``livemap-vehicle``: frame source -> stages up to y -> ship -> local map replica.

    livemap-vehicle --config vehicle.yaml [--set key=value ...] [--print-config]

One loop (``VehicleAgent.run``): the rate keeper releases a frame; the daemon takes whatever has arrived
(results, deltas, snapshots, control answers, heartbeats), decides where the frame goes, runs the vehicle's
stages up to ``y`` and uploads the intermediate, or runs every stage itself into a local map. Every wait
(pacing, room in flight, shutdown) receives while it waits. A small thread owns the SUB socket only to
stamp each delta with its arrival time, so a frame being processed does not inflate the measured latency.

Edge state::

    DOWN --(any answer on the upload connection)--> SYNCING --(snapshot loaded)--> UP
    SYNCING/UP --(nothing heard for edge_timeout_s, or a frame in flight unanswered that long)--> DOWN

The daemon starts DOWN and waits up to ``edge_timeout_s`` for the edge to come UP before its first frame.
Frames go to the edge only when it is UP and schedules this vehicle (x = 1); otherwise every stage runs
here. When the edge goes down, frames in flight are recorded as ``lost``. A gap in the deltas or a new edge
epoch asks for a snapshot while uploading carries on; deltas arriving meanwhile are buffered and those
newer than the snapshot applied after it. Frames carry this vehicle's id (a trace vehicle replayed under
another ``vehicle_id`` is renamed): the edge accepts uploads only for the vehicle a connection belongs to.

Latency (DESIGN.md, "The map"): from ``time.monotonic_ns()`` when the vehicle starts processing a frame
until the delta naming the frame arrives, on this vehicle's clock (or until the snapshot that covers it,
when its delta was missed). A local frame's latency runs until the local map includes it.

Records (``records``, JSON lines appended, one per frame, written when its fate is known)::

    vehicle_id, frame_id, index, t_s, y, mode ("edge" | "local" | null), status, reason, stage_ms, bytes,
    latency_ms

``status``: ``applied`` / ``dropped`` (the edge's RESULT; ``reason`` says why it dropped the frame),
``lost`` (the edge went down, or the daemon stopped, before the RESULT: ``reason`` edge_down, shutdown,
no_result), ``local`` (every stage ran here; ``reason`` edge_down, syncing, not_scheduled or send_failed),
``skipped`` (never processed: realtime replay was a whole frame late, ``reason`` late, or the daemon stopped
while the frame waited for room, ``reason`` shutdown). A local frame's ``y`` is 3: its vehicle stages ran
to y=3, then the edge stages and combination ran here too.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import itertools
import json
import logging
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np
import sdnotify
import zmq

from livemap import wire
from livemap.config import ConfigError, VehicleConfig, dump_config, load_config
from livemap.control import Decision, VehicleReport, build_chooser
from livemap.geometry import camera_ground_pose
from livemap.map import LiveMap, LocalMapReplica
from livemap.partition import LOCAL_PARTITION
from livemap.pipeline import DataPlane, Intermediate, data_plane_from_config
from vehicle_agent.platform import probe_channel, probe_hardware
from livemap.sources import FrameSource, open_frame_source
from livemap.trace import Frame, TraceError

PROG = "livemap-vehicle"
log = logging.getLogger("livemap.vehicle")

DEFAULT_Y = 3  # until the edge's control plane answers
RETRY_S = 0.05  # a heartbeat, control or snapshot request that found no connection is retried this soon
POLL_MAX_S = 0.05  # longest one poll waits: timers and signals are looked at at least this often
SHUTDOWN_WAIT_S = 1.0  # SIGTERM/SIGINT: in-flight results are waited for at most this long
RECONNECT_IVL_MS, RECONNECT_IVL_MAX_MS = 100, 2000  # zmq's reconnect backoff, doubling up to the cap
RECV_BATCH = 256  # messages taken from one socket per poll, so no socket starves the others
MAX_BUFFERED_DELTAS = 10_000  # deltas held while a snapshot is awaited (older ones fall out: another gap)
DOWN, SYNCING, UP = "down", "syncing", "up"

# Every counter the daemon keeps, in one place (the summary line prints the non-zero ones).
COUNTERS = (
    "frames", "mode_edge", "mode_local", "applied", "dropped", "lost", "local", "skipped",  # per frame
    "uploaded_bytes", "send_failed", "results_late", "delta_missing",
    "deltas", "deltas_applied", "deltas_buffered", "deltas_dropped", "gaps", "epoch_changes",
    "snapshot_requests", "snapshots_loaded", "snapshots_unrequested",
    "heartbeats_sent", "control_requests", "control_responses", "control_stale",
    "edge_down", "edge_up", "rejected",
)


class SetupError(RuntimeError):
    """The daemon cannot start (source, models, endpoints); the message names the key."""


@dataclass
class FrameRecord:
    """One frame the daemon took, until its record is written."""

    frame_id: str
    index: int
    t_s: float
    y: int | None = None
    mode: str | None = None
    start_ns: int = 0
    seq: int = -1
    stage_ms: dict = field(default_factory=dict)
    bytes: int = 0
    sent_ns: int = 0
    result: str | None = None  # the edge's RESULT status, once it came
    result_ns: int = 0
    result_version: int | None = None
    result_epoch: object = None
    latency_ms: float | None = None

    def to_json(self, vehicle_id: str, status: str, reason: str | None) -> dict:
        return {"vehicle_id": vehicle_id, "frame_id": self.frame_id, "index": self.index, "t_s": self.t_s,
                "y": self.y, "mode": self.mode, "status": status, "reason": reason,
                "stage_ms": {k: round(float(v), 3) for k, v in self.stage_ms.items()}, "bytes": self.bytes,
                "latency_ms": None if self.latency_ms is None else round(self.latency_ms, 3)}


def _ms_since(start_ns: int, now_ns: int | None = None) -> float:
    return ((time.monotonic_ns() if now_ns is None else now_ns) - start_ns) / 1e6


class DeltaReceiver(threading.Thread):
    """Owns the SUB socket and stamps each delta with ``time.monotonic_ns()`` the moment it arrives (the end
    of the paper's L), then hands it to the loop over inproc: a frame being processed does not delay the
    stamp. ``dropped`` counts deltas the loop had no room for (the replica then sees a gap)."""

    def __init__(self, ctx: zmq.Context, sub: zmq.Socket):
        super().__init__(name="deltas", daemon=True)
        self.sub = sub
        self.address = f"inproc://livemap-deltas-{id(self)}"
        self.loop_end = ctx.socket(zmq.PAIR)  # used by the loop's thread only
        self.loop_end.setsockopt(zmq.LINGER, 0)
        self.loop_end.bind(self.address)
        self.own_end = ctx.socket(zmq.PAIR)
        self.own_end.setsockopt(zmq.LINGER, 0)
        self.own_end.setsockopt(zmq.SNDHWM, MAX_BUFFERED_DELTAS)
        self.own_end.connect(self.address)
        self.stop_event = threading.Event()
        self.dropped = 0

    def run(self) -> None:
        poller = zmq.Poller()
        poller.register(self.sub, zmq.POLLIN)
        try:
            while not self.stop_event.is_set():
                if not poller.poll(int(POLL_MAX_S * 1000)):
                    continue
                for _ in range(RECV_BATCH):
                    try:
                        frames = self.sub.recv_multipart(zmq.NOBLOCK, copy=False)
                    except zmq.Again:
                        break
                    stamp = time.monotonic_ns().to_bytes(8, "little")
                    try:
                        self.own_end.send_multipart([stamp, *frames], zmq.NOBLOCK, copy=False)
                    except zmq.Again:
                        self.dropped += 1
        finally:
            self.sub.close(linger=0)
            self.own_end.close(linger=0)

    def close(self) -> None:
        self.stop_event.set()
        if self.is_alive():
            self.join(timeout=5 * POLL_MAX_S + 1.0)
        else:  # never started: its sockets are still open
            self.sub.close(linger=0)
            self.own_end.close(linger=0)
        self.loop_end.close(linger=0)


class VehicleAgent:
    """The daemon's state and its one loop. ``run()`` returns the exit status."""

    def __init__(self, config: VehicleConfig, source: FrameSource, plane: DataPlane, live_source: bool = False):
        self.config = config
        self.source = source
        self.plane = plane
        self.realtime = config.replay == "realtime" and not live_source  # a camera paces itself
        kind, dim = plane.extraction.kind, plane.extraction.latent_dim
        self.replica = LocalMapReplica(config.map, kind, dim)
        self.replica_epoch = None
        self.replica_loaded_ns = 0  # when the replica's current snapshot arrived
        self.edge_version_heard: int | None = None  # the edge's map version in the last heartbeat, if ahead
        self.local_map = LiveMap(config.map, kind, dim)  # the vehicle's own map while the edge is down
        self.counters = collections.Counter({name: 0 for name in COUNTERS})
        self.latencies_ms: dict[str, list[float]] = {"edge": [], "local": []}
        self.pending: dict[str, FrameRecord] = {}  # uploaded frames whose record is not written yet
        self.buffered: collections.deque = collections.deque(maxlen=MAX_BUFFERED_DELTAS)  # (epoch, delta)
        self.state = DOWN
        self.sync_pending = False
        self.x, self.y = 1, (config.partition if config.partition is not None else DEFAULT_Y)
        self.chooser = build_chooser(config.control.chooser)
        self.hardware = probe_hardware(config.control.gpu_model, config.control.gpu_max_mhz)
        self.pose: tuple[float, np.ndarray] | None = None  # the last frame's (t_s, cam_to_world)
        self.y_last: int | None = None
        self.control_seq_applied = -1
        self.seq = itertools.count(1)
        self.heartbeat_seq = itertools.count(1)
        self.control_seq = itertools.count(1)
        self.snapshot_seq = itertools.count(1)
        self.stopping: str | None = None
        self.latency_ms_last: float | None = None
        now = time.monotonic()
        self.last_heard = -math.inf
        self.next_heartbeat = self.next_control = self.next_snapshot_request = now
        self.notifier = sdnotify.SystemdNotifier()
        if self.notifier.socket is not None:  # a busy systemd must not stall the loop: a ping is dropped instead
            self.notifier.socket.setblocking(False)
        watchdog_usec, watchdog_pid = os.environ.get("WATCHDOG_USEC", ""), os.environ.get("WATCHDOG_PID", "")
        ours = not watchdog_pid or watchdog_pid == str(os.getpid())
        self.watchdog_s = int(watchdog_usec) / 2e6 if ours and watchdog_usec.isdigit() and int(watchdog_usec) else None
        self.next_watchdog = now
        self.records = None
        if config.records is not None:
            try:
                config.records.parent.mkdir(parents=True, exist_ok=True)
                self.records = open(config.records, "a", encoding="utf-8")  # noqa: SIM115 (closed in close())
            except OSError as exc:
                raise SetupError(f"records: cannot write {config.records} ({exc})") from None
        self.ctx = zmq.Context()
        endpoints = config.endpoints
        identity = config.vehicle_id.encode()
        self.upload = self._socket(zmq.DEALER, endpoints.upload, "endpoints.upload", identity)
        self.receiver = DeltaReceiver(self.ctx, self._socket(zmq.SUB, endpoints.deltas, "endpoints.deltas"))
        self.deltas = self.receiver.loop_end
        self.snapshots = self._socket(zmq.DEALER, endpoints.snapshots, "endpoints.snapshots", identity)
        self.handlers: dict[zmq.Socket, dict[type, Callable[[object, int], None]]] = {
            self.upload: {wire.Result: self._on_result, wire.Heartbeat: self._on_heartbeat,
                          wire.ControlResponse: self._on_control},
            self.deltas: {wire.DeltaMessage: self._on_delta},
            self.snapshots: {wire.SnapshotMessage: self._on_snapshot},
        }
        self.poller = zmq.Poller()
        for sock in self.handlers:
            self.poller.register(sock, zmq.POLLIN)

    def _socket(self, kind: int, endpoint: str, key: str, identity: bytes | None = None) -> zmq.Socket:
        sock = self.ctx.socket(kind)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.MAXMSGSIZE, wire.MAX_MESSAGE_BYTES)
        sock.setsockopt(zmq.RECONNECT_IVL, RECONNECT_IVL_MS)
        sock.setsockopt(zmq.RECONNECT_IVL_MAX, RECONNECT_IVL_MAX_MS)
        if kind == zmq.DEALER:
            sock.setsockopt(zmq.IMMEDIATE, 1)  # nothing queues for an edge we are not connected to
            sock.setsockopt(zmq.IDENTITY, identity)
        if kind == zmq.SUB:
            sock.setsockopt(zmq.SUBSCRIBE, b"")
        try:
            sock.connect(endpoint)
        except zmq.ZMQError as exc:
            sock.close(linger=0)
            self.close()
            raise SetupError(f"{key}: cannot connect to {endpoint!r} ({exc})") from None
        return sock

    # -- the loop --------------------------------------------------------------------------------------

    def run(self) -> int:
        self.receiver.start()
        self._notify("READY=1")
        self._notify(f"STATUS=waiting for the edge at {self.config.endpoints.upload}")
        reason = "error"  # an exception part-way: outstanding frames are lost to it
        try:
            self._wait_for_edge()
            frames = (self._ours(f) for f in itertools.islice(self.source, self.config.max_frames))
            for frame in self._paced(frames):
                self._process(frame)
            if self.stopping:
                log.info("%s: stopping; waiting up to %g s for %d frames in flight", self.stopping,
                         SHUTDOWN_WAIT_S, self._in_flight())
            self._drain(self.config.edge_timeout_s)
            reason = "no_result"
        finally:
            self._notify("STOPPING=1")
            self._abandon("shutdown" if self.stopping else reason)
            self.close()
            print(self.summary(), file=sys.stderr, flush=True)
        return 0

    def _ours(self, frame: Frame) -> Frame:
        """A frame under this vehicle's id (a trace's vehicle replayed as another): the edge takes uploads only
        for the vehicle its connection belongs to."""
        if frame.vehicle_id == self.config.vehicle_id:
            return frame
        return dataclasses.replace(frame, vehicle_id=self.config.vehicle_id)

    def stop(self, why: str) -> None:
        """From a signal handler: only a flag; the loop stops reading frames at its next look."""
        self.stopping = self.stopping or why

    def _paced(self, frames: Iterable[Frame]) -> Iterator[Frame]:
        """The rate keeper: in realtime replay frame k is due at t0 + (t_k - t_first) on time.monotonic.
        When the next frame is already due, this one is skipped (recorded), so the replay never drifts
        behind its recording nor bursts to catch up."""
        frames = iter(frames)
        upcoming = next(frames, None)
        t0 = None
        while upcoming is not None and not self.stopping:
            frame, upcoming = upcoming, next(frames, None)
            if self.realtime:
                if t0 is None:
                    start = self.config.replay_start_unix_s
                    # A shared wall-clock start lets vehicles on one machine replay one trace in step (the
                    # trace's t_s is world time); otherwise the replay starts with the first frame.
                    t0 = time.monotonic() - frame.t_s if start is None else time.monotonic() + (start - time.time())
                self._pump_until(t0 + frame.t_s)
                if self.stopping:
                    return
                if upcoming is not None and time.monotonic() >= t0 + upcoming.t_s:
                    self._finish(FrameRecord(frame.frame_id, frame.index, float(frame.t_s)), "skipped", "late")
                    continue
            yield frame

    def _process(self, frame: Frame) -> None:
        """One frame: take what arrived, decide where it goes, run the stages, upload or finish locally."""
        self._pump(0)
        reason = self._local_reason()
        if reason is None and not self._wait_for_room():
            if self.stopping:
                self._finish(FrameRecord(frame.frame_id, frame.index, float(frame.t_s)), "skipped", "shutdown")
                return
            reason = self._local_reason() or "edge_down"
        start_ns = time.monotonic_ns()
        self.counters["frames"] += 1
        self.pose = (float(frame.t_s), np.asarray(frame.cam_to_world, np.float64))
        inter = None
        if reason is None:
            y = self.y
            inter = self.plane.vehicle_stages(frame, y, self.replica)
            seq = next(self.seq)
            message = wire.encode(wire.Upload(seq, inter))
            if self._send(self.upload, message, "upload"):
                size = sum(len(part) for part in message)
                self.counters["uploaded_bytes"] += size
                self.pending[frame.frame_id] = FrameRecord(
                    frame.frame_id, frame.index, float(frame.t_s), y, "edge", start_ns, seq,
                    dict(inter.header.get("stage_ms", {})), size, time.monotonic_ns())
                return
            reason = "send_failed"
        self._run_local(frame, start_ns, reason, inter)

    def _local_reason(self) -> str | None:
        if self.state == DOWN:
            return "edge_down"
        if self.state == SYNCING:
            return "syncing"
        if self.x == 0:
            return "not_scheduled"
        return None

    def _run_local(self, frame: Frame, start_ns: int, reason: str, inter: Intermediate | None) -> None:
        """Every stage on the vehicle: its stages (to y=3), the edge's, and combination into the local map."""
        if inter is None or inter.y == 0:  # y=0 shipped raw images: nothing detected yet
            inter = self.plane.vehicle_stages(frame, LOCAL_PARTITION, self.replica)
        t0 = time.perf_counter()
        obs, _, _ = self.plane.edge_stages(inter)
        t1 = time.perf_counter()
        self.local_map.apply(obs)
        t2 = time.perf_counter()
        stage_ms = {**inter.header.get("stage_ms", {}), "edge_stages_ms": (t1 - t0) * 1e3,
                    "combine_ms": (t2 - t1) * 1e3}
        record = FrameRecord(frame.frame_id, frame.index, float(frame.t_s), inter.y, "local", start_ns,
                             stage_ms=stage_ms)
        record.latency_ms = _ms_since(start_ns)
        self._finish(record, "local", reason)

    def _wait_for_room(self) -> bool:
        """Receive until fewer than max_in_flight frames are outstanding. False if the edge went down
        meanwhile (a frame unanswered for edge_timeout_s takes it down) or the daemon is stopping."""
        while self._in_flight() >= self.config.max_in_flight:
            if self.state != UP or self.stopping:
                return False
            self._pump(POLL_MAX_S)
        return self.state == UP and not self.stopping

    def _wait_for_edge(self) -> None:
        deadline = time.monotonic() + self.config.edge_timeout_s
        while self.state != UP and not self.stopping and time.monotonic() < deadline:
            self._pump(min(POLL_MAX_S, max(deadline - time.monotonic(), 0.0)))
        if self.state != UP:
            log.warning("edge at %s not up within %g s: processing locally until it answers",
                        self.config.endpoints.upload, self.config.edge_timeout_s)

    def _drain(self, wait_s: float) -> None:
        """Wait (receiving) for the outstanding results and deltas; SIGTERM cuts the wait to 1 s."""
        start = time.monotonic()
        while self.pending and self.state != DOWN:
            limit = min(wait_s, SHUTDOWN_WAIT_S) if self.stopping else wait_s
            remaining = start + limit - time.monotonic()
            if remaining <= 0:
                return
            self._pump(min(POLL_MAX_S, remaining))

    def _pump_until(self, deadline: float) -> None:
        while not self.stopping:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return
            self._pump(min(POLL_MAX_S, remaining))

    # -- receiving ------------------------------------------------------------------------------------

    def _pump(self, timeout_s: float) -> None:
        """Take every message that has arrived (waiting up to ``timeout_s`` for one), then run the timers."""
        events = dict(self.poller.poll(math.ceil(max(timeout_s, 0.0) * 1000)))
        for sock, handlers in self.handlers.items():
            if sock in events:
                self._receive(sock, handlers)
        self._timers()

    def _receive(self, sock: zmq.Socket, handlers: dict[type, Callable[[object, int], None]]) -> None:
        for _ in range(RECV_BATCH):
            try:
                frames = sock.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                return
            arrival_ns = time.monotonic_ns()
            if sock is self.deltas:  # stamped by the receiver thread when it arrived
                arrival_ns, frames = int.from_bytes(frames[0], "little"), frames[1:]
            try:
                msg = wire.decode(frames, expect=tuple(handlers))
                handlers[type(msg)](msg, arrival_ns)
            except wire.WireError as exc:
                self._reject(exc.reason, str(exc))

    def _reject(self, reason: str, detail: str) -> None:
        """Bad input from the network: counted, logged (the first time per reason, then every 100th)."""
        key = f"rejected_{reason}"
        self.counters["rejected"] += 1
        self.counters[key] += 1
        if self.counters[key] % 100 == 1:
            log.warning("rejected a message from the edge (%s; %d so far)", detail, self.counters[key])

    def _heard_on_upload(self, epoch) -> None:
        """An answer on the upload connection: the edge serves us. DOWN -> SYNCING; a new epoch -> resync."""
        self.last_heard = time.monotonic()
        if self.state == DOWN:
            self.state = SYNCING
            log.info("edge heard at %s: resynchronising (snapshot requested)", self.config.endpoints.upload)
            self._notify("STATUS=edge heard: resynchronising")
            self.next_control = self.last_heard
            self._request_snapshot()
        elif epoch is not None and self.replica_epoch is not None and epoch != self.replica_epoch \
                and not self.sync_pending:
            self.counters["epoch_changes"] += 1
            log.info("edge epoch %s (replica has %s): resynchronising", epoch, self.replica_epoch)
            self._request_snapshot()

    def _on_result(self, msg: wire.Result, arrival_ns: int) -> None:
        status, reason = msg.status, msg.reason
        if status == "rejected":  # the edge found the upload malformed: this frame is dropped
            status, reason = "dropped", f"rejected:{reason}"
        self._heard_on_upload(msg.epoch)
        record = self.pending.get(msg.frame_id)
        if record is None or record.seq != msg.seq or record.result is not None:
            self.counters["results_late"] += 1  # recorded as lost already, or not ours
            return
        record.result, record.result_ns = status, arrival_ns
        record.result_version, record.result_epoch = msg.version, msg.epoch
        if status == "dropped":
            self._finish(record, "dropped", reason or "dropped")
        elif record.latency_ms is not None:
            self._finish(record, "applied")
        elif self._replica_covers(record):
            covered_ns = self.replica_loaded_ns if self.replica_loaded_ns > record.start_ns else arrival_ns
            record.latency_ms = _ms_since(record.start_ns, covered_ns)
            self._finish(record, "applied")

    def _on_heartbeat(self, msg: wire.Heartbeat, arrival_ns: int) -> None:
        """Liveness, and a check that no delta went missing while the edge was quiet: the replica must have
        reached the version the edge reported one heartbeat earlier."""
        epoch, version = msg.epoch, msg.version
        self._heard_on_upload(epoch)
        if self.state != UP or self.sync_pending or version is None or epoch != self.replica_epoch:
            self.edge_version_heard = None
            return
        if self.edge_version_heard is not None and self.replica.version < self.edge_version_heard:
            self.counters["gaps"] += 1
            log.info("replica at %d, the edge was at %d a heartbeat ago: snapshot requested", self.replica.version,
                     self.edge_version_heard)
            self._request_snapshot()
            self.edge_version_heard = None
        else:
            self.edge_version_heard = version if version > self.replica.version else None

    def _on_control(self, msg: wire.ControlResponse, arrival_ns: int) -> None:
        self._heard_on_upload(msg.epoch)
        self.counters["control_responses"] += 1
        if msg.seq < self.control_seq_applied:
            self.counters["control_stale"] += 1
            return
        self.control_seq_applied = msg.seq
        if hasattr(self.chooser, "observe") and self.pose is not None:  # D-HEAD: its replica, one slot a response
            self.chooser.observe(self.replica.states.values(), self.pose[0])
        self._apply_decision(self.chooser.choose(self.report(), msg.decision))

    def _apply_decision(self, decision: Decision | None) -> None:
        if self.config.partition is None and decision is not None and (decision.x, decision.y) != (self.x, self.y):
            log.info("control plane: x=%d y=%d (was x=%d y=%d)", decision.x, decision.y, self.x, self.y)
            self.x, self.y = decision.x, decision.y

    def report(self) -> VehicleReport:
        """This vehicle's state for the control plane (a control request carries it; a chooser reads it)."""
        position = heading = t_s = None
        if self.pose is not None:
            t_s, (position, heading) = self.pose[0], camera_ground_pose(self.pose[1])
        control = self.config.control
        return VehicleReport(self.config.vehicle_id, control.coverage_radius_m, position, heading, t_s, self.hardware,
                             probe_channel(control.wireless_interface), self.counters["frames"], self._in_flight(),
                             self.latency_ms_last, self.y_last)

    def _on_delta(self, msg: wire.DeltaMessage, arrival_ns: int) -> None:
        delta, epoch = msg.delta, msg.epoch
        self.last_heard = time.monotonic()
        self.counters["deltas"] += 1
        for frame_id in delta.frames:  # the paper's L ends here for each of our frames the delta names
            record = self.pending.get(frame_id)
            if record is not None and record.latency_ms is None:
                record.latency_ms = _ms_since(record.start_ns, arrival_ns)
                if record.result == "applied":
                    self._finish(record, "applied")
        if self.state == DOWN:
            return
        if not self.sync_pending and epoch != self.replica_epoch:
            self.counters["epoch_changes"] += 1
            log.info("delta of edge epoch %s (replica has %s): resynchronising", epoch, self.replica_epoch)
            self._request_snapshot()
        if not self.sync_pending:
            if self.replica.apply(delta):
                self.counters["deltas_applied"] += 1
                return
            self.counters["gaps"] += 1
            log.info("gap in the deltas (replica at %d, delta %d): snapshot requested", self.replica.version,
                     delta.version)
            self._request_snapshot()
        self.buffered.append((epoch, delta))
        self.counters["deltas_buffered"] += 1

    def _on_snapshot(self, msg: wire.SnapshotMessage, arrival_ns: int) -> None:
        snapshot, epoch = msg.snapshot, msg.epoch
        self.last_heard = time.monotonic()
        if not self.sync_pending:
            self.counters["snapshots_unrequested"] += 1
            return
        self.replica.load_snapshot(snapshot)
        self.replica_epoch, self.sync_pending, self.replica_loaded_ns = epoch, False, arrival_ns
        self.counters["snapshots_loaded"] += 1
        backlog = sorted((d for e, d in self.buffered if e == epoch and d.version > snapshot.version),
                         key=lambda d: d.version)
        self.buffered.clear()
        for i, delta in enumerate(backlog):
            if not self.replica.apply(delta):
                self.counters["gaps"] += 1
                self._request_snapshot()
                self.buffered.extend((epoch, d) for d in backlog[i:])
                break
            self.counters["deltas_applied"] += 1
        for record in list(self.pending.values()):  # applied frames whose delta we missed
            if record.result == "applied" and record.latency_ms is None and self._replica_covers(record):
                record.latency_ms = _ms_since(record.start_ns, arrival_ns)
                self._finish(record, "applied")
        if self.state == SYNCING and not self.sync_pending:
            self.state = UP
            self.counters["edge_up"] += 1
            log.info("edge up: epoch %s, map version %d, %d objects", epoch, self.replica.version,
                     len(self.replica.states))
            self._notify(f"STATUS=edge up (epoch {epoch}); y={self.y}")

    def _replica_covers(self, record: FrameRecord) -> bool:
        return (not self.sync_pending and record.result_version is not None
                and record.result_epoch == self.replica_epoch and self.replica.version >= record.result_version)

    # -- sending and timers ---------------------------------------------------------------------------

    def _send(self, sock: zmq.Socket, message: list[bytes], what: str) -> bool:
        try:
            sock.send_multipart(message, flags=zmq.NOBLOCK, copy=False)
        except zmq.Again:  # no connection to the edge (IMMEDIATE), or its queue is full
            self.counters["send_failed"] += 1
            self.counters[f"send_failed_{what}"] += 1
            return False
        return True

    def _request_snapshot(self) -> None:
        self.sync_pending = True
        request = wire.SnapshotRequest(self.config.vehicle_id, next(self.snapshot_seq))
        sent = self._send(self.snapshots, wire.encode(request), "snapshot_request")
        self.counters["snapshot_requests"] += int(sent)
        self.next_snapshot_request = time.monotonic() + (self.config.edge_timeout_s if sent else RETRY_S)

    def _timers(self) -> None:
        """Heartbeats, control requests, liveness, result and delta timeouts, the systemd watchdog."""
        cfg, now = self.config, time.monotonic()
        if now >= self.next_heartbeat:
            heartbeat = wire.Heartbeat(next(self.heartbeat_seq), cfg.vehicle_id)
            sent = self._send(self.upload, wire.encode(heartbeat), "heartbeat")
            self.counters["heartbeats_sent"] += int(sent)
            self.next_heartbeat = now + (cfg.heartbeat_s if sent else min(cfg.heartbeat_s, RETRY_S))
        if cfg.partition is None and now >= self.next_control:
            request = wire.ControlRequest(next(self.control_seq), self.report())
            sent = self._send(self.upload, wire.encode(request), "control_request")
            self.counters["control_requests"] += int(sent)
            self.next_control = now + (cfg.control.interval_s if sent else RETRY_S)
        if self.state != DOWN:
            oldest = next((r for r in self.pending.values() if r.result is None), None)
            if now - self.last_heard > cfg.edge_timeout_s:
                self._go_down(f"nothing heard for {cfg.edge_timeout_s:g} s")
            elif oldest is not None and (time.monotonic_ns() - oldest.sent_ns) / 1e9 > cfg.edge_timeout_s:
                self._go_down(f"no result for {oldest.frame_id} within {cfg.edge_timeout_s:g} s")
            elif self.sync_pending and now >= self.next_snapshot_request:
                self._request_snapshot()
        limit_ns = time.monotonic_ns() - int(cfg.edge_timeout_s * 1e9)
        for record in [r for r in self.pending.values() if r.result == "applied" and r.result_ns < limit_ns]:
            self.counters["delta_missing"] += 1
            self._finish(record, "applied")  # applied, but no delta named it in time: latency unknown
        if self.watchdog_s is not None and now >= self.next_watchdog:
            self._notify("WATCHDOG=1")
            self.next_watchdog = now + self.watchdog_s

    def _go_down(self, why: str) -> None:
        lost = sum(1 for r in self.pending.values() if r.result is None)
        log.warning("edge down (%s): processing locally; %d frames in flight lost", why, lost)
        self._notify("STATUS=edge down: processing locally")
        self.state, self.sync_pending = DOWN, False
        self.buffered.clear()
        self.counters["edge_down"] += 1
        self._abandon("edge_down")

    def _abandon(self, reason: str) -> None:
        """Every outstanding frame gets its record: unanswered ones are lost, applied ones keep no latency."""
        for record in list(self.pending.values()):
            if record.result is None:
                self._finish(record, "lost", reason)
            else:
                self._finish(record, "applied")

    def _in_flight(self) -> int:
        return sum(1 for r in self.pending.values() if r.result is None)

    # -- records and the end ----------------------------------------------------------------------------

    def _finish(self, record: FrameRecord, status: str, reason: str | None = None) -> None:
        """The frame's fate is known: write its one record."""
        self.pending.pop(record.frame_id, None)
        self.counters[status] += 1
        if record.y is not None:
            self.y_last = record.y
        if record.mode is not None:
            self.counters[f"mode_{record.mode}"] += 1
        if record.latency_ms is not None and record.mode is not None:
            self.latencies_ms[record.mode].append(record.latency_ms)
            if record.mode == "edge":
                self.latency_ms_last = record.latency_ms
        if self.records is not None:
            self.records.write(json.dumps(record.to_json(self.config.vehicle_id, status, reason)) + "\n")
            self.records.flush()

    def _notify(self, state: str) -> None:
        self.notifier.notify(state)

    def close(self) -> None:
        """Sockets (LINGER 0), the receiver thread, the records file; safe to call twice."""
        receiver, self.receiver = getattr(self, "receiver", None), None
        if receiver is not None:
            receiver.close()
            self.counters["deltas_dropped"] += receiver.dropped
        for name in ("upload", "snapshots"):
            sock = getattr(self, name, None)
            if sock is not None:
                sock.close(linger=0)
                setattr(self, name, None)
        if receiver is not None and receiver.is_alive():
            log.warning("the delta receiver did not stop: its sockets stay open until exit")
        elif getattr(self, "ctx", None) is not None:
            self.ctx.term()
            self.ctx = None
        if self.records is not None:
            self.records.close()
            self.records = None

    def summary(self) -> str:
        c = self.counters

        def pct(values: list[float]) -> str:
            if not values:
                return "n=0"
            p50, p95 = np.percentile(values, [50, 95])
            return f"p50 {p50:.1f} ms p95 {p95:.1f} ms (n={len(values)})"

        shown = ("frames", "mode_edge", "mode_local", "applied", "dropped", "lost", "local", "skipped",
                 "uploaded_bytes")
        taken = c["mode_edge"] + c["mode_local"] + c["skipped"]
        extra = ", ".join(f"{k}={v}" for k, v in sorted(c.items()) if v and k not in shown)
        return (f"{PROG} {self.config.vehicle_id}: {taken} frames (edge {c['mode_edge']}, local {c['mode_local']}, "
                f"skipped {c['skipped']}); applied {c['applied']}, dropped {c['dropped']}, lost {c['lost']}; "
                f"latency edge {pct(self.latencies_ms['edge'])}, local {pct(self.latencies_ms['local'])}; "
                f"uploaded {c['uploaded_bytes'] / 1e3:.1f} kB" + (f"; {extra}" if extra else ""))


# ------------------------------------------------------------------------------------------- entry points


def open_source(config: VehicleConfig, source_file: str) -> FrameSource:
    """The frame source the configuration names; a clear ``SetupError`` when it cannot be opened."""
    try:
        return open_frame_source(config.source, vehicle_id=config.vehicle_id)
    except (TraceError, OSError, ImportError, RuntimeError) as exc:
        raise SetupError(f"{source_file}: source ({config.source.type}): {exc}") from None


def run(config: VehicleConfig, source_file: str = "<config>") -> int:
    """Open the source and the data plane, connect, and run until the source ends or a signal stops it."""
    if config.heartbeat_s >= config.edge_timeout_s:
        raise SetupError(f"{source_file}: heartbeat_s ({config.heartbeat_s:g}) must be shorter than edge_timeout_s "
                         f"({config.edge_timeout_s:g}), or a quiet edge would count as down")
    agent: VehicleAgent | None = None
    stop_requested: list[str] = []  # a signal during start-up (models can take seconds to load)

    def on_signal(signum, _frame):
        stop_requested.append(signal.Signals(signum).name)
        if agent is not None:
            agent.stop(stop_requested[0])

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        source = open_source(config, source_file)
        try:
            plane = data_plane_from_config(config.data_plane)
        except (ValueError, OSError, ImportError) as exc:  # a missing or wrong model file names itself
            raise SetupError(f"{source_file}: data_plane: {exc}") from None
        try:
            agent = VehicleAgent(config, source, plane, live_source=source.live)
        except SetupError as exc:
            raise SetupError(f"{source_file}: {exc}") from None
        if stop_requested:
            agent.stop(stop_requested[0])
        log.info("vehicle %s: source %s (vehicle %s), replay %s, y=%s, edge %s", config.vehicle_id, config.source,
                 getattr(source, "vehicle_id", "?"), config.replay,
                 config.partition if config.partition is not None else "from the edge", config.endpoints.upload)
        return agent.run()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description="LiveMap vehicle daemon: frames -> stages up to y "
                                     "-> edge, with a local map replica")
    parser.add_argument("--config", required=True, help="vehicle configuration (YAML)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a configuration key (repeatable), e.g. --set partition=2")
    parser.add_argument("--print-config", action="store_true", help="print the effective configuration and exit")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        config = load_config(args.config, VehicleConfig, args.set)
        if args.print_config:
            print(dump_config(config), end="")
            return 0
        logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                            format=f"{PROG} {config.vehicle_id}: %(levelname)s %(message)s")
        return run(config, args.config)
    except (ConfigError, SetupError) as exc:
        print(f"{PROG}: error: " + "; ".join(str(exc).splitlines()), file=sys.stderr)
        return 2
    except TraceError as exc:  # a corrupt frame part-way through the source
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
