"""The vehicle daemon ``livemap-vehicle``: frame source -> stages up to y -> ship -> local map replica.

    livemap-vehicle --config vehicle.yaml [--set key=value ...] [--print-config]

One loop (``VehicleAgent.run``): receive -> validate -> compute -> publish. The rate keeper (``pacing``) releases
a frame from the source's references (index, time, pose: ``FrameSource.refs``), and only a released frame that
has a pose is decoded (a realtime replay running late skips frames without reading their images); the daemon
takes whatever has arrived (results, deltas, snapshots, control answers, heartbeats), decodes it
(``livemap.wire.decode``: a bad message is a counted rejection) and hands the record to the logic
(``core.VehicleCore``: the edge link, the replica sync, the frame ledger, the control client), which says what to
send. The frame goes to the edge (the vehicle's stages up to ``y``, then an upload) or, when the edge is down,
syncing, does not schedule this vehicle or cannot be sent to, through every stage into the local map
(``local``). Every wait (pacing, room in flight, shutdown) receives while it waits. A small thread
(``receiver``) owns the SUB socket only to stamp each delta with its arrival time, so a frame being processed
does not inflate the measured latency. This module holds the sockets and the signals (``notify`` sd_notify);
the logic (``link``, ``sync``, ``ledger``, ``control``, ``pacing``) has no socket or clock of its own.

At start the frame source and the pose source (``pose:``, ``livemap.pose``) are opened, the camera started and
the receiver connected, before READY; either failing is one line naming it and exit status 2, and so is a
source failing part-way (a camera that stops sending). Each frame's pose is looked up at its timestamp when it
is taken: a frame without one (``no_fix``, ``pose_stale``, ``no_heading``, ``no_pose``) is neither decoded, sent
nor run locally, and is recorded ``skipped`` with that reason and counted under it. Frames skipped by the replay are
counted ``skipped_late``, those the daemon stopped before ``skipped_shutdown``.

The daemon starts DOWN and waits up to ``edge_timeout_s`` for the edge to come UP before its first frame.
Frames carry this vehicle's id (a trace vehicle replayed under another ``vehicle_id`` is renamed): the edge
accepts uploads only for the vehicle a connection belongs to.

Records (``records``): one JSON line per frame, written when its fate is known (``ledger`` describes them).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import logging
import math
import signal
import sys
import time
from collections.abc import Iterable, Iterator

import numpy as np
import zmq

from livemap import wire
from livemap.config import ConfigError, VehicleConfig, dump_config, load_config
from livemap.control import Chooser, build_chooser
from livemap.logs import add_logging_arguments, configure_logging, fields
from livemap.metrics import serve
from livemap.map import LiveMap, LocalMapReplica
from livemap.pipeline import DataPlane, data_plane_from_config
from livemap.pose import PoseSource, PoseSourceError, open_pose_source
from livemap.security import ClientKeys, SecurityError, curve_client
from livemap.sources import FrameSource, open_frame_source
from livemap.trace import Frame, FrameRef, TraceError
from vehicle_agent.core import DELTAS, EXPECTED, SNAPSHOTS, UPLOAD, Notify, Send, VehicleCore
from vehicle_agent.ledger import RecordsFile, summary
from vehicle_agent.link import DOWN, UP
from vehicle_agent.local import LocalFallback
from vehicle_agent.metrics import VehicleMetrics
from vehicle_agent.notify import Notifier
from vehicle_agent.pacing import Pacer
from vehicle_agent.platform import probe_channel, probe_hardware
from vehicle_agent.receiver import POLL_MAX_S, RECV_BATCH, DeltaReceiver

PROG = "livemap-vehicle"
log = logging.getLogger("livemap.vehicle")

SHUTDOWN_WAIT_S = 1.0  # SIGTERM/SIGINT: in-flight results are waited for at most this long
RECONNECT_IVL_MS, RECONNECT_IVL_MAX_MS = 100, 2000  # zmq's reconnect backoff, doubling up to the cap


class SetupError(RuntimeError):
    """The daemon cannot start (source, models, endpoints), or its source failed; the message names the key."""


POSE_REASONS = ("no_fix", "pose_stale", "no_heading", "no_pose")  # a frame without a pose: not sent, counted
SKIP_COUNTERS = ("skipped_late", "skipped_shutdown")  # the other skips by reason (``skipped`` counts them all)


class VehicleAgent:
    """The daemon's sockets and its one loop around a ``VehicleCore``. ``run()`` returns the exit status."""

    def __init__(self, config: VehicleConfig, source: FrameSource, plane: DataPlane, live_source: bool = False,
                 chooser: Chooser | None = None, pose: PoseSource | None = None, keys: ClientKeys | None = None):
        self.config = config
        if keys is None and config.security.curve:
            keys = _client_keys(config)
        self.keys = keys  # CURVE (livemap.security): this vehicle's pair and the edge's public key
        self.source = source
        self.pose = pose  # None: the frames' own poses (a trace's, a recording's sidecar)
        self.pose_counters = pose.counters if pose is not None else {}  # kept for the summary after close()
        self.plane = plane
        self.pacer = Pacer(config.replay == "realtime" and not live_source,  # a camera paces itself
                           config.replay_start_unix_s)
        self.stopping: str | None = None
        self.records: RecordsFile | None = None
        if config.records is not None:
            try:
                self.records = RecordsFile(config.records)
            except OSError as exc:
                raise SetupError(f"records: cannot write {config.records} ({exc})") from None
        kind, dim = plane.extraction.kind, plane.extraction.latent_dim
        control = config.control
        self.metrics = VehicleMetrics(config.vehicle_id, lambda: dict(self.all_counters()), self._metrics_state)
        self.metrics_server = None
        self.core = VehicleCore(config, LocalMapReplica(config.map, kind, dim), time.monotonic_ns(), self._record,
                                chooser or build_chooser(control.chooser),
                                probe_hardware(control.gpu_model, control.gpu_max_mhz),
                                lambda: probe_channel(control.wireless_interface))
        self.counters = self.core.counters
        for reason in POSE_REASONS + SKIP_COUNTERS:
            self.counters.setdefault(reason, 0)
        self.local_map = LiveMap(config.map, kind, dim)  # the vehicle's own map while the edge is down
        self.fallback = LocalFallback(plane, self.local_map, self.core.replica)
        self.notifier = Notifier(time.monotonic())
        self.ctx = zmq.Context()
        endpoints = config.endpoints
        # Under CURVE the edge knows this vehicle by its key: the DEALERs take the identities the edge's ROUTERs
        # make up, which no other connection can claim. Without CURVE the identity is the vehicle id.
        identity = None if keys is not None else config.vehicle_id.encode()
        self.upload = self._socket(zmq.DEALER, endpoints.upload, "endpoints.upload", identity)
        self.receiver = DeltaReceiver(self.ctx, self._socket(zmq.SUB, endpoints.deltas, "endpoints.deltas"),
                                      endpoints.deltas)
        self._next_reconnect_s: float | None = None
        self.deltas = self.receiver.loop_end
        self.snapshots = self._socket(zmq.DEALER, endpoints.snapshots, "endpoints.snapshots", identity)
        self.channels = {UPLOAD: self.upload, SNAPSHOTS: self.snapshots}
        self.expected = {self.upload: EXPECTED[UPLOAD], self.deltas: EXPECTED[DELTAS],
                         self.snapshots: EXPECTED[SNAPSHOTS]}
        self.poller = zmq.Poller()
        for sock in self.expected:
            self.poller.register(sock, zmq.POLLIN)

    def _record(self, record: dict) -> None:
        """A frame's record: to the records file (if any) and into the metrics."""
        if self.records is not None:
            self.records(record)
        self.metrics.record(record)

    def _metrics_state(self) -> dict:
        core = self.core
        return {"edge_up": core.link.up, "in_flight": core.ledger.in_flight(),
                "replica_objects": len(core.replica.states), "replica_version": core.replica.version,
                "x": core.control.x, "y": core.control.y}

    def serve_metrics(self) -> None:
        address = self.config.endpoints.metrics_http
        if address:
            try:
                self.metrics_server, _ = serve(self.metrics.registry, address, f"vehicle {self.config.vehicle_id}")
            except (OSError, ValueError) as exc:
                self.close()
                raise SetupError(f"endpoints.metrics_http: cannot serve /metrics on {address!r} ({exc})") from None

    def _socket(self, kind: int, endpoint: str, key: str, identity: bytes | None = None) -> zmq.Socket:
        sock = self.ctx.socket(kind)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.MAXMSGSIZE, wire.MAX_MESSAGE_BYTES)
        sock.setsockopt(zmq.RECONNECT_IVL, RECONNECT_IVL_MS)
        sock.setsockopt(zmq.RECONNECT_IVL_MAX, RECONNECT_IVL_MAX_MS)
        if kind == zmq.DEALER:
            sock.setsockopt(zmq.IMMEDIATE, 1)  # nothing queues for an edge we are not connected to
            if identity is not None:
                sock.setsockopt(zmq.IDENTITY, identity)
        curve_client(sock, self.keys)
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
        self.notifier.notify("READY=1")
        self.notifier.notify(f"STATUS=waiting for the edge at {self.config.endpoints.upload}")
        reason = "error"  # an exception part-way: outstanding frames are lost to it
        try:
            self._wait_for_edge()
            refs = (ref.as_vehicle(self.config.vehicle_id)  # the edge takes uploads only under our id
                    for ref in itertools.islice(self._source_refs(), self.config.max_frames))
            for ref in self._paced(refs):
                cam_to_world = self._pose_of(ref)
                if cam_to_world is not None:
                    self._process(dataclasses.replace(self._load(ref), cam_to_world=cam_to_world))
            if self.stopping:
                log.info("%s: stopping; waiting up to %g s for %d frames in flight", self.stopping,
                         SHUTDOWN_WAIT_S, self.core.ledger.in_flight())
            self._drain(self.config.edge_timeout_s)
            reason = "no_result"
        finally:
            self.notifier.notify("STOPPING=1")
            self.core.ledger.abandon("shutdown" if self.stopping else reason)
            self.close()
            print(self.summary(), file=sys.stderr, flush=True)
        return 0

    def _source_refs(self) -> Iterator[FrameRef]:
        """The source's frame references; its failure part-way (a camera that stops, a corrupt recording) is a
        ``SetupError`` naming it: one line and exit status 2."""
        refs = iter(self.source.refs())
        while True:
            try:
                ref = next(refs)
            except StopIteration:
                return
            except (TraceError, RuntimeError, OSError) as exc:  # RealSenseError is a RuntimeError
                raise SetupError(f"source ({self.config.source.type}): {exc}") from None
            yield ref

    def _load(self, ref: FrameRef) -> Frame:
        """The frame's images, decoded now; a bad one (a corrupt image file) is a ``SetupError`` as above."""
        try:
            return ref.load()
        except (TraceError, RuntimeError, OSError) as exc:
            raise SetupError(f"source ({self.config.source.type}): {exc}") from None

    def _pose_of(self, ref: FrameRef) -> np.ndarray | None:
        """The frame's camera-to-world pose at its time: its own, or the pose source's; None (recorded skipped,
        counted by reason) when there is none."""
        if self.pose is None:
            return ref.cam_to_world
        found = self.pose.pose_at(ref.t_s)
        if found.cam_to_world is None:
            self.counters[found.reason] += 1
            self.core.ledger.skipped(ref.frame_id, ref.index, ref.t_s, found.reason)
            return None
        return found.cam_to_world

    def stop(self, why: str) -> None:
        """From a signal handler: only a flag; the loop stops reading frames at its next look."""
        self.stopping = self.stopping or why

    def _paced(self, refs: Iterable[FrameRef]) -> Iterator[FrameRef]:
        """The frames the rate keeper releases (``pacing.Pacer.paced``), receiving while it waits; one it skips
        (the next was due already) is recorded ``skipped``/``late`` without being decoded."""
        for ref, skip in self.pacer.paced(refs, time.monotonic, time.time, self._pump_until):
            if self.stopping:
                return
            if skip is not None:
                self.counters[f"skipped_{skip}"] += 1
                self.core.ledger.skipped(ref.frame_id, ref.index, ref.t_s, skip)
                self.core.located(ref.t_s, ref.cam_to_world)  # not processed, but the vehicle is there
                continue
            yield ref

    def _process(self, frame: Frame) -> None:
        """One frame: take what arrived, decide where it goes, run the stages, upload or finish locally."""
        core = self.core
        self._pump(0)
        reason = core.local_reason()
        if reason is None and not self._wait_for_room():
            if self.stopping:
                self.counters["skipped_shutdown"] += 1
                core.ledger.skipped(frame.frame_id, frame.index, frame.t_s, "shutdown")
                return
            reason = core.local_reason() or "edge_down"
        start_ns = time.monotonic_ns()
        x = core.begin_frame(frame.t_s, frame.cam_to_world)
        inter = None
        if reason is None:
            inter = self.plane.vehicle_stages(frame, core.control.y, core.replica)
            upload = core.upload(inter)
            message = wire.encode(upload)
            sent = self._send(self.upload, message)
            core.sent(Send(UPLOAD, upload, "upload"), sent, time.monotonic_ns())
            if sent:
                core.uploaded(upload, frame.index, frame.t_s, sum(len(part) for part in message), start_ns,
                              time.monotonic_ns())
                return
            reason = "send_failed"
        y, stage_ms = self.fallback.run(frame, inter)
        core.ledger.local(frame.frame_id, frame.index, frame.t_s, y, stage_ms, start_ns, time.monotonic_ns(), reason,
                          x)

    def _wait_for_room(self) -> bool:
        """Receive until fewer than max_in_flight frames are outstanding. False if the edge went down
        meanwhile (a frame unanswered for edge_timeout_s takes it down) or the daemon is stopping."""
        while not self.core.has_room():
            if self.core.link.state != UP or self.stopping:
                return False
            self._pump(POLL_MAX_S)
        return self.core.link.state == UP and not self.stopping

    def _wait_for_edge(self) -> None:
        deadline = time.monotonic() + self.config.edge_timeout_s
        while self.core.link.state != UP and not self.stopping and time.monotonic() < deadline:
            self._pump(min(POLL_MAX_S, max(deadline - time.monotonic(), 0.0)))
        if self.core.link.state != UP:
            log.warning("edge at %s not up within %g s: processing locally until it answers",
                        self.config.endpoints.upload, self.config.edge_timeout_s)

    def _drain(self, wait_s: float) -> None:
        """Wait (receiving) for the outstanding results and deltas; SIGTERM cuts the wait to 1 s."""
        start = time.monotonic()
        while self.core.ledger.pending and self.core.link.state != DOWN:
            limit = min(wait_s, SHUTDOWN_WAIT_S) if self.stopping else wait_s
            remaining = start + limit - time.monotonic()
            if remaining <= 0:
                return
            self._pump(min(POLL_MAX_S, remaining))

    def _pump_until(self, deadline: float) -> None:
        """Receive (and run the timers) until ``deadline``; at least once, so that a replay running late, whose
        frames are all due already, still hears the edge and sends its heartbeats and control reports."""
        while not self.stopping:
            self._pump(min(POLL_MAX_S, max(deadline - time.monotonic(), 0.0)))
            if time.monotonic() >= deadline:
                return

    # -- receive, validate, compute, publish -------------------------------------------------------------

    def _pump(self, timeout_s: float) -> None:
        """Take every message that has arrived (waiting up to ``timeout_s`` for one), then run the timers."""
        events = dict(self.poller.poll(math.ceil(max(timeout_s, 0.0) * 1000)))
        for sock, expected in self.expected.items():
            if sock in events:
                self._receive(sock, expected)
        self._publish(self.core.tick(time.monotonic_ns()))
        self._reconnect_while_down(time.monotonic())
        self.notifier.watchdog(time.monotonic())

    def _reconnect_while_down(self, now_s: float) -> None:
        """While the link is down, every edge_timeout_s the connections are made afresh. ZeroMQ does not retry a
        CURVE handshake the edge refused (a key enrolled a moment later would stay refused), and without CURVE the
        edge ignores a connection under this vehicle's id while an older one holds it (ROUTER_HANDOVER off, against
        the hijack): one made before the edge saw our old one die (its heartbeat timeout) is never read."""
        if self.core.link.state != DOWN:
            self._next_reconnect_s = None
            return
        if self._next_reconnect_s is None:
            self._next_reconnect_s = now_s + self.config.edge_timeout_s
        if now_s < self._next_reconnect_s:
            return
        self._next_reconnect_s = now_s + self.config.edge_timeout_s
        for sock, endpoint in ((self.upload, self.config.endpoints.upload),
                               (self.snapshots, self.config.endpoints.snapshots)):
            try:
                sock.disconnect(endpoint)
            except zmq.ZMQError:  # already gone
                pass
            sock.connect(endpoint)
        self.receiver.reconnect()
        self.counters["edge_reconnects"] += 1

    def _receive(self, sock: zmq.Socket, expected: tuple[type, ...]) -> None:
        for _ in range(RECV_BATCH):
            try:
                frames = sock.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                return
            arrival_ns = time.monotonic_ns()
            if sock is self.deltas:  # stamped by the receiver thread when it arrived
                arrival_ns, frames = DeltaReceiver.unstamp(frames)
            try:
                msg = wire.decode(frames, expect=expected)
            except wire.WireError as exc:
                self._reject(exc.reason, str(exc))
                continue
            try:
                actions = self.core.on_message(msg, arrival_ns, time.monotonic_ns(), sum(len(f) for f in frames))
            except Exception as exc:  # noqa: BLE001 -- a valid record the logic cannot take: counted, not a crash
                self._reject("unprocessable", f"{type(msg).__name__}: {type(exc).__name__}: {exc!s:.120}")
                continue
            self._publish(actions)

    def _reject(self, reason: str, detail: str) -> None:
        """Bad input from the network: counted, logged (the first time per reason, then every 100th)."""
        key = f"rejected_{reason}"
        self.counters["rejected"] += 1
        self.counters[key] += 1
        if self.counters[key] % 100 == 1:
            log.warning("rejected a message from the edge (%s; %d so far)", detail, self.counters[key],
                        extra=fields(event="message_rejected", reason=key))

    def _publish(self, actions: list) -> None:
        for action in actions:
            if isinstance(action, Notify):
                self.notifier.notify(action.state)
            else:
                self.core.sent(action, self._send(self.channels[action.channel], wire.encode(action.record)),
                               time.monotonic_ns())

    @staticmethod
    def _send(sock: zmq.Socket, message: list[bytes]) -> bool:
        try:
            sock.send_multipart(message, flags=zmq.NOBLOCK, copy=False)
        except zmq.Again:  # no connection to the edge (IMMEDIATE), or its queue is full
            return False
        return True

    # -- the end ---------------------------------------------------------------------------------------

    def close(self) -> None:
        """Sockets (LINGER 0), the receiver thread, the records file, the frame and pose sources; safe to call
        twice."""
        source, self.source = getattr(self, "source", None), None
        if source is not None:
            source.close()  # a recording's playback or a camera's pipeline stops here, not at exit
        pose, self.pose = getattr(self, "pose", None), None
        if pose is not None:
            pose.close()  # the receiver's reader thread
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
        if self.metrics_server is not None:
            self.metrics_server.shutdown()
            self.metrics_server.server_close()
            self.metrics_server = None

    def all_counters(self) -> dict[str, int]:
        """The daemon's counters with the data plane's, the local map's and the pose source's (a receiver's
        fixes, disconnects and bad sentences)."""
        return {**self.pose_counters, **self.counters, **self.fallback.counters()}

    def summary(self) -> str:
        return summary(PROG, self.config.vehicle_id, self.all_counters(), self.core.ledger.latencies_ms)


# ------------------------------------------------------------------------------------------- entry points


def open_source(config: VehicleConfig, source_file: str) -> FrameSource:
    """The frame source the configuration names (not started); a clear ``SetupError`` when it cannot be made."""
    try:
        return open_frame_source(config.source, vehicle_id=config.vehicle_id,
                                 own_poses=config.placing_pose is None)
    except (TraceError, OSError, ImportError, RuntimeError) as exc:
        raise SetupError(f"{source_file}: source ({config.source.type}): {exc}") from None


def _client_keys(config: VehicleConfig, source_file: str = "<config>") -> ClientKeys | None:
    try:
        return ClientKeys.from_config(config.security)
    except SecurityError as exc:  # names the file and the key, never the key's content
        raise SetupError(f"{source_file}: {exc}") from None


def start_sources(config: VehicleConfig, source: FrameSource, source_file: str) -> PoseSource | None:
    """Start the frame source (a camera streams from here on) and connect the pose source that places its
    frames; a ``SetupError`` naming the one that failed (the camera, the receiver's device, gpsd, a sidecar)."""
    try:
        source.open()
    except (TraceError, OSError, RuntimeError) as exc:  # RealSenseError: no camera, or it would not start
        raise SetupError(f"{source_file}: source ({config.source.type}): {exc}") from None
    placing = config.placing_pose
    if placing is None:
        if config.pose is not None:
            log.info("pose (%s) not used: a trace's frames keep their own poses", config.pose.type)
        return None
    try:
        pose = open_pose_source(placing, config.origin)
    except (PoseSourceError, OSError, ImportError) as exc:
        source.close()
        raise SetupError(f"{source_file}: pose ({placing.type}): {exc}") from None
    log.info("pose: %s", pose.describe() if hasattr(pose, "describe") else placing.type)
    return pose


def run(config: VehicleConfig, source_file: str = "<config>") -> int:
    """Open the source and the data plane, connect, and run until the source ends or a signal stops it."""
    if config.heartbeat_s >= config.edge_timeout_s:
        raise SetupError(f"{source_file}: heartbeat_s ({config.heartbeat_s:g}) must be shorter than edge_timeout_s "
                         f"({config.edge_timeout_s:g}), or a quiet edge would count as down")
    keys = _client_keys(config, source_file)  # before the models load: a missing key fails at once
    agent: VehicleAgent | None = None
    stop_requested: list[str] = []  # a signal during start-up (models can take seconds to load)

    def on_signal(signum, _frame):
        stop_requested.append(signal.Signals(signum).name)
        if agent is not None:
            agent.stop(stop_requested[0])

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    source: FrameSource | None = None
    pose: PoseSource | None = None
    try:
        source = open_source(config, source_file)
        pose = start_sources(config, source, source_file)  # a missing camera or receiver fails before the models load
        try:
            plane = data_plane_from_config(config.data_plane)
        except (ValueError, OSError, ImportError) as exc:  # a missing or wrong model file names itself
            raise SetupError(f"{source_file}: data_plane: {exc}") from None
        try:
            chooser = build_chooser(config.control.chooser)
        except (ValueError, OSError) as exc:  # D-HEAD's policy file is missing or not a policy
            raise SetupError(f"{source_file}: control.chooser: {exc}") from None
        try:
            agent = VehicleAgent(config, source, plane, live_source=source.live, chooser=chooser, pose=pose,
                                 keys=keys)
            agent.serve_metrics()
        except SetupError as exc:
            raise SetupError(f"{source_file}: {exc}") from None
        if stop_requested:
            agent.stop(stop_requested[0])
        log.info("vehicle %s: source %s (vehicle %s), replay %s, y=%s, edge %s", config.vehicle_id, config.source,
                 getattr(source, "vehicle_id", "?"), config.replay,
                 config.partition if config.partition is not None else "from the edge", config.endpoints.upload)
        return agent.run()
    except BaseException:
        if agent is None:  # set up part-way: what was opened is closed (the agent closes its own)
            for opened in (pose, source):
                if opened is not None:
                    opened.close()
        raise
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
    add_logging_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        config = load_config(args.config, VehicleConfig, args.set)
        if args.print_config:
            print(dump_config(config), end="")
            return 0
        configure_logging(PROG, args.log_level, args.log_format, vehicle_id=config.vehicle_id,
                          text_format=f"{PROG} {config.vehicle_id}: %(levelname)s %(message)s")
        return run(config, args.config)
    except (ConfigError, SetupError) as exc:
        print(f"{PROG}: error: " + "; ".join(str(exc).splitlines()), file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
