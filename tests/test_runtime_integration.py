"""The runtime with real processes on loopback: the real ``livemap-edge`` and ``livemap-vehicle`` daemons
replaying a generated trace, started through ``tools.processes``. Every wait is on a condition with a
bound (records written, the edge's /stats), never on the clock, and every daemon is stopped in a finaliser."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import threading
from collections import Counter
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zmq

from livemap import wire
from livemap.config import GeneratorConfig
from livemap.trace import open_trace
from tools.processes import EDGE, VEHICLE, Daemon, LoopbackPorts, Supervisor, edge_stats, trace_source, wait_until

WAIT_S = 60.0


class Runtime:
    """One edge and its vehicles, as daemons with their configuration files and logs in ``root``."""

    def __init__(self, root: Path, trace: Path, features: str = "orb"):
        self.root, self.trace, self.features = root, trace, features
        self.ports = LoopbackPorts.allocate()
        self.supervisor = Supervisor(root)
        self.edge: Daemon | None = None
        self.vehicles: dict[str, Daemon] = {}

    def endpoints(self) -> dict:
        return self.ports.vehicle_endpoints()

    def start_edge(self, ready: bool = True, **extra) -> None:
        """``ready``: return once it is ready (else call ``self.edge.wait_ready``)."""
        config = {"endpoints": self.ports.edge_endpoints(), "workers": 2,
                  "data_plane": {"detector": "oracle", "features": self.features, "oracle_trace": str(self.trace)},
                  **extra}
        self.edge = self.supervisor.start(EDGE, config)
        if ready:
            self.edge.wait_ready(WAIT_S)

    def stop_edge(self, sig=signal.SIGTERM) -> None:
        self.edge.send_signal(sig)
        self.edge.wait(WAIT_S)

    def start_vehicle(self, vid: str, replay: str | None = None, **extra) -> Path:
        records = self.root / f"{vid}.jsonl"
        config = {"vehicle_id": vid, **trace_source(self.trace, replay=replay), "records": str(records),
                  "endpoints": self.endpoints(), "data_plane": {"detector": "oracle", "features": self.features},
                  **extra}
        self.vehicles[vid] = self.supervisor.start(VEHICLE, config, name=vid)
        return records

    def wait_vehicles(self) -> None:
        for vid, vehicle in self.vehicles.items():
            assert vehicle.wait(WAIT_S) == 0, vehicle.log(3000)

    def stats(self) -> dict | None:
        return edge_stats(self.ports.stats_url)

    def close(self) -> None:
        self.supervisor.stop_all()


def records(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


@pytest.fixture(scope="module")
def long_trace(tmp_path_factory) -> Path:
    from tools.citygen.generate import generate_trace

    out = tmp_path_factory.mktemp("runtime") / "trace"
    generate_trace(GeneratorConfig(vehicles=1, background_vehicles=20, pedestrians=30, seconds=6.0, fps=5.0, seed=202,
                                   warmup_s=10.0), out, progress=False)
    return out


@pytest.fixture(scope="module")
def slow_trace(tmp_path_factory) -> Path:
    """12 frames a second apart: a realtime replay long enough for a vehicle to lose its edge, go on alone,
    and find the edge again (its timeouts and zmq's reconnect backoff take a few seconds)."""
    from tools.citygen.generate import generate_trace

    out = tmp_path_factory.mktemp("runtime") / "slow"
    generate_trace(GeneratorConfig(vehicles=1, background_vehicles=20, pedestrians=30, seconds=12.0, fps=1.0, seed=202,
                                   warmup_s=10.0), out, progress=False)
    return out


class Gate:
    """A TCP forwarder a vehicle connects to instead of the edge: what is behind its three addresses can
    change (``forward_to``) while the vehicle keeps them, as when an edge restarts behind a stable address."""

    NAMES = ("upload", "deltas", "snapshots")

    def __init__(self):
        self._listeners = {name: socket.create_server(("127.0.0.1", 0)) for name in self.NAMES}
        self._target: LoopbackPorts | None = None
        self._connections: list[socket.socket] = []
        self._lock = threading.Lock()
        self._closed = threading.Event()
        for name, listener in self._listeners.items():
            listener.settimeout(0.1)
            threading.Thread(target=self._accept, args=(name, listener), daemon=True).start()

    def endpoints(self) -> dict:
        return {name: f"tcp://127.0.0.1:{s.getsockname()[1]}" for name, s in self._listeners.items()}

    def forward_to(self, edge: LoopbackPorts | None) -> None:
        """Cut every connection; new ones go to ``edge`` (None: accepted and closed at once, like no edge)."""
        with self._lock:
            self._target = edge
            connections, self._connections = self._connections, []
        for s in connections:
            _shut(s)

    def close(self) -> None:
        self._closed.set()
        self.forward_to(None)
        for s in self._listeners.values():
            s.close()

    def _accept(self, name: str, listener: socket.socket) -> None:
        while not self._closed.is_set():
            try:
                client, _ = listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            client.settimeout(None)
            with self._lock:  # not to an edge that forward_to has just replaced
                try:
                    if self._target is None:
                        raise ConnectionRefusedError
                    upstream = socket.create_connection(("127.0.0.1", getattr(self._target, name)), timeout=2.0)
                except OSError:
                    _shut(client)
                    continue
                upstream.settimeout(None)
                self._connections += [client, upstream]
            for src, dst in ((client, upstream), (upstream, client)):
                threading.Thread(target=_pump, args=(src, dst), daemon=True).start()


def _pump(src: socket.socket, dst: socket.socket) -> None:
    try:
        while data := src.recv(65536):
            dst.sendall(data)
    except OSError:
        pass
    finally:  # one side gone (the edge killed, the gate switched): the other goes too, as over a real link
        _shut(src)
        _shut(dst)


def _shut(s: socket.socket) -> None:
    try:
        s.shutdown(socket.SHUT_RDWR)  # wakes a thread blocked in recv on it, which close alone may not
    except OSError:
        pass
    s.close()


def records_so_far(path: Path) -> list[dict]:
    """What a running vehicle has recorded (complete lines only: it may be writing the next)."""
    text = path.read_text() if path.exists() else ""
    return [json.loads(line) for line in text.split("\n")[:-1] if line.strip()]


@pytest.fixture
def runtime(tmp_path, small_trace):
    rt = Runtime(tmp_path, small_trace)
    yield rt
    rt.close()


@pytest.mark.parametrize("y", [0, 1, 2, 3, 4])
def test_every_partition_builds_the_map(runtime, y):
    runtime.start_edge()
    trace = open_trace(runtime.trace)
    outputs = {vid: runtime.start_vehicle(vid, partition=y, replay="fast") for vid in trace.vehicles}
    runtime.wait_vehicles()
    stats = runtime.stats()
    expected = sum(len(trace.frame_records(v)) for v in trace.vehicles)
    assert stats["frames_received"] == expected and stats["frames_applied"] == expected, stats
    assert stats["map"]["objects"] > 3
    for vid, path in outputs.items():
        rows = records(path)
        assert len(rows) == len(trace.frame_records(vid)) and {r["status"] for r in rows} == {"applied"}
        assert all(r["y"] == y and r["latency_ms"] > 0 for r in rows)
    runtime.stop_edge()
    assert runtime.edge.returncode == 0


def test_edge_killed_and_restarted_mid_run(tmp_path, slow_trace):
    """The edge is SIGKILLed mid-run and a new edge (a new epoch, an empty map) takes over its addresses. The
    new one is started beforehand behind a forwarder, so no step depends on how long an edge takes to start
    on a loaded machine; each step waits on what the vehicle has recorded."""
    first = Runtime(tmp_path / "first", slow_trace, features="none")
    second = Runtime(tmp_path / "second", slow_trace, features="none")
    gate = Gate()
    try:
        first.start_edge(ready=False)
        second.start_edge(ready=False)
        first.edge.wait_ready(WAIT_S)
        second.edge.wait_ready(WAIT_S)
        gate.forward_to(first.ports)
        out = first.start_vehicle("cav_0", partition=3, replay="realtime", edge_timeout_s=2.0, heartbeat_s=0.2,
                                  endpoints=gate.endpoints())
        vehicle = first.vehicles["cav_0"]
        vehicle.wait_for(lambda: any(r["status"] == "applied" for r in records_so_far(out)), WAIT_S,
                         "a frame applied by the first edge")
        first.stop_edge(signal.SIGKILL)
        gate.forward_to(None)
        vehicle.wait_for(lambda: any(r["reason"] == "edge_down" for r in records_so_far(out)), WAIT_S,
                         "a frame processed locally once the vehicle took the edge for down")
        gate.forward_to(second.ports)  # the edge is back: a new epoch, the vehicle must resynchronise
        first.wait_vehicles()
        rows = records(out)
        frames = len(open_trace(slow_trace).frame_records("cav_0"))
        assert sorted(r["index"] for r in rows) == list(range(frames)), "every frame exactly once"
        statuses = [r["status"] for r in rows]
        assert statuses[0] == "applied" and statuses[-1] == "applied", statuses
        assert "local" in statuses  # it went on by itself while the edge was away
        assert set(statuses) <= {"applied", "local", "lost", "dropped", "skipped"}
        first_local = statuses.index("local")
        assert "applied" in statuses[first_local:], "it came back to the edge"
        assert second.stats()["frames_applied"] > 0
    finally:
        gate.close()
        first.close()
        second.close()


def _malformed(good: list[bytes], max_bytes: int) -> dict[str, list[bytes]]:
    header = msgpack.unpackb(good[2])
    bad_dtype = dict(header)
    bad_dtype["arrays"] = [[n, "complex128" if n == "positions" else d, s, c] for n, d, s, c in header["arrays"]]
    bad_shape = dict(header)
    positions_shape = next(spec[2] for spec in header["arrays"] if spec[0] == "positions")
    assert positions_shape != positions_shape[::-1], "pick a frame whose detections are not three"
    # The same number of values in the wrong layout: it decompresses, then fails the shape checks.
    bad_shape["arrays"] = [[n, d, s[::-1] if n == "positions" else s, c] for n, d, s, c in header["arrays"]]
    lz4_index = next(i for i, spec in enumerate(header["arrays"]) if spec[3] != "raw")
    bad_lz4 = list(good)
    bad_lz4[3 + lz4_index] = b"\xff" * len(good[3 + lz4_index])
    return {
        "bad_protocol": [b"LMAP/0", *good[1:]],
        "truncated": good[:-1],
        "bad_lz4": bad_lz4,
        "oversized": [*good[:3], *[b"\0" * (max_bytes // 4)] * 8],
        "bad_dtype": [good[0], good[1], msgpack.packb(bad_dtype), *good[3:]],
        "bad_shape": [good[0], good[1], msgpack.packb(bad_shape), *good[3:]],
        "random": [np.random.default_rng(0).bytes(64) for _ in range(3)],
    }


def test_malformed_messages_are_counted_while_a_good_vehicle_goes_on(tmp_path, long_trace):
    from livemap.detection import OracleDetector
    from livemap.pipeline import DataPlane, oracle_detect

    rt = Runtime(tmp_path, long_trace, features="none")
    max_bytes = 1 << 20
    ctx = zmq.Context.instance()
    attacker = ctx.socket(zmq.DEALER)
    attacker.setsockopt(zmq.LINGER, 0)
    attacker.setsockopt(zmq.IDENTITY, b"intruder")
    try:
        rt.start_edge(max_message_bytes=max_bytes)
        out = rt.start_vehicle("cav_0", partition=3, replay="realtime")
        attacker.connect(rt.endpoints()["upload"])
        frame = next(open_trace(long_trace).frames("cav_0"))
        inter = DataPlane(oracle_detect(OracleDetector())).vehicle_stages(frame, 3)
        inter.header["vehicle_id"] = "intruder"
        good = wire.encode(wire.Upload(1, inter))
        rt.vehicles["cav_0"].wait_for(lambda: any(r["status"] == "applied" for r in records_so_far(out)), WAIT_S,
                                      "the good vehicle's first frame applied")
        recorded_before_attack = len(records_so_far(out))
        sent = Counter()
        for name, frames in _malformed(good, max_bytes).items():
            for _ in range(3):
                attacker.send_multipart(frames)
                sent[name] += 1
        rt.wait_vehicles()
        stats = wait_until(lambda: (s := rt.stats()) and sum(s["messages_rejected"].values()) >= sum(sent.values()) - 3
                           and s, WAIT_S, "the edge to count the malformed messages", context=lambda: str(rt.stats()))
        rejected = stats["messages_rejected"]
        assert sum(rejected.values()) >= sum(sent.values()) - 3  # every malformed message counted (random: any reason)
        for reason in ("bad_protocol", "truncated", "bad_lz4", "oversized", "bad_dtype", "bad_shape"):
            assert rejected.get(reason, 0) >= 3, (reason, rejected)
        rows = records(out)
        assert len(rows) == len(open_trace(long_trace).frame_records("cav_0"))
        # A realtime vehicle on a loaded CPU skips the frames it cannot start in time; those never reach the edge.
        uploaded = [r for r in rows if r["status"] != "skipped"]
        assert sum(r["status"] == "applied" for r in uploaded) >= len(uploaded) - 2, Counter(r["status"] for r in rows)
        assert any(r["status"] == "applied" for r in rows[recorded_before_attack:]), "the good vehicle went on"
        assert rt.edge.running  # the edge never fell over
    finally:
        attacker.close()
        rt.close()


def test_demo_runs_and_reports(tmp_path):
    """`livemap demo`, as `make demo` runs it (shorter), in a fresh folder: it generates its trace."""
    result = subprocess.run([sys.executable, "-m", "tools.cli", "demo", "--vehicles", "2", "--seconds", "2",
                             "--json", str(tmp_path / "demo.json"), "--no-progress"], cwd=tmp_path,
                            capture_output=True, text=True, timeout=600,
                            env={**__import__("os").environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    assert result.returncode == 0, result.stderr[-3000:]
    summary = json.loads((tmp_path / "demo.json").read_text())
    assert [v["id"] for v in summary["vehicles"]] == ["cav_0", "cav_1"]
    for v in summary["vehicles"]:
        assert v["frames"] == 20 and v["latency_ms"]["p50"] > 0 and v["bytes_per_frame"] > 0
        assert set(v["latency_ms"]) == {"p50", "p95", "p99"}
    # With the shipped detector on a loaded 2-core machine a realtime vehicle skips a frame it cannot start
    # in time (how many depends on the load: throughput is bench/'s business), and the edge may drop a late
    # one; every frame still has exactly one outcome, none is lost, and each vehicle reaches the map.
    edge = summary["edge"]
    for v in summary["vehicles"]:
        assert set(v["status"]) <= {"applied", "dropped", "skipped"} and sum(v["status"].values()) == 20
        assert v["status"].get("applied", 0) >= 1
    sent = sum(v["status"].get("applied", 0) + v["status"].get("dropped", 0) for v in summary["vehicles"])
    assert edge["frames_received"] == sent
    assert edge["frames_applied"] + sum(edge["frames_dropped"].values()) == sent
    assert 0.0 <= summary["accuracy"]["detected_ratio"] <= 1.0 and summary["accuracy"]["mota"] is not None
    assert (tmp_path / "out/demo/latency_cdf.png").stat().st_size > 1000
    assert (tmp_path / "out/demo/top_view.png").stat().st_size > 1000
