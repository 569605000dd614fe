"""Hardening of the real ``livemap-edge`` (issue 21; ``tests.test_edge_server``'s helpers): a y = 1 flood from one
client, decompression bombs, a SIGSTOPped worker, a snapshot of 50,000 objects, a flood of snapshot requests and
the worker folder under ``RUNTIME_DIRECTORY``. Each failed on the code before the fix."""

from __future__ import annotations

import collections
import os
import signal
import threading
import time

import numpy as np
import pytest
import zmq

from livemap import wire
from livemap.config import MapConfig
from livemap.map import LocalMapReplica
from livemap.pipeline import Intermediate
from tests.test_edge_server import (VEHICLE, WAIT_S, Client, fixed_plane, make_frame, recv_msg, recv_results,
                                    start_edge, stop_edge)
from tools.processes import wait_until
from vehicle_agent.sync import ReplicaSync

HEAVY_BOXES = 50  # a y = 1 frame with this many boxes keeps a worker busy for 20 ms or more


def rss_kb(pid: int, key: str = "VmRSS") -> int:
    with open(f"/proc/{pid}/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith(key + ":"))


def honest_run(c: Client, dealer: zmq.Socket, frames: int, y: int = 1, fps: float = 10.0,
               t0_s: float = 0.0) -> dict[str, dict]:
    """A vehicle's uploads at ``fps`` (one box each, stamped from ``t0_s`` on), every result collected."""
    results: dict[str, dict] = {}
    sent = []
    start = time.monotonic()
    for k in range(frames):
        while time.monotonic() < start + k / fps:
            if dealer.poll(5):
                msg = wire.decode(dealer.recv_multipart())
                if isinstance(msg, wire.Result):
                    results[msg.frame_id] = {"status": msg.status, "reason": msg.reason}
        sent.append(c.upload(dealer, make_frame(1000 + k, t_s=t0_s + k / fps), y)[0])
    results.update(recv_results(dealer, len(set(sent) - set(results))) if set(sent) - set(results) else {})
    return {f: results[f] for f in sent}


def test_under_a_y1_flood_from_one_client_an_honest_vehicle_keeps_90_percent_of_its_frames(tmp_path):
    # 2 s: on this shared two-core machine the flood's heavy frames take a worker hundreds of ms each, and the
    # honest vehicle's frame may wait behind one (with 1 s: 30/30 applied alone, 17/30 while the machine was busy)
    edge = start_edge(tmp_path, workers=2, deadline_s=2.0)
    c = Client()
    stop = threading.Event()
    heavy = fixed_plane(n_boxes=HEAVY_BOXES)
    # the attacker stamps its frames far in the future, so none of them is ever stale on arrival
    flood = [wire.encode(wire.Upload(k, heavy.vehicle_stages(make_frame(k, vehicle="flood"), 1),
                                     sent_unix_s=time.time() + 1e6)) for k in range(200)]
    sent = collections.Counter()

    def flooder():
        ctx = zmq.Context()
        s = ctx.socket(zmq.DEALER)
        s.setsockopt(zmq.LINGER, 0)
        s.setsockopt(zmq.IDENTITY, b"flood")
        s.connect(edge.upload)
        try:
            k = 0
            while not stop.is_set():
                try:
                    s.send_multipart(flood[k % len(flood)], flags=zmq.NOBLOCK)
                    sent["flood"] += 1
                except zmq.Again:
                    time.sleep(0.001)
                k += 1
                while s.poll(0):
                    s.recv_multipart()
        finally:
            s.close(linger=0)
            ctx.term()

    thread = threading.Thread(target=flooder, daemon=True)
    try:
        dealer = c.socket(zmq.DEALER, edge.upload, VEHICLE.encode())
        thread.start()
        wait_until(lambda: sent["flood"] > 500, WAIT_S, "the flood to start")
        results = honest_run(c, dealer, 30)
        applied = sum(r["status"] == "applied" for r in results.values())
        stats = edge.stats()
        fates = collections.Counter((r["status"], r["reason"]) for r in results.values())
        print(f"honest vehicle under a y=1 flood: {applied}/30 applied {dict(fates)}; flood: {sent['flood']} sent, "
              f"{stats['vehicles']['flood']['applied']} applied, {stats['frames_dropped']}")
        assert applied >= 27, (fates, stats)
        assert stats["vehicles"]["flood"]["frames"] > 500 and stats["frames_dropped"]["rate_limited"] > 0
    finally:
        stop.set()
        thread.join(10)
        c.close()
        stop_edge(edge)


def bomb(seq: int, vehicle: str) -> list[bytes]:
    """A valid y = 0 upload of 1500 x 2000 zeros: about 15 MB decompressed, a few tens of kB on the wire."""
    h, w = 1500, 2000
    arrays = {"color": np.zeros((h, w, 3), np.uint8), "depth_mm": np.zeros((h, w), np.uint16),
              "cam_to_world": np.eye(4), "intrinsics": np.array([1000.0, 1000.0, w / 2, h / 2, w, h])}
    header = {"frame_id": f"{vehicle}:{seq}", "vehicle_id": vehicle, "index": seq, "t_s": 0.1 * seq, "y": 0}
    return wire.encode(wire.Upload(seq, Intermediate(header, arrays), sent_unix_s=time.time() + 1e6))


def test_edge_memory_stays_bounded_under_100_decompression_bombs(tmp_path):
    edge = start_edge(tmp_path, workers=1, deadline_s=30.0, max_message_bytes=1 << 20)
    c = Client()
    try:
        bombers = [c.socket(zmq.DEALER, edge.upload, f"b{i}".encode()) for i in range(4)]
        messages = [bomb(k, f"b{k % 4}") for k in range(100)]
        assert sum(len(f) for f in messages[0]) < 100_000
        before = rss_kb(edge.proc.pid)
        for k, frames in enumerate(messages):
            bombers[k % 4].send_multipart(frames)
        stats = edge.wait_stats(lambda s: s["frames_received"] == 100 and s["frames_in_progress"] == 0,
                                "every bomb answered")
        peak = rss_kb(edge.proc.pid, "VmHWM")
        print(f"100 bombs ({sum(len(f) for f in messages[0])} B each on the wire, 15 MB decompressed): edge RSS "
              f"{before / 1024:.0f} MiB before, peak {peak / 1024:.0f} MiB; {stats['frames_dropped']}")
        # held compressed: the queue's 100 bombs are a few MB; one is decompressed at a time on receipt (15 MB)
        assert peak - before < 150_000, (before, peak, stats["frames_dropped"])
        assert edge.proc.poll() is None
    finally:
        c.close()
        stop_edge(edge)


def test_map_updates_go_on_while_a_worker_is_stopped(tmp_path):
    edge = start_edge(tmp_path, workers=2, deadline_s=1.0)
    c = Client()
    stopped = edge.stats()["workers"]["0"]["pid"]
    os.kill(stopped, signal.SIGSTOP)
    try:
        dealer = c.socket(zmq.DEALER, edge.upload, VEHICLE.encode())
        results = honest_run(c, dealer, 30)
        fates = collections.Counter((r["status"], r["reason"]) for r in results.values())
        # the frames handed to the stopped worker (one, or two: it takes two at most) are dropped after
        # limits.worker_timeout_s (1 s); every other one is applied
        print(f"one of two workers SIGSTOPped: {dict(fates)}")
        timeouts = fates[("dropped", "worker_timeout")]
        assert 1 <= timeouts <= 2 and fates[("applied", None)] == 30 - timeouts, fates
    finally:
        os.kill(stopped, signal.SIGCONT)
        c.close()
        stop_edge(edge)


def grid_upload(seq: int, centre_x: float) -> list[bytes]:
    """1,000 cars 3 m apart around the pose (centre_x, 0, 0), within 80 m of it, all at t = 1 s."""
    gx, gy = np.meshgrid(np.arange(40) * 3.0 - 58.5, np.arange(25) * 3.0 - 36.0)
    pos = np.stack([gx.ravel() + centre_x, gy.ravel(), np.zeros(1000)], axis=1).astype(np.float32)
    header = {"frame_id": f"{VEHICLE}:{seq}", "vehicle_id": VEHICLE, "index": seq, "t_s": 1.0, "y": 3,
              "invalid_depth": 0}
    arrays = {"boxes": np.tile(np.array([[1, 1, 5, 5]], np.float32), (1000, 1)), "class_ids": np.full(1000, 2, np.int32),
              "confidences": np.full(1000, 0.9, np.float32), "positions": pos}
    return wire.encode(wire.Upload(seq, Intermediate(header, arrays), pose_m=(centre_x, 0.0, 0.0)))


def test_a_vehicle_resynchronises_from_a_snapshot_of_50000_objects(tmp_path):
    edge = start_edge(tmp_path, workers=1, deadline_s=30.0, max_message_bytes=1 << 20)
    c = Client()
    try:
        dealer = c.socket(zmq.DEALER, edge.upload, VEHICLE.encode())
        for k in range(50):
            dealer.send_multipart(grid_upload(k + 1, 1000.0 * k))
        results = recv_results(dealer, 50, timeout_s=120.0)
        assert all(r["status"] == "applied" for r in results.values()), results
        stats = edge.wait_stats(lambda s: s["map"]["objects"] == 50_000, "50,000 objects")
        snap = c.socket(zmq.DEALER, edge.snapshots, b"v9")
        snap.send_multipart(wire.encode(wire.SnapshotRequest("v9", 1)))
        sync = ReplicaSync(LocalMapReplica(MapConfig()), "v9", 3.0, collections.Counter())
        sync.request()
        loaded = False
        t0 = time.monotonic()
        deadline = time.monotonic() + 60.0
        while not loaded and time.monotonic() < deadline:
            loaded = sync.on_snapshot(recv_msg(snap, wire.SnapshotMessage, 60.0), 0)[0]
        print(f"snapshot of 50,000 objects: {sync.counters['snapshot_chunks']} chunks, loaded in "
              f"{time.monotonic() - t0:.2f} s")
        assert loaded and sync.replica.version == stats["map"]["version"] == 50
        assert len(sync.replica.states) == 50_000 and sync.counters["snapshot_chunks"] == 25
    finally:
        c.close()
        stop_edge(edge)


def test_a_flood_of_snapshot_requests_does_not_hold_up_honest_frames(tmp_path):
    edge = start_edge(tmp_path, workers=1, deadline_s=1.0, max_message_bytes=1 << 20)
    c = Client()
    try:
        dealer = c.socket(zmq.DEALER, edge.upload, VEHICLE.encode())
        for k in range(5):  # a map of 5,000 objects
            dealer.send_multipart(grid_upload(k + 1, 1000.0 * k))
        recv_results(dealer, 5, timeout_s=60.0)
        attacker = c.socket(zmq.DEALER, edge.snapshots, b"snoop")
        request = wire.encode(wire.SnapshotRequest("snoop", 1))
        for _ in range(3000):
            attacker.send_multipart(request)
        results = honest_run(c, dealer, 20, y=3, t0_s=1.0)
        assert sum(r["status"] == "applied" for r in results.values()) == 20, results
        stats = edge.stats()
        print(f"3,000 snapshot requests: {stats['counters'].get('snapshots_served', 0)} served, "
              f"{stats['messages_rejected'].get('snapshot_rate_limited', 0)} refused; honest "
              f"{sum(r['status'] == 'applied' for r in results.values())}/20 applied")
        assert stats["messages_rejected"].get("snapshot_rate_limited", 0) > 2000, stats["messages_rejected"]
    finally:
        c.close()
        stop_edge(edge)


def test_the_worker_folder_lives_under_the_runtime_directory_and_is_emptied_at_start(tmp_path):
    from tools.processes import EDGE, LoopbackPorts, Supervisor

    runtime = tmp_path / "run"
    (runtime / "workers").mkdir(parents=True)
    (runtime / "workers" / "left-by-a-killed-edge").write_text("x")
    ports = LoopbackPorts.allocate()
    supervisor = Supervisor(tmp_path)
    try:
        daemon = supervisor.start(EDGE, {"endpoints": ports.edge_endpoints(), "workers": 1},
                                  env={"RUNTIME_DIRECTORY": str(runtime)})
        daemon.wait_ready(60.0)
        assert sorted(p.name for p in (runtime / "workers").iterdir()) == ["workers"]  # the ipc socket only
        daemon.proc.kill()
        daemon.proc.wait(10)
        assert (runtime / "workers" / "workers").exists()  # a SIGKILLed edge leaves it behind ...
        daemon = supervisor.start(EDGE, {"endpoints": ports.edge_endpoints(), "workers": 1},
                                  env={"RUNTIME_DIRECTORY": str(runtime)})
        daemon.wait_ready(60.0)  # ... and the next one starts clean
        assert sorted(p.name for p in (runtime / "workers").iterdir()) == ["workers"]
    finally:
        supervisor.stop_all()
