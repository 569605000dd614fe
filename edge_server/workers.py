"""The edge's parallel server queues (DESIGN.md, "Edge server"; the paper's min-load parallel queues).

Each worker is a separate process (``python -m edge_server.workers``) with its own ``DataPlane`` built by
``data_plane_from_config``; it runs the stages a vehicle did not (``DataPlane.edge_stages``) for frames
with y < 3 and hands back ``FrameObservations``. The map owner (the daemon's main process) talks to its
workers over one ZeroMQ ROUTER bound on an ``ipc://`` endpoint; each worker is a DEALER whose identity
names its slot and generation (``w0.3``: slot 0, third start), so a late answer from a dead worker is
recognised and ignored.

Internal messages are ``livemap.wire`` records under their own protocol frame (``wire.WORKER_PROTOCOL``),
never pickled: owner -> worker ``WorkerJob`` (a frame's upload as it arrived, still compressed, with its arrival
seq, send time and deadline; the worker decompresses it); worker -> owner ``WorkerReady`` (once its data plane is built) and
``WorkerResult`` (observations, or why the frame is dropped, with what the worker's counters gained since its
previous result: ``edge_server.counters``).

``WorkerPool`` is the owner's side: it starts the workers, assigns each frame to the ready worker with the
fewest outstanding frames, notices a crash (or a stall), drops that worker's outstanding frames as
``worker_failed`` and restarts it with a capped backoff.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import zmq

from edge_server.counters import CounterTotals, Increments
from edge_server.frames import WorkerOutcome
from edge_server.stats import LogLimiter
from livemap import wire
from livemap.codec import DEFAULT_LIMITS, Limits
from livemap.limits import MAX_MESSAGE_BYTES
from livemap.logs import LOG_FORMATS, configure_logging
from livemap.pipeline import PipelineError

log = logging.getLogger("livemap.edge.workers")

PIPELINE_DEPTH = 2  # frames handed to one worker at a time: one in progress, one waiting in its socket
RESTART_BACKOFF_S = (0.2, 10.0)  # first delay after a crash, cap (doubles while it keeps crashing)
STABLE_AFTER_S = 5.0  # a worker that ran this long before dying restarts without backoff
# Jobs carry an upload's frames as they arrived (each at most MAX_MESSAGE_BYTES, what the edge's sockets take);
# results carry one frame's observations.
INTERNAL_LIMITS = Limits(max_header_bytes=DEFAULT_LIMITS.max_header_bytes + 4096)
INTERNAL_MAX_FRAME_BYTES = max(MAX_MESSAGE_BYTES, INTERNAL_LIMITS.max_array_bytes, INTERNAL_LIMITS.max_header_bytes)
EXIT_PROTOCOL_ERROR = 3  # a worker that cannot read its owner's job exits: the owner sees a crash


# ------------------------------------------------------------------------------------- the worker


def run_worker(endpoint: str, identity: str, data_plane_json: str, parent_pid: int) -> int:
    """A worker's loop: recv a job -> check its deadline -> edge stages -> send the result."""
    from livemap.config import DataPlaneConfig
    from livemap.pipeline import data_plane_from_config

    stop = {"now": False}

    def _stop(signum, _frame):
        stop["now"] = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group; the owner stops us
    plane = data_plane_from_config(DataPlaneConfig.model_validate_json(data_plane_json))
    limiter = LogLimiter(log, every_s=5.0)

    ctx = zmq.Context()
    sock = ctx.socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.IDENTITY, identity.encode())
    sock.setsockopt(zmq.MAXMSGSIZE, INTERNAL_MAX_FRAME_BYTES)
    sock.connect(endpoint)
    sock.send_multipart(wire.encode(wire.WorkerReady(os.getpid(), plane.extraction.kind,
                                                     int(plane.extraction.latent_dim))))
    log.info("worker %s ready (pid %d)", identity, os.getpid())
    gained = Increments(plane)  # each result carries what this worker's counters gained since the last

    def send(outcome: WorkerOutcome) -> None:
        sock.send_multipart(wire.encode(outcome, compress=False))

    try:
        while not stop["now"]:
            if not sock.poll(500):
                if os.getppid() != parent_pid:
                    log.error("worker %s: the edge daemon (pid %d) is gone; exiting", identity, parent_pid)
                    return 1
                continue
            frames = sock.recv_multipart()
            try:
                job = wire.decode_worker(frames, INTERNAL_LIMITS, expect=(wire.WorkerJob,))
            except wire.WireError as exc:  # a bug in the owner: exit, so the owner drops and restarts
                log.error("worker %s: unreadable job (%s); exiting", identity, exc)
                return EXIT_PROTOCOL_ERROR
            seq = job.seq
            if time.monotonic() - job.received_s > job.deadline_s:
                send(WorkerOutcome(seq, "deadline", counters=gained.take()))
                continue
            t0 = time.perf_counter()
            inter = None
            try:
                inter = job.upload_record().intermediate  # the owner checked it with limits at most these
                decode_ms = (time.perf_counter() - t0) * 1e3
                obs, proposals, version = plane.edge_stages(inter)
                edge_ms = {**plane.last_edge_ms, "decode": decode_ms + plane.last_edge_ms.get("decode", 0.0)}
            except (PipelineError, wire.WireError) as exc:
                send(WorkerOutcome(seq, exc.reason, (time.perf_counter() - t0) * 1e3, counters=gained.take()))
                continue
            except Exception:  # noqa: BLE001 -- a stage failing on one frame (a bug): its drop, not the worker's end
                limiter.log(logging.ERROR, "stage_error", "worker %s: edge stages failed on frame %r", identity,
                            inter.header.get("frame_id") if inter is not None else None, exc_info=True)
                send(WorkerOutcome(seq, "stage_error", (time.perf_counter() - t0) * 1e3, counters=gained.take()))
                continue
            send(WorkerOutcome(seq, None, (time.perf_counter() - t0) * 1e3, obs, proposals, version, gained.take(),
                               edge_ms))
    finally:
        sock.close(linger=0)
        ctx.term()
    log.info("worker %s stopped", identity)
    return 0


def worker_main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m edge_server.workers",
                                     description="One LiveMap edge worker (started by livemap-edge).")
    parser.add_argument("--connect", required=True, help="the owner's ipc:// endpoint")
    parser.add_argument("--identity", required=True)
    parser.add_argument("--data-plane", required=True, help="DataPlaneConfig as JSON")
    parser.add_argument("--parent-pid", type=int, required=True)
    parser.add_argument("--log-level", default="INFO")
    parser.add_argument("--log-format", default="text", choices=LOG_FORMATS)
    args = parser.parse_args(argv)
    configure_logging("livemap-edge", args.log_level.upper(), args.log_format,
                      text_format=f"%(asctime)s %(levelname)s worker {args.identity}: %(message)s")
    return run_worker(args.connect, args.identity, args.data_plane, args.parent_pid)


# ------------------------------------------------------------------------------- the owner's side


@dataclass
class Worker:
    """The owner's view of one worker slot."""

    index: int
    generation: int = 0
    process: subprocess.Popen | None = None
    ready: bool = False
    started_s: float = 0.0
    outstanding: dict[int, float] = field(default_factory=dict)  # arrival seq -> dispatched at (monotonic)
    processed: int = 0
    failed: int = 0
    restart_at_s: float | None = None
    backoff_s: float = RESTART_BACKOFF_S[0]
    feature_kind: str | None = None
    latent_dim: int | None = None
    counters: CounterTotals = field(default_factory=CounterTotals)  # every generation's, added up

    @property
    def identity(self) -> bytes:
        return f"w{self.index}.{self.generation}".encode()

    @property
    def pid(self) -> int | None:
        return self.process.pid if self.process is not None else None


class WorkerPool:
    """K worker processes behind one ROUTER; min-load assignment; crash and stall detection; restarts.

    ``on_done(seq, outcome)`` is called exactly once for every frame handed to ``submit``: with the
    worker's result, or with a drop (``worker_failed``) if its worker died or stalled first.
    """

    def __init__(self, ctx: zmq.Context, endpoint: str, count: int, data_plane_json: str,
                 on_done: Callable[[int, WorkerOutcome], None], stats, stall_s: float,
                 log_level: str = "INFO", log_format: str = "text"):
        self.endpoint = endpoint
        self.data_plane_json = data_plane_json
        self.on_done = on_done
        self.stats = stats
        self.stall_s = stall_s
        self.log_level, self.log_format = log_level, log_format
        self.socket = ctx.socket(zmq.ROUTER)
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.setsockopt(zmq.ROUTER_MANDATORY, 1)  # a send to a vanished worker raises, never vanishes
        self.socket.setsockopt(zmq.MAXMSGSIZE, INTERNAL_MAX_FRAME_BYTES)
        self.socket.bind(endpoint)
        self.workers = [Worker(i) for i in range(count)]
        self._by_identity: dict[bytes, Worker] = {}

    # -- lifecycle ---------------------------------------------------------------------------------

    def start_all(self) -> None:
        for w in self.workers:
            self._start(w)

    def _start(self, w: Worker) -> None:
        self._by_identity.pop(w.identity, None)
        w.generation += 1
        w.ready, w.restart_at_s, w.started_s = False, None, time.monotonic()
        cmd = [sys.executable, "-m", "edge_server.workers", "--connect", self.endpoint,
               "--identity", w.identity.decode(), "--data-plane", self.data_plane_json,
               "--parent-pid", str(os.getpid()), "--log-level", self.log_level,
               "--log-format", self.log_format]
        try:
            w.process = subprocess.Popen(cmd, stdin=subprocess.DEVNULL)
        except OSError as exc:
            w.process = None
            w.restart_at_s = time.monotonic() + RESTART_BACKOFF_S[1]
            log.error("worker %d could not be started (%s); retrying in %.0f s", w.index, exc, RESTART_BACKOFF_S[1])
            self._publish(w)
            return
        self._by_identity[w.identity] = w
        log.info("worker %d started (pid %d, generation %d)", w.index, w.process.pid, w.generation)
        self._publish(w)

    def all_ready(self) -> bool:
        return all(w.ready for w in self.workers)

    def startup_failure(self) -> str | None:
        """At start: a worker that exited before it was ready (its own log says why)."""
        for w in self.workers:
            if w.process is not None and not w.ready and w.process.poll() is not None:
                return f"worker {w.index} exited with status {w.process.returncode} before it was ready"
        return None

    def stop(self, timeout_s: float = 3.0) -> None:
        procs = [w.process for w in self.workers if w.process is not None and w.process.poll() is None]
        for p in procs:
            p.terminate()
        deadline = time.monotonic() + timeout_s
        for p in procs:
            try:
                p.wait(max(deadline - time.monotonic(), 0.01))
            except subprocess.TimeoutExpired:
                log.warning("worker pid %d did not stop in %.1f s; killing it", p.pid, timeout_s)
                p.kill()
                p.wait(1.0)
        self.socket.close(linger=0)

    # -- assignment --------------------------------------------------------------------------------

    def least_loaded(self) -> Worker | None:
        """The ready worker with the fewest outstanding frames (lowest index on a tie), if one has room."""
        best = None
        for w in self.workers:
            if w.ready and len(w.outstanding) < PIPELINE_DEPTH and (best is None or len(w.outstanding) <
                                                                   len(best.outstanding)):
                best = w
        return best

    def submit(self, w: Worker, seq: int, received_s: float, deadline_s: float, upload: tuple[bytes, ...]) -> bool:
        """Hand one frame (its upload's frames) to ``w``; False (and the worker is marked failed) if it is not
        reachable."""
        try:
            job = wire.WorkerJob(seq, received_s, deadline_s, tuple(upload))
            self.socket.send_multipart([w.identity, *wire.encode(job, compress=False)], flags=zmq.NOBLOCK,
                                       copy=False)
        except zmq.ZMQError as exc:  # EHOSTUNREACH (gone) or EAGAIN (its pipe is full)
            log.error("worker %d unreachable (%s)", w.index, exc)
            self._fail(w, f"unreachable: {exc}")
            return False
        w.outstanding[seq] = time.monotonic()
        self._publish(w)
        return True

    @property
    def slots(self) -> int:
        """Frames the pool takes at once (each worker's pipeline)."""
        return len(self.workers) * PIPELINE_DEPTH

    def outstanding_total(self) -> int:
        return sum(len(w.outstanding) for w in self.workers)

    # -- results and health ------------------------------------------------------------------------

    def receive(self) -> None:
        """Every message waiting from the workers: ready notices and results."""
        while True:
            try:
                frames = self.socket.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                return
            identity, body = frames[0], frames[1:]
            w = self._by_identity.get(identity)
            if w is None or not body:
                log.warning("message from unknown or stale worker %r ignored", identity)
                continue
            try:
                message = wire.decode_worker(body, INTERNAL_LIMITS, expect=(wire.WorkerReady, wire.WorkerResult))
            except wire.WireError as exc:
                log.error("worker %d sent a malformed message: %s", w.index, exc)
                self._fail(w, "malformed message")
                continue
            if isinstance(message, wire.WorkerReady):
                self._on_ready(w, message)
                continue
            w.counters.add(message.counters)  # the worker did the work whether or not the frame is still wanted
            if w.outstanding.pop(message.seq, None) is None:
                log.warning("worker %d answered frame %d it was not given", w.index, message.seq)
                self._publish(w)
                continue
            w.processed += 1
            self._publish(w)
            self.on_done(message.seq, message)

    def _on_ready(self, w: Worker, ready: wire.WorkerReady) -> None:
        w.feature_kind, w.latent_dim = ready.feature_kind, ready.latent_dim
        w.ready = True
        w.backoff_s = RESTART_BACKOFF_S[0] if time.monotonic() - w.started_s < STABLE_AFTER_S else w.backoff_s
        self._publish(w)

    def check(self, now: float) -> None:
        """Crashed or stalled workers: drop their frames, schedule (or do) their restart."""
        for w in self.workers:
            if w.process is not None and w.restart_at_s is None:
                code = w.process.poll()
                if code is not None:
                    self._fail(w, f"exited with status {code}")
                elif w.outstanding and now - min(w.outstanding.values()) > self.stall_s:
                    log.error("worker %d stalled: a frame outstanding for over %.1f s; killing it", w.index,
                              self.stall_s)
                    w.process.kill()
                    w.process.wait(2.0)
                    self._fail(w, "stalled")
            if w.restart_at_s is not None and now >= w.restart_at_s:
                self._start(w)

    def _fail(self, w: Worker, why: str) -> None:
        if w.restart_at_s is not None:
            return  # already failed, restart pending
        if w.process is not None and w.process.poll() is None:
            w.process.kill()
            w.process.wait(2.0)
        lost = sorted(w.outstanding)
        w.outstanding.clear()
        w.ready = False
        w.failed += 1
        ran_s = time.monotonic() - w.started_s
        delay = 0.0 if ran_s >= STABLE_AFTER_S else w.backoff_s
        if ran_s < STABLE_AFTER_S:
            w.backoff_s = min(w.backoff_s * 2, RESTART_BACKOFF_S[1])
        w.restart_at_s = time.monotonic() + delay
        self._by_identity.pop(w.identity, None)
        self.stats.count("workers_failed")
        log.error("worker %d (pid %s) failed: %s; %d outstanding frame(s) dropped; restart in %.1f s",
                  w.index, w.pid, why, len(lost), delay)
        self._publish(w)
        for seq in lost:
            self.on_done(seq, WorkerOutcome(seq, "worker_failed"))

    def _publish(self, w: Worker) -> None:
        self.stats.set_worker(w.index, pid=w.pid, ready=w.ready, generation=w.generation,
                              outstanding=len(w.outstanding), processed=w.processed, failed=w.failed,
                              counters=w.counters.sections())


if __name__ == "__main__":
    sys.exit(worker_main())
