"""The runtime with real processes on loopback: the real ``livemap-edge`` and ``livemap-vehicle`` daemons
replaying a generated trace. Every wait is bounded and every process is killed in a finaliser."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
import urllib.request
from collections import Counter
from pathlib import Path

import msgpack
import numpy as np
import pytest
import yaml
import zmq

from livemap import wire
from tools.demo import free_ports
from livemap.config import GeneratorConfig
from livemap.trace import open_trace

WAIT_S = 60.0


class Runtime:
    """One edge and its vehicles, as subprocesses with configuration files in ``root``."""

    def __init__(self, root: Path, trace: Path, features: str = "orb"):
        self.root, self.trace, self.features = root, trace, features
        self.ports = dict(zip(("upload", "deltas", "snapshots", "http"), free_ports(4)))
        self.edge: subprocess.Popen | None = None
        self.vehicles: dict[str, subprocess.Popen] = {}

    def endpoints(self) -> dict:
        return {k: f"tcp://127.0.0.1:{self.ports[k]}" for k in ("upload", "deltas", "snapshots")}

    def start_edge(self, **extra) -> None:
        config = {"endpoints": {**self.endpoints(), "stats_http": f"127.0.0.1:{self.ports['http']}"},
                  "workers": 2, "data_plane": {"detector": "oracle", "features": self.features,
                                               "oracle_trace": str(self.trace)}, **extra}
        path = self.root / "edge.yaml"
        path.write_text(yaml.safe_dump(config))
        self.edge = subprocess.Popen([sys.executable, "-m", "edge_server", "--config", str(path)],
                                     stdout=open(self.root / "edge.log", "a"), stderr=subprocess.STDOUT)
        limit = time.monotonic() + WAIT_S
        while self.stats() is None:
            assert self.edge.poll() is None, (self.root / "edge.log").read_text()
            assert time.monotonic() < limit, "the edge did not come up"
            time.sleep(0.1)

    def stop_edge(self, sig=signal.SIGTERM) -> None:
        self.edge.send_signal(sig)
        self.edge.wait(timeout=WAIT_S)

    def start_vehicle(self, vid: str, **extra) -> Path:
        records = self.root / f"{vid}.jsonl"
        config = {"vehicle_id": vid, "source": {"type": "trace", "path": str(self.trace)}, "records": str(records),
                  "endpoints": self.endpoints(), "data_plane": {"detector": "oracle", "features": self.features},
                  **extra}
        path = self.root / f"{vid}.yaml"
        path.write_text(yaml.safe_dump(config))
        self.vehicles[vid] = subprocess.Popen([sys.executable, "-m", "vehicle_agent", "--config", str(path)],
                                              stdout=open(self.root / f"{vid}.log", "a"), stderr=subprocess.STDOUT)
        return records

    def wait_vehicles(self) -> None:
        for vid, proc in self.vehicles.items():
            assert proc.wait(timeout=WAIT_S) == 0, (self.root / f"{vid}.log").read_text()[-3000:]

    def stats(self) -> dict | None:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{self.ports['http']}/stats", timeout=1) as r:
                return json.loads(r.read())
        except OSError:
            return None

    def close(self) -> None:
        for proc in [*self.vehicles.values(), self.edge]:
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)


def records(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


@pytest.fixture(scope="module")
def long_trace(tmp_path_factory) -> Path:
    from tools.citygen.generate import generate_trace

    out = tmp_path_factory.mktemp("runtime") / "trace"
    generate_trace(GeneratorConfig(vehicles=1, background_vehicles=20, pedestrians=30, seconds=6.0, fps=5.0, seed=202,
                                   warmup_s=10.0), out, progress=False)
    return out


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


def test_edge_killed_and_restarted_mid_run(tmp_path, long_trace):
    rt = Runtime(tmp_path, long_trace, features="none")
    try:
        rt.start_edge()
        out = rt.start_vehicle("cav_0", partition=3, replay="realtime", edge_timeout_s=0.8, heartbeat_s=0.2)
        time.sleep(2.0)
        rt.stop_edge(signal.SIGKILL)
        time.sleep(1.5)
        rt.start_edge()  # a new epoch: the vehicle must resynchronise from a snapshot
        rt.wait_vehicles()
        rows = records(out)
        frames = len(open_trace(long_trace).frame_records("cav_0"))
        assert sorted(r["index"] for r in rows) == list(range(frames)), "every frame exactly once"
        statuses = [r["status"] for r in rows]
        assert statuses[0] == "applied" and statuses[-1] == "applied"
        assert "local" in statuses  # it went on by itself while the edge was away
        assert set(statuses) <= {"applied", "local", "lost", "dropped", "skipped"}
        first_local = statuses.index("local")
        assert "applied" in statuses[first_local:], "it came back to the edge"
        assert rt.stats()["frames_applied"] > 0
    finally:
        rt.close()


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
        time.sleep(1.0)
        sent = Counter()
        for name, frames in _malformed(good, max_bytes).items():
            for _ in range(3):
                attacker.send_multipart(frames)
                sent[name] += 1
                time.sleep(0.05)
        rt.wait_vehicles()
        stats = rt.stats()
        rejected = stats["messages_rejected"]
        assert sum(rejected.values()) >= sum(sent.values()) - 3  # every malformed message counted (random: any reason)
        for reason in ("bad_protocol", "truncated", "bad_lz4", "oversized", "bad_dtype", "bad_shape"):
            assert rejected.get(reason, 0) >= 3, (reason, rejected)
        rows = records(out)
        assert len(rows) == len(open_trace(long_trace).frame_records("cav_0"))
        assert sum(r["status"] == "applied" for r in rows) >= len(rows) - 2, Counter(r["status"] for r in rows)
        assert rt.edge.poll() is None  # the edge never fell over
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
