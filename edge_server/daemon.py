"""``livemap-edge``: the edge server (DESIGN.md, "Edge server" and "Wire").

    vehicles --DEALER--> ROUTER upload ---> bounded FIFO ---> K workers (y < 3: edge stages)  --+
                           |   (y >= 3: straight to the owner, no stage)                         |
                           |                                                                     v
                           +<-- RESULT / CONTROL_RESPONSE / HEARTBEAT --- map owner (this process):
                                                                          reorder by arrival -> LiveMap.apply
    vehicles <--SUB-- PUB deltas <---------------------------------------- DELTA (with the epoch)
    vehicles --DEALER--> ROUTER snapshots: SNAPSHOT_REQUEST -> SNAPSHOT

The main loop has one shape: ``recv -> validate -> compute -> publish``. The compute has no sockets:
``edge_server.owner.MapOwner`` (the map, the owner's own stages) around ``edge_server.frames.FrameQueue``
(FIFO, deadline, hand-off, reorder buffer); this file receives, validates and sends what they return. Every
valid upload is a received frame and ends applied or dropped with a reason (``queue_full``, ``deadline``,
``worker_failed``, a stage's ``PipelineError`` reason, ``stage_error``, ``bad_feature_dim``, ``shutdown``),
and the vehicle is told with a ``RESULT``. Invalid
messages are counted by ``WireError.reason`` in ``messages_rejected`` and against their sender (under CURVE the id
its key is enrolled under, never the routing identity), logged (rate-limited) and dropped;
the daemon carries on. A random epoch chosen at start rides in every DELTA, SNAPSHOT, HEARTBEAT and RESULT,
so a vehicle notices a restarted edge.

Usage: ``livemap-edge --config FILE [--set key=value ...] [--print-config]`` (or ``python -m edge_server``).
"""

from __future__ import annotations

import argparse
import logging
import os
import secrets
import shutil
import signal
import sys
import tempfile
import time

import zmq
from zmq.utils.monitor import recv_monitor_message

from edge_server.control import ControlPlane
from edge_server.metrics import EdgeMetrics
from edge_server.notify import Notifier
from edge_server.owner import MapOwner, Outgoing, Reply, upload_limits
from edge_server.snapshots import SnapshotServer
from edge_server.stats import LogLimiter, Stats
from edge_server.stats_http import parse_host_port
from edge_server.web import ManagementServer, MapFeed
from edge_server.workers import WorkerPool
from livemap import wire
from livemap.config import ConfigError, EdgeConfig, dump_config, load_config
from livemap.control import Policy, build_policy
from livemap.limits import is_vehicle_id
from livemap.logs import add_logging_arguments, configure_logging, fields
from livemap.pipeline import DataPlane, data_plane_from_config
from livemap.security import EdgeSecurity, SecurityError

log = logging.getLogger("livemap.edge")

PROG = "livemap-edge"
POLL_MS = 50  # the loop wakes at least this often (deadlines, worker health, signals, watchdog)
MAX_RECV_BATCH = 256  # messages taken from a socket per loop turn before the queue is served
RECV_BUDGET_S = 0.05  # ... or this long, whichever comes first (a flood must not keep the queue unserved)
WORKER_START_TIMEOUT_S = 120.0
STATUS_EVERY_S = 5.0
SHUTDOWN_LINGER_MS = 1000  # how long the last RESULTs (``shutdown``) and DELTAs may take to leave at exit
# ZMTP heartbeats on the ROUTERs: a vehicle's dead connection (a lost network, no FIN) is closed this soon, so its
# id is free for its reconnection (a second connection never takes a live one's id: ROUTER_HANDOVER is off)
HEARTBEAT_IVL_MS, HEARTBEAT_TIMEOUT_MS = 1000, 5000


class StartupError(RuntimeError):
    """The daemon could not start (a socket would not bind, a worker would not start)."""


class EdgeDaemon:
    """The edge server: front end, FIFO, worker pool, map owner, broadcast."""

    def __init__(self, config: EdgeConfig, plane: DataPlane, log_level: str = "INFO", log_format: str = "text",
                 policy: Policy | None = None, security: EdgeSecurity | None = None):
        self.config = config
        self.security = security  # CURVE and the enrolled keys (livemap.security); None: plain sockets
        self._revocations_seen = security.authorized.revocations if security else 0
        self.epoch = secrets.token_hex(8)
        self.stats = Stats(self.epoch)
        self.owner = MapOwner(config, plane, self.epoch, self.stats)
        self.live = self.owner.live
        self.kind, self.latent_dim = self.owner.kind, self.owner.latent_dim
        self.control = ControlPlane(policy or build_policy(config.control.policy), config.control.interval_s,
                                    config.vehicle_timeout_s)
        self.limits = upload_limits(config)  # what an upload may decompress to (the workers accept more)
        self.snapshot_server = SnapshotServer(config.limits, self.latent_dim, self.epoch)
        self.log_level, self.log_format = log_level, log_format
        self.metrics = EdgeMetrics(self.stats, config.control.policy.type)
        self.feed = MapFeed(self.epoch)  # what the live map page and /map.geojson read
        self.owner.metrics = self.metrics
        self.stop_requested = False  # set by SIGTERM/SIGINT; the loop ends at its next turn
        self.limiter = LogLimiter(log)
        self.notifier = Notifier()
        self.ctx = zmq.Context()
        self.sockets: list[zmq.Socket] = []
        self.http: ManagementServer | None = None
        self.pool: WorkerPool | None = None
        self.monitor: zmq.Socket | None = None
        self._tmpdir: str | None = None
        self._next_status_s = 0.0
        self._next_health_s = 0.0

    # ------------------------------------------------------------------------------------ set up

    def _socket(self, kind: int, endpoint: str, receiving: bool = True) -> zmq.Socket:
        sock = self.ctx.socket(kind)
        self.sockets.append(sock)
        sock.setsockopt(zmq.LINGER, 0)
        if receiving:
            sock.setsockopt(zmq.MAXMSGSIZE, self.config.max_message_bytes)
        if kind == zmq.ROUTER:
            sock.setsockopt(zmq.ROUTER_MANDATORY, 1)  # an undeliverable reply raises: counted, not silent
            # A second connection under a connected vehicle's identity is ignored, not handed the identity (the
            # hijack: heartbeats under its id would cut the vehicle off); a dead connection goes by heartbeat.
            sock.setsockopt(zmq.ROUTER_HANDOVER, 0)
            sock.setsockopt(zmq.HEARTBEAT_IVL, HEARTBEAT_IVL_MS)
            sock.setsockopt(zmq.HEARTBEAT_TIMEOUT, HEARTBEAT_TIMEOUT_MS)
        if self.security is not None:
            self.security.server(sock)
        try:
            sock.bind(endpoint)
        except zmq.ZMQError as exc:
            raise StartupError(f"cannot bind {endpoint}: {exc}") from None
        return sock

    def start(self) -> None:
        ep = self.config.endpoints
        if self.security is not None:
            self.security.start(self.ctx)  # the ZAP handler before any socket binds
        self.upload = self._socket(zmq.ROUTER, ep.upload)
        self.deltas = self._socket(zmq.PUB, ep.deltas, receiving=False)
        self.snapshots = self._socket(zmq.ROUTER, ep.snapshots)
        self.monitor = self.upload.get_monitor_socket(zmq.EVENT_ACCEPTED | zmq.EVENT_DISCONNECTED)
        self._tmpdir = worker_folder()
        self.pool = WorkerPool(self.ctx, f"ipc://{self._tmpdir}/workers", self.config.workers,
                               self.config.data_plane.model_dump_json(), self.owner.worker_done, self.stats,
                               stall_s=max(30.0, 10 * self.config.deadline_s), log_level=self.log_level,
                               log_format=self.log_format)
        self.pool.start_all()
        self._wait_for_workers()
        if self.config.endpoints.stats_http:
            host, port = parse_host_port(self.config.endpoints.stats_http)
            web = self.config.web
            self.http = ManagementServer(host, port, self.stats, self.metrics, self.feed, web.max_connections,
                                         web.idle_timeout_s, web.origin_wgs84, web.tiles_url)
            try:
                self.http.start()
            except OSError as exc:
                raise StartupError(f"cannot serve the management endpoint on {host}:{port}: {exc}") from None
        self.poller = zmq.Poller()
        for sock in (self.upload, self.snapshots, self.pool.socket, self.monitor):
            self.poller.register(sock, zmq.POLLIN)
        stats_at = f", map page and /stats, /metrics on http://{self.http.address[0]}:{self.http.address[1]}/" \
            if self.http else ""
        log.info("edge ready: epoch %s, uploads %s, deltas %s, snapshots %s, %d workers, features %s%s%s",
                 self.epoch, ep.upload, ep.deltas, ep.snapshots, self.config.workers, self.kind, stats_at,
                 f", CURVE: {self.security.authorized.enrolled} keys enrolled in "
                 f"{self.security.authorized.folder}" if self.security else ", no CURVE (plain sockets)",
                 extra=fields(event="ready"))
        self._publish_security()
        self.notifier.notify("READY=1")
        self.notifier.notify(f"STATUS=ready, epoch {self.epoch}")

    def _wait_for_workers(self) -> None:
        deadline = time.monotonic() + WORKER_START_TIMEOUT_S
        while not self.pool.all_ready():
            if self.stop_requested:
                raise StartupError("stopped while the workers were starting")
            failure = self.pool.startup_failure()
            if failure:
                raise StartupError(failure + " (its log above says why)")
            if time.monotonic() > deadline:
                raise StartupError(f"workers not ready after {WORKER_START_TIMEOUT_S:.0f} s")
            if self.pool.socket.poll(100):
                self.pool.receive()
            self.notifier.tick(time.monotonic())
        for w in self.pool.workers:
            if (w.feature_kind, w.latent_dim) != (self.kind, self.latent_dim):
                raise StartupError(f"worker {w.index} extracts {w.feature_kind}/{w.latent_dim}, "
                                   f"the owner {self.kind}/{self.latent_dim}")

    # ------------------------------------------------------------------------------------ the loop

    def run(self) -> int:
        while not self.stop_requested:
            ready = dict(self.poller.poll(POLL_MS))
            if self.upload in ready:
                self.receive_vehicle_messages()  # recv -> validate -> FIFO (or reply)
            if self.pool.socket in ready:
                self.pool.receive()  # workers' results -> the reorder buffer
            if self.snapshots in ready:
                self.serve_snapshots()
            if self.monitor in ready:
                self.count_connection_events()
            now = time.monotonic()
            if now >= self._next_health_s:
                self.pool.check(now)  # crashed or stalled workers: their frames dropped, restarted
                self._next_health_s = now + 0.1
            # compute: FIFO -> least-loaded worker or the owner's own stages; map -> DELTA, RESULT in arrival order
            self.send(self.owner.step(time.monotonic(), self.pool))
            self.housekeeping(now)
        self.shutdown()
        return 0

    def stop(self, signum=None, _frame=None) -> None:
        if not self.stop_requested:
            log.info("%s: shutting down", signal.Signals(signum).name if signum else "stop requested")
        self.stop_requested = True

    # -------------------------------------------------------------------------------- receive

    def receive_vehicle_messages(self) -> None:
        until = time.monotonic() + RECV_BUDGET_S
        for _ in range(MAX_RECV_BATCH):
            if time.monotonic() > until:
                return
            try:
                identity, body, sender = self._recv(self.upload)
            except zmq.Again:
                return
            try:
                self.handle_vehicle_message(identity, body, time.monotonic(), sender)
            except wire.WireError as exc:
                self.reject(identity, exc, sender)
            except Exception as exc:  # noqa: BLE001 -- no message may crash the edge: a bug here is counted
                self.limiter.log(logging.ERROR, "internal_error", "message from %r failed: %s", identity[:64], exc,
                                 exc_info=True)
                self.reject(identity, wire.WireError("internal_error", f"{type(exc).__name__}: {exc}"), sender)

    def _sender_of(self, identity: bytes, sender: str | None) -> str | None:
        """Whom a rejected message is counted against: under CURVE the id its key is enrolled under (the routing
        identity is the client's choice), without it its DEALER identity where that is a vehicle id; else None."""
        if self.security is not None:
            return sender
        vehicle_id = identity.decode("ascii", "replace")
        return vehicle_id if is_vehicle_id(vehicle_id) else None

    def reject(self, identity: bytes, exc: wire.WireError, sender: str | None = None) -> None:
        vehicle_id = self._sender_of(identity, sender)
        self.stats.rejected(exc.reason, vehicle_id, track=self.security is not None)
        self.limiter.log(logging.WARNING, f"reject:{exc.reason}", "rejected a message from %s (connection %r): %s",
                         vehicle_id or "an unknown sender", identity[:64], exc,
                         extra=fields(event="message_rejected", reason=exc.reason, vehicle_id=vehicle_id))

    def _recv(self, sock: zmq.Socket) -> tuple[bytes, list[bytes], str | None]:
        """One message (``zmq.Again`` if none): its routing identity, its body and, under CURVE, the id its
        sender's key is enrolled under now (None: revoked since it connected)."""
        if self.security is None:
            frames = sock.recv_multipart(zmq.NOBLOCK)
            return frames[0], frames[1:], None
        frames = sock.recv_multipart(zmq.NOBLOCK, copy=False)
        return frames[0].bytes, [f.bytes for f in frames[1:]], self.security.sender(frames[0])

    def _vehicle_id(self, identity: bytes, sender: str | None = None) -> str:
        """Who sent a message: under CURVE the id its key is enrolled under (the routing identity is only where
        replies go), otherwise its DEALER identity."""
        if self.security is not None:
            if sender is None:
                raise wire.WireError("unenrolled", "the sender's key is no longer enrolled")
            return sender
        try:
            vehicle_id = identity.decode("ascii")
        except UnicodeDecodeError:
            vehicle_id = ""
        if not is_vehicle_id(vehicle_id):
            raise wire.WireError("bad_identity", "a vehicle's DEALER identity must be its vehicle id")
        return vehicle_id

    def handle_vehicle_message(self, identity: bytes, body: list[bytes], now: float, sender: str | None = None) -> None:
        size = sum(len(f) for f in body)
        if size > self.config.max_message_bytes:
            raise wire.WireError("oversized", f"{size} bytes > max_message_bytes {self.config.max_message_bytes}")
        vehicle_id = self._vehicle_id(identity, sender)
        peeked = wire.peek_upload(body)
        if peeked is not None and not self.owner.take_token(vehicle_id, now):
            # over its rate: answered from the header alone, nothing decompressed
            self.send(self.owner.refuse(identity, vehicle_id, *peeked, "rate_limited", now))
            return
        try:
            # images, depth and crops stay compressed: checked for shape and size only (the worker decodes them)
            msg = wire.decode(body, self.limits, expect=(wire.Upload, wire.ControlRequest, wire.Heartbeat),
                              defer=wire.DEFERRED_ARRAYS)
        except wire.WireError as exc:
            self._reject_upload(identity, exc)
            raise
        if isinstance(msg, wire.Upload):
            self.handle_upload(identity, vehicle_id, msg, now, body, wire_bytes=size)
        elif isinstance(msg, wire.ControlRequest):
            self.handle_control(identity, vehicle_id, msg, now)
        else:
            if msg.vehicle_id is not None and msg.vehicle_id != vehicle_id:
                raise wire.WireError("identity_mismatch", f"heartbeat for {msg.vehicle_id!r} from {vehicle_id!r}")
            self.stats.seen(vehicle_id, now)
            self.stats.count("heartbeats")
            self.reply(identity, wire.encode(wire.Heartbeat(msg.seq, epoch=self.epoch, version=self.live.version)))

    def _reject_upload(self, identity: bytes, exc: wire.WireError) -> None:
        """Tell the vehicle where it can be told (it would otherwise wait for this frame until a timeout)."""
        header = exc.header if exc.record is wire.Upload else None
        frame_id, seq = (header or {}).get("frame_id"), (header or {}).get("seq")
        if isinstance(frame_id, str) and len(frame_id) <= 256 and type(seq) is int and seq >= 0:
            self._send_result(identity, frame_id, seq, "rejected", exc.reason)

    def handle_upload(self, identity: bytes, vehicle_id: str, msg: wire.Upload, now: float,
                      body: list[bytes] | None = None, wire_bytes: int = 0) -> None:
        if msg.vehicle_id != vehicle_id:
            self._send_result(identity, msg.frame_id, msg.seq, "rejected", "identity_mismatch")
            raise wire.WireError("identity_mismatch", f"upload for {msg.vehicle_id!r} from {vehicle_id!r}")
        header = msg.intermediate.header
        self.metrics.upload(header["y"], wire_bytes, header.get("stage_ms"))
        # The queue holds the message as it arrived (compressed); what it decompressed to is let go here.
        self.send(self.owner.upload(identity, vehicle_id, msg, now, body, time.time(), token_taken=True))

    def handle_control(self, identity: bytes, vehicle_id: str, msg: wire.ControlRequest, now: float) -> None:
        if msg.vehicle_id != vehicle_id:
            raise wire.WireError("identity_mismatch", f"control request for {msg.vehicle_id!r} from {vehicle_id!r}")
        self.stats.seen(vehicle_id, now)
        self.stats.count("control_requests")
        decision = self.control.on_request(msg.report, now)
        self.stats.set_section("control", self.control.as_dict())
        self.reply(identity, wire.encode(wire.ControlResponse(msg.seq, decision, self.epoch,
                                                              self.control.fleet(vehicle_id, now))))

    def serve_snapshots(self) -> None:
        until = time.monotonic() + RECV_BUDGET_S
        for _ in range(MAX_RECV_BATCH):
            if time.monotonic() > until:
                return
            try:
                identity, body, sender = self._recv(self.snapshots)
            except zmq.Again:
                return
            try:
                size = sum(len(f) for f in body)
                if size > self.config.max_message_bytes:
                    raise wire.WireError("oversized", f"{size} bytes")
                msg = wire.decode(body, self.limits, expect=(wire.SnapshotRequest,))
                if self.security is not None:
                    reader = self._vehicle_id(identity, sender)
                    if msg.vehicle_id != reader:
                        raise wire.WireError("identity_mismatch", f"snapshot request for {msg.vehicle_id!r} from "
                                                                  f"{reader!r}")
                # A cached copy per map version, one per requester per snapshot_min_interval_s.
                messages = self.snapshot_server.serve(identity, msg.seq, self.live, time.monotonic())
                self.stats.count("snapshots_served")
                for frames in messages:
                    self.reply(identity, frames, sock=self.snapshots)
            except wire.WireError as exc:
                self.reject(identity, exc, sender)
            except Exception as exc:  # noqa: BLE001 -- no message may crash the edge
                self.limiter.log(logging.ERROR, "internal_error", "snapshot request from %r failed: %s",
                                 identity[:64], exc, exc_info=True)
                self.reject(identity, wire.WireError("internal_error", f"{type(exc).__name__}: {exc}"), sender)

    def count_connection_events(self) -> None:
        while self.monitor.poll(0):
            event = recv_monitor_message(self.monitor)
            if event["event"] == zmq.EVENT_ACCEPTED:
                self.stats.count("connections_accepted")
            elif event["event"] == zmq.EVENT_DISCONNECTED:
                # Also how a frame over ZMQ_MAXMSGSIZE shows: libzmq cuts that peer's connection.
                self.stats.count("connections_dropped")

    # -------------------------------------------------------------------------------- publish

    def send(self, outgoing: list[Outgoing]) -> None:
        for out in outgoing:
            if isinstance(out, Reply):
                self.reply(out.identity, wire.encode(out.record))
            else:
                self.deltas.send_multipart(wire.encode(out), copy=False)
                self.feed.apply(out.delta)

    def _send_result(self, identity: bytes, frame_id: str, upload_seq: int, status: str, reason: str | None) -> None:
        out = self.owner.result(identity, frame_id, upload_seq, status, reason)
        self.reply(identity, wire.encode(out.record))

    def reply(self, identity: bytes, frames: list[bytes], sock: zmq.Socket | None = None) -> None:
        try:
            (sock or self.upload).send_multipart([identity, *frames], flags=zmq.NOBLOCK, copy=False)
        except zmq.ZMQError as exc:  # the vehicle went away (EHOSTUNREACH) or does not read (EAGAIN)
            self.stats.count("replies_undeliverable")
            self.limiter.warning("undeliverable", "reply to %r undeliverable: %s", identity[:64], exc)

    def housekeeping(self, now: float) -> None:
        self.notifier.tick(now)
        if self.security is not None:
            self._check_enrolment()
        if now >= self._next_status_s:
            self._next_status_s = now + STATUS_EVERY_S
            self.notifier.notify("STATUS=" + self.stats.status_line())
            for vid, v in self.stats.expire_vehicles(now, self.config.vehicle_timeout_s):
                log.info("vehicle %s silent for %.0f s: gone (%d frames, %d applied, %d dropped)", vid,
                         now - v.last_seen_s, v.frames, v.applied, v.dropped,
                         extra=fields(event="vehicle_gone", vehicle_id=vid))
            for vid in self.stats.forget_vehicles(now, self.config.limits.stats_forget_s):
                self.owner.forget(vid)
            self.owner.forget_idle(now, self.config.limits.stats_forget_s)
            self.snapshot_server.prune(now)

    # -------------------------------------------------------------------------------- enrolment

    def _check_enrolment(self) -> None:
        """Re-read the enrolled keys when due. A revoked key's uploads and snapshot requests are refused at the
        next message (``unenrolled``); a PUB socket cannot refuse one subscriber, so it is bound afresh: every
        reader reconnects (and resynchronises from a snapshot), a revoked one is refused at its handshake."""
        enrolled = self.security.authorized
        enrolled.refresh()  # the ZAP thread may have re-read the folder first: revocations counts for both
        if enrolled.revocations != self._revocations_seen:
            self._revocations_seen = enrolled.revocations
            log.info("a key was revoked: the delta socket is bound afresh")
            self._rebind_deltas()
        self._publish_security()

    def _rebind_deltas(self) -> None:
        old = self.deltas
        self.sockets.remove(old)
        old.close(linger=0)
        deadline = time.monotonic() + 2.0
        while True:  # the port is free once libzmq's I/O thread has closed the listener (well under 1 ms)
            try:
                self.deltas = self._socket(zmq.PUB, self.config.endpoints.deltas, receiving=False)
                break
            except StartupError:
                self.sockets.pop().close(linger=0)
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.01)
        self.stats.count("deltas_rebound")

    def _publish_security(self) -> None:
        self.stats.set_section("security", self.security.as_dict() if self.security else {"curve": False})

    # -------------------------------------------------------------------------------- shut down

    def shutdown(self) -> None:
        """Answer every frame still here (dropped: ``shutdown``), stop the workers, close everything."""
        self.notifier.notify("STOPPING=1")
        self.send(self.owner.shutdown())
        self.close(linger_ms=SHUTDOWN_LINGER_MS)
        log.info("edge stopped: %s", self.stats.status_line())

    def close(self, linger_ms: int = 0) -> None:
        if self.http is not None:
            self.http.stop()
            self.http = None
        if self.pool is not None:
            self.pool.stop()
            self.pool = None
        if self.monitor is not None:
            self.upload.disable_monitor()
            self.monitor.close(linger=0)
            self.monitor = None
        lingering = (self.upload, self.deltas) if linger_ms else ()  # only the sockets with answers to deliver
        for sock in self.sockets:
            sock.close(linger=linger_ms if sock in lingering else 0)
        self.sockets.clear()
        if self.security is not None:
            self.security.stop()  # its ZAP socket is on the context: closed before the context ends
        if not self.ctx.closed:
            self.ctx.term()
        if self._tmpdir:
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self._tmpdir = None


# ------------------------------------------------------------------------------------------ main


def worker_folder() -> str:
    """Where the workers' ipc:// socket lives: ``$RUNTIME_DIRECTORY/workers`` under systemd (emptied at start, so
    a SIGKILLed edge's leftovers go), else a fresh temporary folder named by this process's id, after removing
    those of edges that are no longer running."""
    runtime = os.environ.get("RUNTIME_DIRECTORY", "").split(":")[0]
    if runtime:
        folder = os.path.join(runtime, "workers")
        shutil.rmtree(folder, ignore_errors=True)
        os.makedirs(folder, mode=0o700)
        return folder
    base = tempfile.gettempdir()
    for name in os.listdir(base):
        parts = name.split("-")
        if name.startswith("livemap-edge-") and len(parts) >= 4 and parts[2].isdigit() and not _alive(int(parts[2])):
            shutil.rmtree(os.path.join(base, name), ignore_errors=True)
    return tempfile.mkdtemp(prefix=f"livemap-edge-{os.getpid()}-")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's process
    return True


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog=PROG, description="The LiveMap edge server.")
    parser.add_argument("--config", metavar="FILE", help="edge configuration (YAML); defaults without it")
    parser.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                        help="override one configuration key (dotted, e.g. endpoints.upload=tcp://*:6000)")
    parser.add_argument("--print-config", action="store_true", help="print the effective configuration and exit")
    add_logging_arguments(parser)
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    configure_logging(PROG, args.log_level, args.log_format)
    source = args.config or "<defaults>"
    try:
        config = load_config(args.config, EdgeConfig, args.set)
        if config.endpoints.stats_http:
            parse_host_port(config.endpoints.stats_http)
    except ConfigError as exc:
        where = "" if str(exc).startswith((source, "--set")) else f"{source}: "
        print(f"{PROG}: error: {where}" + "; ".join(str(exc).splitlines()), file=sys.stderr)
        return 2
    if args.print_config:
        print(dump_config(config), end="")
        return 0
    try:
        security = EdgeSecurity.from_config(config.security)
    except SecurityError as exc:  # names the file and the key, never the key's content
        print(f"{PROG}: error: {source}: {exc}", file=sys.stderr)
        return 2
    try:
        plane = data_plane_from_config(config.data_plane)
    except (ValueError, OSError) as exc:  # a model or trace the configuration names is missing or wrong
        print(f"{PROG}: error: {source}: data_plane: {exc}", file=sys.stderr)
        return 2
    try:
        policy = build_policy(config.control.policy)
    except (ValueError, OSError) as exc:  # the policy file (HEAD's learned y) is missing or not a policy
        print(f"{PROG}: error: {source}: control.policy: {exc}", file=sys.stderr)
        return 2
    daemon = EdgeDaemon(config, plane, log_level=args.log_level, log_format=args.log_format, policy=policy,
                        security=security)
    signal.signal(signal.SIGTERM, daemon.stop)
    signal.signal(signal.SIGINT, daemon.stop)
    try:
        daemon.start()
        return daemon.run()
    except StartupError as exc:
        log.error("%s", exc)
        return 0 if daemon.stop_requested else 1
    finally:
        daemon.close()  # idempotent; also after an unexpected error, so no worker outlives the daemon


if __name__ == "__main__":
    sys.exit(main())
