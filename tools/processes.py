"""The process table: each LiveMap daemon declared once, and the one way to start, wait for and stop it.

``livemap demo``, ``bench/bench_runtime.py`` and the tests run the real daemons as subprocesses through this
module (the shape of openpilot's ``system/manager/process_config.py``)::

    ports = LoopbackPorts.allocate()
    with Supervisor(workdir) as sup:
        edge = sup.start(EDGE, {"endpoints": ports.edge_endpoints(), "workers": 2})
        edge.wait_ready()
        car = sup.start(VEHICLE, {"vehicle_id": "cav_0", **trace_source(trace_dir),
                                  "endpoints": ports.vehicle_endpoints()}, name="cav_0")
        assert car.wait(60.0) == 0
    # leaving the block stops whatever still runs: SIGTERM, a bounded wait, then SIGKILL of its group

A daemon is ``sys.executable -m MODULE --config FILE`` in a process group of its own (a Ctrl-C in the
terminal reaches the caller, which stops its daemons; a SIGKILL of the group takes the edge's workers too),
its output in a log file. Readiness is systemd's: each daemon gets a ``NOTIFY_SOCKET`` of its own and is
ready when it sends ``READY=1``, what a ``Type=notify`` unit waits for (``DaemonSpec.ready_when`` says what
that means for each daemon). Every wait is bounded and names what it waited for when it gives up.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping, Sequence, TypeVar

import yaml
from pydantic import BaseModel

from livemap.config import EdgeConfig, VehicleConfig, validate_config

ROOT = Path(__file__).resolve().parents[1]  # the tree whose daemons are started (put on their PYTHONPATH)
STOP_TIMEOUT_S = 10.0
T = TypeVar("T")


@dataclass(frozen=True)
class DaemonSpec:
    """One daemon: how it is started, what configures it, what its readiness means."""

    name: str  # the default instance name: its log and configuration file names
    module: str  # started as ``python -m MODULE --config FILE``
    config_model: type[BaseModel]
    ready_when: str  # what the daemon has done when it sends READY=1 (named when the wait gives up)
    ready_timeout_s: float  # startup loads models and, on the edge, worker processes: generous on a loaded CPU


EDGE = DaemonSpec("edge", "edge_server", EdgeConfig, "sockets bound, workers started, GET /stats served", 60.0)
VEHICLE = DaemonSpec("vehicle", "vehicle_agent", VehicleConfig,
                     "frame source open, models loaded, edge sockets connected", 60.0)
PROCESSES: dict[str, DaemonSpec] = {spec.name: spec for spec in (EDGE, VEHICLE)}


# ------------------------------------------------------------------------------------------ configuration


def write_config(spec: DaemonSpec, config: Mapping | BaseModel, path: Path | str) -> Path:
    """Validate ``config`` against the daemon's model (a typo fails here, naming the key, not in a daemon's
    log) and write it as YAML: the keys that were given, not every default."""
    path = Path(path)
    model = config if isinstance(config, BaseModel) else validate_config(spec.config_model, dict(config), str(path))
    if not isinstance(model, spec.config_model):
        raise TypeError(f"{spec.name} takes a {spec.config_model.__name__}, not a {type(model).__name__}")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(model.model_dump(mode="json", exclude_unset=True), sort_keys=False))
    return path


def trace_source(trace_dir: Path | str, vehicle: str | None = None, replay: str | None = None,
                 replay_start_unix_s: float | None = None) -> dict:
    """The vehicle configuration's keys that make a trace its frame source: the one place that spells them.
    ``vehicle``: which of the trace's vehicles (default: the vehicle's own id); ``replay``: ``realtime`` or
    ``fast``; ``replay_start_unix_s``: the wall-clock time of trace t = 0 (vehicles replaying in step)."""
    source: dict = {"type": "trace", "path": str(Path(trace_dir).resolve())}
    if vehicle is not None:
        source["vehicle"] = vehicle
    keys: dict = {"source": source}
    if replay is not None:
        keys["replay"] = replay
    if replay_start_unix_s is not None:
        keys["replay_start_unix_s"] = replay_start_unix_s
    return keys


def free_ports(n: int) -> list[int]:
    """``n`` distinct TCP ports free on 127.0.0.1 now (bound together, then released for the daemons)."""
    sockets = []
    try:
        for _ in range(n):
            s = socket.socket()
            sockets.append(s)
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in sockets]
    finally:
        for s in sockets:
            s.close()


@dataclass(frozen=True)
class LoopbackPorts:
    """The four ports of one edge on 127.0.0.1, spelled as the edge binds them and as vehicles connect."""

    upload: int
    deltas: int
    snapshots: int
    http: int

    @classmethod
    def allocate(cls) -> LoopbackPorts:
        return cls(*free_ports(4))

    def vehicle_endpoints(self) -> dict:
        return {name: f"tcp://127.0.0.1:{getattr(self, name)}" for name in ("upload", "deltas", "snapshots")}

    def edge_endpoints(self) -> dict:
        return {**self.vehicle_endpoints(), "stats_http": f"127.0.0.1:{self.http}"}

    @property
    def stats_url(self) -> str:
        return f"http://127.0.0.1:{self.http}/stats"


# ------------------------------------------------------------------------------------------ waiting


def wait_until(predicate: Callable[[], T], timeout_s: float, what: str, interval_s: float = 0.05,
               context: Callable[[], str] | None = None) -> T:
    """Poll ``predicate`` until it returns something truthy (returned) or ``timeout_s`` passes: then a
    ``TimeoutError`` naming ``what`` was waited for, with ``context()`` (a log, the last stats) appended."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            detail = context() if context is not None else ""
            raise TimeoutError(f"timed out after {timeout_s:g} s waiting for {what}" + (f"\n{detail}" if detail else ""))
        time.sleep(interval_s)


def edge_stats(url: str, timeout_s: float = 2.0) -> dict | None:
    """The edge's ``GET /stats``, or None while it does not answer."""
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as response:
            return json.loads(response.read())
    except (OSError, ValueError):
        return None


# ------------------------------------------------------------------------------------------ one daemon


@dataclass(frozen=True)
class Notification:
    t_s: float  # time.monotonic() when it was read
    text: str  # one sd_notify datagram ("READY=1", "STATUS=...", "WATCHDOG=1", ...)

    def has(self, line: str) -> bool:
        return line in self.text.split("\n")


class _NotifySocket:
    """The daemon's NOTIFY_SOCKET: a datagram socket read by a thread into ``notes`` (so a chatty daemon
    never blocks on a full socket)."""

    def __init__(self):
        self._dir = tempfile.mkdtemp(prefix="lm-notify-")  # short: AF_UNIX paths are limited to 107 bytes
        self.path = os.path.join(self._dir, "n")
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.bind(self.path)
        self._sock.settimeout(0.05)
        self.notes: list[Notification] = []
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._read, name="notify-reader", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while True:
            try:
                data = self._sock.recv(4096)
            except TimeoutError:
                if self._closing.is_set():
                    return  # nothing left unread: the daemon has gone and its last datagrams are in
                continue
            except OSError:
                return
            self.notes.append(Notification(time.monotonic(), data.decode(errors="replace")))

    def close(self) -> None:
        if self._closing.is_set():
            return
        self._closing.set()
        self._thread.join(5)
        self._sock.close()
        shutil.rmtree(self._dir, ignore_errors=True)


class Daemon:
    """A started daemon: its process, log, sd_notify messages, and bounded waits on it."""

    def __init__(self, spec: DaemonSpec, name: str, config_path: Path, log_path: Path, stdout_path: Path | None,
                 proc: subprocess.Popen, notify: _NotifySocket):
        self.spec, self.name, self.config_path, self.log_path = spec, name, config_path, log_path
        self.stdout_path = stdout_path
        self.proc = proc
        self._notify = notify
        self.ready_at_s: float | None = None  # time.monotonic() of READY=1

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def returncode(self) -> int | None:
        return self.proc.poll()

    @property
    def running(self) -> bool:
        return self.proc.poll() is None

    @property
    def notes(self) -> list[Notification]:
        return self._notify.notes

    def log(self, tail_chars: int | None = None) -> str:
        """Its stderr (and stdout, unless started with ``split_stdout``) so far."""
        try:
            text = self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""
        return text if tail_chars is None else text[-tail_chars:]

    def stdout(self) -> str:
        return (self.stdout_path or self.log_path).read_text(errors="replace")

    def _exited(self, what: str) -> RuntimeError:
        return RuntimeError(f"{self.name} exited with {self.proc.returncode} before {what}; "
                            f"its log {self.log_path}:\n{self.log(6000)}")

    def wait_for(self, predicate: Callable[[], T], timeout_s: float, what: str, interval_s: float = 0.05) -> T:
        """``wait_until`` while this daemon runs: it fails at once, with the log, if the daemon exits first."""
        def check():
            value = predicate()
            if not value and not self.running:
                value = predicate()  # what it did just before exiting counts
                if not value:
                    raise self._exited(what)
            return value
        return wait_until(check, timeout_s, what, interval_s, context=lambda: f"{self.name}'s log:\n{self.log(6000)}")

    def wait_ready(self, timeout_s: float | None = None) -> Daemon:
        """Until it sends READY=1 (``spec.ready_when``), at most ``timeout_s`` (default ``spec.ready_timeout_s``)."""
        def ready():
            for note in self.notes:
                if note.has("READY=1"):
                    return note
            return None
        note = self.wait_for(ready, self.spec.ready_timeout_s if timeout_s is None else timeout_s,
                             f"{self.name} to be ready ({self.spec.ready_when}: READY=1)")
        self.ready_at_s = note.t_s
        return self

    def wait(self, timeout_s: float) -> int:
        """Until it exits by itself: its exit code; a ``TimeoutError`` (it is left running) after ``timeout_s``."""
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            raise TimeoutError(f"{self.name} still running after {timeout_s:g} s; its log:\n{self.log(6000)}") from None

    def send_signal(self, signum: int) -> None:
        """To the daemon's own process only (what it does with its children is its business)."""
        if self.running:
            self.proc.send_signal(signum)

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> int:
        """SIGTERM, up to ``timeout_s`` for it to exit, then SIGKILL of its whole group; the exit code
        (negative: the signal that ended it)."""
        if self.running:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self._kill_group()
                self.proc.wait(STOP_TIMEOUT_S)
        self.close()
        return self.proc.returncode

    def kill(self) -> int:
        """SIGKILL of its whole group (the edge's workers with it), as a crash or an OOM kill would."""
        self._kill_group()
        self.proc.wait(STOP_TIMEOUT_S)
        return self.proc.returncode

    def _kill_group(self) -> None:
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass  # nothing of the group is left

    def close(self) -> None:
        """After it exited: kill what it left of its group (an orphaned worker), stop reading notifications."""
        if self.running:
            raise RuntimeError(f"{self.name} is still running: stop() it")
        self._kill_group()
        self._notify.close()


def _child_env(notify_path: str, env: Mapping[str, str] | None) -> dict:
    # Not the caller's systemd socket or watchdog: the daemon reports to us (the caller's ``env`` may ask for
    # a watchdog); its imports from this tree; its log lines as they happen.
    base = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}
    path = [str(ROOT), *[p for p in base.get("PYTHONPATH", "").split(os.pathsep) if p and p != str(ROOT)]]
    return {**base, "PYTHONPATH": os.pathsep.join(path), "PYTHONUNBUFFERED": "1", "NOTIFY_SOCKET": notify_path,
            **(env or {})}


def start_daemon(spec: DaemonSpec, config_path: Path, log_path: Path, *, name: str | None = None,
                 stdout_path: Path | None = None, extra_args: Sequence[str] = (), python_flags: Sequence[str] = (),
                 env: Mapping[str, str] | None = None, cwd: Path | None = None) -> Daemon:
    """Start ``spec``'s daemon on a written configuration; stderr (and stdout, unless ``stdout_path``) to
    ``log_path``. Prefer ``Supervisor.start``, which also stops it."""
    notify = _NotifySocket()
    cmd = [sys.executable, *python_flags, "-m", spec.module, "--config", str(config_path), *extra_args]
    try:
        with contextlib.ExitStack() as files:  # the child has its own copies: ours close once it started
            log_file = files.enter_context(open(log_path, "wb"))
            out_file = files.enter_context(open(stdout_path, "wb")) if stdout_path is not None else log_file
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=out_file, stderr=log_file,
                                    env=_child_env(notify.path, env), cwd=cwd, process_group=0)
    except BaseException:
        notify.close()
        raise
    return Daemon(spec, name or spec.name, Path(config_path), Path(log_path), stdout_path, proc, notify)


# ------------------------------------------------------------------------------------------ many daemons


class Supervisor:
    """Starts daemons with their files in ``workdir`` and, on leaving its ``with`` block (a failed test
    included), stops every one still running, the last started first."""

    def __init__(self, workdir: Path | str, stop_timeout_s: float = STOP_TIMEOUT_S):
        self.workdir = Path(workdir)
        self.stop_timeout_s = stop_timeout_s
        self.daemons: list[Daemon] = []

    def __enter__(self) -> Supervisor:
        return self

    def __exit__(self, *exc) -> None:
        self.stop_all()

    def start(self, spec: DaemonSpec, config: Path | Mapping | BaseModel, *, name: str | None = None,
              split_stdout: bool = False, extra_args: Sequence[str] = (), python_flags: Sequence[str] = (),
              env: Mapping[str, str] | None = None, cwd: Path | None = None) -> Daemon:
        """Start one daemon: ``config`` a written file, or a mapping or model written (validated) to
        ``NAME.yaml``; its log ``NAME.log`` (``NAME.2.log``, ... for a second run of one name), stdout in
        ``NAME.out`` with ``split_stdout``."""
        name = name or spec.name
        self.workdir.mkdir(parents=True, exist_ok=True)
        config_path = config if isinstance(config, Path) else write_config(spec, config, self.workdir / f"{name}.yaml")
        runs = sum(d.name == name for d in self.daemons)
        stem = name if runs == 0 else f"{name}.{runs + 1}"
        daemon = start_daemon(spec, config_path, self.workdir / f"{stem}.log", name=name,
                              stdout_path=self.workdir / f"{stem}.out" if split_stdout else None,
                              extra_args=extra_args, python_flags=python_flags, env=env, cwd=cwd)
        self.daemons.append(daemon)
        return daemon

    def stop_all(self) -> dict[str, int]:
        """Stop every daemon (vehicles before the edge they talk to): exit code by name."""
        codes = {}
        errors = []
        for daemon in reversed(self.daemons):
            try:
                codes[daemon.name] = daemon.stop(self.stop_timeout_s)
            except Exception as exc:  # one that will not stop must not keep the others running
                errors.append(f"{daemon.name}: {exc}")
        if errors:
            raise RuntimeError("could not stop: " + "; ".join(errors))
        return codes
