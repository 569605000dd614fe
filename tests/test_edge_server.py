"""The edge daemon end to end: the real ``python -m edge_server`` on random loopback ports, driven by a tiny
client made of real ZeroMQ sockets (vehicle DEALER, SUB, snapshot DEALER) and ``GET /stats``.

Every socket is tracked and closed with linger=0, every wait is bounded, and every daemon is killed in a
fixture finaliser (``tools.processes`` starts and stops it), so a hang fails loudly instead of stalling the suite.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
import dataclasses
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np
import pytest
import yaml
import zmq

from livemap import wire
from livemap.control import ChannelQuality, Decision, VehicleReport
from livemap.detection import Detections
from livemap.geometry import Intrinsics
from livemap.pipeline import DataPlane, Intermediate
from livemap.trace import Frame, ObjectTruth, TraceWriter
from tools.processes import EDGE, Daemon, LoopbackPorts, Supervisor, wait_until

WAIT_S = 60.0  # the longest any single wait may take before the test fails (the edge took 20 s to start at load 30)
MAX_MESSAGE_BYTES = 256 * 1024
INTR = Intrinsics.from_horizontal_fov(64, 48, 60.0)
BOX = [20.0, 15.0, 40.0, 30.0]
CAR = 2  # CLASS_NAMES index
VEHICLE = "v0"


# ------------------------------------------------------------------------------------------ helpers


def make_frame(index: int, t_s: float | None = None, vehicle: str = VEHICLE) -> Frame:
    color = np.full((INTR.height, INTR.width, 3), 90, np.uint8)
    color[15:31, 20:41] = (200, 30, 30)
    depth = np.full((INTR.height, INTR.width), 10.0, np.float32)
    return Frame(vehicle, index, 0.1 * index if t_s is None else t_s, color, depth, INTR, np.eye(4))


def fixed_plane(n_boxes: int = 1) -> DataPlane:
    """A vehicle's data plane whose detector always finds the same boxes."""
    boxes = np.array([BOX] * n_boxes, np.float32)
    dets = Detections(boxes, np.full(n_boxes, CAR, np.int32), np.full(n_boxes, 0.9, np.float32))
    return DataPlane(lambda acq: dets)


def write_oracle_trace(path: Path, frames: int) -> Path:
    """A tiny trace the edge's oracle detector reads ground truth from (y = 0 uploads)."""
    car = ObjectTruth(7, "car", (0.0, 0.0, 10.0), (4.5, 1.8, 1.5), 0.0)
    with TraceWriter(path, {"scenario": "user", "fps": 10.0}) as writer:
        writer.add_vehicle(VEHICLE, INTR)
        for k in range(frames):
            f = make_frame(k)
            writer.add_step(k, f.t_s, [car])
            writer.add_frame(VEHICLE, k, f.t_s, f.color, f.depth_m, f.cam_to_world,
                             [{"id": 7, "bbox": BOX, "visible_fraction": 1.0, "pixels": 336}])
    return path


@dataclass
class Edge:
    daemon: Daemon
    ports: LoopbackPorts
    supervisor: Supervisor

    @property
    def proc(self) -> subprocess.Popen:
        return self.daemon.proc

    @property
    def upload(self) -> str:
        return self.ports.vehicle_endpoints()["upload"]

    @property
    def deltas(self) -> str:
        return self.ports.vehicle_endpoints()["deltas"]

    @property
    def snapshots(self) -> str:
        return self.ports.vehicle_endpoints()["snapshots"]

    def log(self) -> str:
        return self.daemon.log(6000)

    def stats(self, path: str = "/stats") -> dict:
        with urllib.request.urlopen(f"http://127.0.0.1:{self.ports.http}{path}", timeout=WAIT_S) as resp:
            return json.loads(resp.read())

    def wait_stats(self, predicate, what: str) -> dict:
        last = {}

        def satisfied():
            last["stats"] = stats = self.stats()
            return stats if predicate(stats) else None

        return wait_until(satisfied, WAIT_S, what, context=lambda: f"stats {json.dumps(last.get('stats'))}\n{self.log()}")


def start_edge(workdir: Path, watchdog_usec: int | None = None, **config) -> Edge:
    """The edge daemon on free loopback ports, ready (READY=1); ``stop_edge`` stops it."""
    ports = LoopbackPorts.allocate()
    supervisor = Supervisor(workdir)
    daemon = supervisor.start(EDGE, {"endpoints": ports.edge_endpoints(), "max_message_bytes": MAX_MESSAGE_BYTES,
                                     **config},
                              env={"WATCHDOG_USEC": str(watchdog_usec)} if watchdog_usec else None)
    try:
        daemon.wait_ready(60.0)
    except BaseException:
        supervisor.stop_all()
        raise
    return Edge(daemon, ports, supervisor)


def stop_edge(edge: Edge) -> None:
    """SIGTERM, then SIGKILL if it does not go within 10 s (the SIGTERM test checks the clean path)."""
    edge.supervisor.stop_all()


class Client:
    """Real ZeroMQ sockets, all tracked and closed with linger=0."""

    def __init__(self):
        self.ctx = zmq.Context()
        self.sockets: list[zmq.Socket] = []
        self.seq = 0  # the vehicle's upload sequence number
        self.index = 100  # frame indices handed out by next_frame (the oracle's trace has 0..3)
        self.dealer: zmq.Socket | None = None  # the module's good vehicle, v0
        self.sub: zmq.Socket | None = None

    def socket(self, kind: int, endpoint: str, identity: bytes | None = None) -> zmq.Socket:
        s = self.ctx.socket(kind)
        self.sockets.append(s)
        s.setsockopt(zmq.LINGER, 0)
        if identity is not None:
            s.setsockopt(zmq.IDENTITY, identity)
        if kind == zmq.SUB:
            s.setsockopt(zmq.SUBSCRIBE, b"")
        s.connect(endpoint)
        return s

    def close(self) -> None:
        for s in self.sockets:
            s.close(linger=0)
        self.ctx.term()

    def upload(self, dealer: zmq.Socket, frame: Frame, y: int, plane: DataPlane | None = None) -> tuple[str, int]:
        self.seq += 1
        inter = (plane or fixed_plane()).vehicle_stages(frame, y)
        dealer.send_multipart(wire.encode(wire.Upload(self.seq, inter)))
        return frame.frame_id, self.seq


def recv_msg(sock: zmq.Socket, record: type, timeout_s: float = WAIT_S):
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        if sock.poll(int(left * 1000) + 1):
            msg = wire.decode(sock.recv_multipart())
            if isinstance(msg, record):
                return msg
    raise AssertionError(f"no {record.__name__} within {timeout_s} s")


def recv_results(sock: zmq.Socket, n: int, timeout_s: float = WAIT_S) -> dict[str, dict]:
    """``n`` RESULT headers by frame id."""
    results: dict[str, dict] = {}
    deadline = time.monotonic() + timeout_s
    while len(results) < n:
        left = deadline - time.monotonic()
        if left <= 0:
            raise AssertionError(f"{len(results)} of {n} RESULTs within {timeout_s} s: {results}")
        msg = recv_msg(sock, wire.Result, left)
        results[msg.frame_id] = dataclasses.asdict(msg)
    return results


def wait_delta(sub: zmq.Socket, frame_id: str, timeout_s: float = WAIT_S) -> wire.DeltaMessage:
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        msg = recv_msg(sub, wire.DeltaMessage, left)
        if frame_id in msg.delta.frames:
            return msg
    raise AssertionError(f"no DELTA naming {frame_id} within {timeout_s} s")


# ------------------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def edge(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("edge")
    trace = write_oracle_trace(workdir / "trace", frames=4)
    e = start_edge(workdir, workers=2, deadline_s=10.0, control={"policy": {"type": "static", "x": 1, "y": 1}},
                   data_plane={"detector": "oracle", "oracle_trace": str(trace)})
    try:
        yield e
    finally:
        stop_edge(e)


@pytest.fixture(scope="module")
def client(edge):
    """The good vehicle: a DEALER named v0 and a SUB that has caught the first delta (no slow joiner)."""
    c = Client()
    c.dealer = c.socket(zmq.DEALER, edge.upload, VEHICLE.encode())
    c.sub = c.socket(zmq.SUB, edge.deltas)
    try:
        for _ in range(40):
            c.index += 1
            frame_id, _ = c.upload(c.dealer, make_frame(c.index), 3)
            assert recv_results(c.dealer, 1)[frame_id]["status"] == "applied", edge.log()
            try:
                wait_delta(c.sub, frame_id, 0.25)
                break
            except AssertionError:
                continue
        else:
            raise AssertionError("the SUB never received a delta")
        yield c
    finally:
        c.close()


def next_frame(client: Client) -> Frame:
    client.index += 1
    return make_frame(client.index)


# ------------------------------------------------------------------------------------------ tests


def test_print_config_and_bad_configs_exit_2_naming_the_key(tmp_path):
    good = tmp_path / "good.yaml"
    good.write_text("workers: 1\n")
    run = lambda *args: subprocess.run([sys.executable, "-m", "edge_server", *args], capture_output=True, text=True,
                                       timeout=30, check=False)
    out = run("--config", str(good), "--set", "queue_size=7", "--print-config")
    assert out.returncode == 0, out.stderr
    printed = yaml.safe_load(out.stdout)
    assert printed["queue_size"] == 7 and printed["workers"] == 1 and "endpoints" in printed

    bad = tmp_path / "bad.yaml"
    bad.write_text("workers: 1\nwrokers: 2\n")
    out = run("--config", str(bad))
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and str(bad) in lines[0] and "wrokers" in lines[0], out.stderr

    assert lines[0].startswith("livemap-edge: error: "), out.stderr
    # the configuration check blames a --set; stats_http is checked after it, naming the file and the key
    for override, blamed in (("workers=0", "--set workers"), ("endpoints.stats_http=nowhere",
                                                              f"{good}: endpoints.stats_http"),
                             ("deadline_s=fast", "--set deadline_s")):
        out = run("--config", str(good), "--set", override)
        assert out.returncode == 2 and out.stderr.startswith(f"livemap-edge: error: {blamed}: "), \
            (override, out.stderr)
    out = run("--config", str(tmp_path / "missing.yaml"))
    assert out.returncode == 2 and "missing.yaml" in out.stderr


def test_y3_upload_is_applied_and_published(edge, client):
    frame_id, seq = client.upload(client.dealer, next_frame(client), 3)
    result = recv_results(client.dealer, 1)[frame_id]
    epoch = edge.stats()["map"]["epoch"]
    assert result["status"] == "applied" and result["reason"] is None and result["seq"] == seq
    assert result["epoch"] == epoch and isinstance(result["version"], int)
    delta_msg = wait_delta(client.sub, frame_id)
    delta = delta_msg.delta
    assert delta_msg.epoch == epoch and delta.version == result["version"]
    assert [s.cls for s in delta.changed] == [CAR] and VEHICLE in delta.changed[0].vehicles


def test_heartbeat_control_and_snapshot(edge, client):
    client.dealer.send_multipart(wire.encode(wire.Heartbeat(5, VEHICLE)))
    beat = recv_msg(client.dealer, wire.Heartbeat)
    stats = edge.stats()
    assert beat.epoch == stats["map"]["epoch"] and beat.seq == 5 and beat.version >= 1

    report = VehicleReport(VEHICLE, 50.0, (1.0, 2.0), 0.5, channel=ChannelQuality(rssi_dbm=-60.0))
    client.dealer.send_multipart(wire.encode(wire.ControlRequest(9, report)))
    control = recv_msg(client.dealer, wire.ControlResponse)
    assert (control.seq, control.decision) == (9, Decision(1, 1))  # the configured static policy
    # the fleet D-HEAD schedules over: the connected vehicles as reported (no t_s reported: the edge's clock)
    assert [(r.vehicle_id, r.position_m, r.radius_m) for r in control.fleet] == [(VEHICLE, (1.0, 2.0), 50.0)]
    told = edge.stats()["control"][VEHICLE]
    assert told["decision"] == {"x": 1, "y": 1} and told["report"]["position_m"] == [1.0, 2.0]
    assert told["report"]["channel"]["rssi_dbm"] == -60.0

    snap_sock = client.socket(zmq.DEALER, edge.snapshots, b"snap-v0")
    snap_sock.send_multipart(wire.encode(wire.SnapshotRequest(VEHICLE, 1)))
    msg = recv_msg(snap_sock, wire.SnapshotMessage)
    snapshot = msg.snapshot
    assert msg.epoch == stats["map"]["epoch"] and msg.seq == 1 and snapshot.version >= beat.version
    assert len(snapshot.objects) >= 1 and all(o.cls == CAR for o in snapshot.objects)


def test_y0_and_y1_uploads_go_through_the_workers(edge, client):
    before = edge.stats()
    processed = lambda s: sum(w["processed"] for w in s["workers"].values())
    assert len(before["workers"]) == 2 and all(w["ready"] and w["pid"] for w in before["workers"].values())
    y1_id, _ = client.upload(client.dealer, next_frame(client), 1)
    y0_id, _ = client.upload(client.dealer, make_frame(2), 0)  # frame 2 of the oracle's trace
    unknown_id, _ = client.upload(client.dealer, make_frame(55), 0)  # no ground truth for it on the edge
    results = recv_results(client.dealer, 3)
    assert results[y1_id]["status"] == "applied", edge.log()
    assert results[y0_id]["status"] == "applied", edge.log()
    assert (results[unknown_id]["status"], results[unknown_id]["reason"]) == ("dropped", "no_ground_truth")
    delta = wait_delta(client.sub, y0_id).delta
    assert [s.cls for s in delta.changed] == [CAR]  # the oracle found the car at the edge
    after = edge.wait_stats(lambda s: processed(s) >= processed(before) + 3, "3 frames processed by workers")
    assert after["frames_dropped"].get("no_ground_truth", 0) == before["frames_dropped"].get("no_ground_truth", 0) + 1


def test_stats_endpoint(edge, client):
    client.upload(client.dealer, next_frame(client), 3)
    recv_results(client.dealer, 1)
    stats = edge.wait_stats(lambda s: s["frames_in_progress"] == 0, "no frame in progress")
    for key in ("frames_received", "frames_applied", "frames_dropped", "messages_rejected", "queue_length",
                "vehicles", "map", "workers", "uptime_s"):
        assert key in stats
    assert stats["frames_received"] == stats["frames_applied"] + sum(stats["frames_dropped"].values())
    assert stats["frames_applied"] >= 2 and stats["queue_length"] == 0 and stats["uptime_s"] > 0
    v = stats["vehicles"][VEHICLE]
    assert v["frames"] == stats["frames_received"] and 0 <= v["last_seen_s_ago"] < 5 and v["alive"]
    assert stats["map"]["version"] == stats["frames_applied"] and stats["map"]["objects"] >= 1
    assert set(stats["workers"]) == {"0", "1"} and all("outstanding" in w and "processed" in w
                                                      for w in stats["workers"].values())
    with pytest.raises(urllib.error.HTTPError) as err:
        edge.stats("/nope")
    assert err.value.code == 404


def _malformed_uploads() -> list[tuple[str, list[bytes]]]:
    plane = fixed_plane()
    frame = make_frame(900)
    y3 = plane.vehicle_stages(frame, 3)
    good = wire.encode(wire.Upload(1, y3))
    y0 = wire.encode(wire.Upload(2, plane.vehicle_stages(frame, 0)))
    specs = msgpack.unpackb(y0[2])["arrays"]
    # not the image: images, depth and crops stay compressed until a worker needs them (wire.DEFERRED_ARRAYS)
    pose = 3 + [s[0] for s in specs].index("cam_to_world")
    assert specs[pose - 3][3] == "lz4"
    bad_lz4 = list(y0)
    bad_lz4[pose] = b"\xff" * len(y0[pose])
    rng = np.random.default_rng(0)
    noise = lambda n: rng.integers(0, 256, n, dtype=np.uint8).tobytes()
    wrong_dtype = {**y3.arrays, "class_ids": y3.arrays["class_ids"].astype(np.float32)}
    wrong_shape = {**y3.arrays, "positions": np.ascontiguousarray(y3.arrays["positions"][:, :2])}
    foreign_dtype = msgpack.packb({"arrays": [["boxes", "complex64", [1, 4], "raw"]]})
    return [
        ("bad_protocol", [b"LMAP/99", *good[1:]]),  # a protocol version this edge does not speak
        ("bad_protocol", [b"HTTP/1.1", b"\x01", b"\x80"]),
        ("bad_type", [wire.PROTOCOL, b"\x63", good[2]]),
        ("truncated", [wire.PROTOCOL, b"\x01"]),
        ("truncated", good[:-1]),
        ("bad_lz4", bad_lz4),
        ("oversized", [wire.PROTOCOL, b"\x01", good[2], b"a" * 150_000, b"b" * 150_000]),
        ("bad_dtype", wire.encode(wire.Upload(3, Intermediate(y3.header, wrong_dtype)))),
        ("bad_dtype", [wire.PROTOCOL, b"\x01", foreign_dtype, b"\x00" * 32]),
        ("bad_shape", wire.encode(wire.Upload(4, Intermediate(y3.header, wrong_shape)))),
        # The ~100-byte uploads that crashed the edge (a shape multiplying past int64; a boolean dimension):
        ("oversized", [wire.PROTOCOL, b"\x01", msgpack.packb({"arrays": [["color", "uint8", [2 ** 24, 2 ** 24, 2 ** 16],
                                                                        "raw"]]}), b""]),
        ("bad_shape", [wire.PROTOCOL, b"\x01", msgpack.packb({"arrays": [["color", "uint8", [True, 3], "raw"]]}),
                       b"\x00" * 3]),
        ("bad_header", [wire.PROTOCOL, b"\x01", noise(64)]),
        ("bad_protocol", [noise(9), noise(1), noise(80)]),
        ("unexpected_type", wire.encode(wire.SnapshotRequest(VEHICLE))),  # belongs on the snapshot socket
        ("identity_mismatch", good),  # a valid upload, but from a DEALER that is not v0
    ]


def test_malformed_messages_are_counted_while_a_good_client_goes_on(edge, client):
    before = edge.stats()
    cases = _malformed_uploads()
    expected: dict[str, int] = {}
    for reason, _ in cases:
        expected[reason] = expected.get(reason, 0) + 1
    expected["bad_identity"] = 1
    bad = client.socket(zmq.DEALER, edge.upload, b"intruder")
    anonymous = client.socket(zmq.DEALER, edge.upload)  # no identity: not a vehicle
    good_ids = []
    for i, (_, frames) in enumerate(cases):
        bad.send_multipart(frames)
        if i % 4 == 0:
            good_ids.append(client.upload(client.dealer, next_frame(client), 3)[0])
    anonymous.send_multipart(wire.encode(wire.Heartbeat()))
    results = recv_results(client.dealer, len(good_ids))
    assert all(results[f]["status"] == "applied" for f in good_ids), results
    # Uploads whose header names a frame are answered: the sender learns the frame will never be applied.
    replies = [recv_msg(bad, wire.Result) for _ in range(3)]
    assert {(r.status, r.reason) for r in replies} == \
        {("rejected", "bad_dtype"), ("rejected", "bad_shape"), ("rejected", "identity_mismatch")}

    def counted(stats):
        return all(stats["messages_rejected"].get(r, 0) - before["messages_rejected"].get(r, 0) >= n
                   for r, n in expected.items())

    after = edge.wait_stats(counted, f"rejections {expected}")
    assert after["frames_received"] - before["frames_received"] == len(good_ids)  # rejections are not frames
    assert after["frames_applied"] - before["frames_applied"] == len(good_ids)

    # One frame over ZMQ_MAXMSGSIZE never reaches the daemon: libzmq cuts that connection, which is counted.
    dropped = after["counters"].get("connections_dropped", 0)
    bad.send_multipart([wire.PROTOCOL, b"\x01", b"z" * (MAX_MESSAGE_BYTES + 1)])
    edge.wait_stats(lambda s: s["counters"].get("connections_dropped", 0) > dropped, "the oversized peer cut off")
    frame_id, _ = client.upload(client.dealer, next_frame(client), 3)
    assert recv_results(client.dealer, 1)[frame_id]["status"] == "applied"
    assert edge.proc.poll() is None


def test_worker_crash_is_counted_and_the_worker_restarted(edge, client):
    before = edge.stats()
    victim = before["workers"]["0"]
    os.kill(victim["pid"], signal.SIGKILL)
    ids = [client.upload(client.dealer, next_frame(client), 1)[0] for _ in range(6)]
    results = recv_results(client.dealer, len(ids))
    assert all(r["status"] == "applied" or r["reason"] == "worker_failed" for r in results.values()), results
    after = edge.wait_stats(lambda s: s["workers"]["0"]["restarts"] > victim["restarts"] and
                            s["workers"]["0"]["ready"], "worker 0 restarted")
    assert after["workers"]["0"]["pid"] != victim["pid"] and after["workers"]["0"]["failed"] == victim["failed"] + 1
    assert after["counters"]["workers_failed"] >= 1
    ids = [client.upload(client.dealer, next_frame(client), 1)[0] for _ in range(4)]
    results = recv_results(client.dealer, len(ids))
    assert all(r["status"] == "applied" for r in results.values()), results
    assert edge.wait_stats(lambda s: s["frames_in_progress"] == 0, "all frames answered")


def test_queue_full_and_deadline_drops_are_reported(tmp_path):
    edge = start_edge(tmp_path, workers=1, queue_size=3, deadline_s=0.03, limits={"vehicle_queue_share": 1.0})
    c = Client()
    try:
        dealer = c.socket(zmq.DEALER, edge.upload, VEHICLE.encode())
        heavy = fixed_plane(n_boxes=50)  # each frame keeps the single worker busy for ~20 ms
        inters = [heavy.vehicle_stages(make_frame(k), 1) for k in range(60)]
        for k, inter in enumerate(inters):
            # the first half stamped by a clock an hour ahead (the edge counts them as just sent), so that they
            # reach the queue and fill it however long a loaded machine keeps them in socket buffers; the rest
            # stamped now, dropped at the queue's head or, when they arrive late, as stale
            ahead_s = 3600.0 if k < len(inters) // 2 else 0.0
            dealer.send_multipart(wire.encode(wire.Upload(k, inter, sent_unix_s=time.time() + ahead_s)))
        results = recv_results(dealer, len(inters))
        reasons = {r["reason"] for r in results.values() if r["status"] == "dropped"}
        # deadline: at the queue's head; stale: already older than the deadline when it arrived
        assert "queue_full" in reasons and reasons & {"deadline", "stale"}, (reasons, edge.log())
        stats = edge.wait_stats(lambda s: s["frames_in_progress"] == 0, "all frames answered")
        assert stats["frames_received"] == len(inters)
        assert stats["frames_applied"] + sum(stats["frames_dropped"].values()) == len(inters)
        assert stats["frames_applied"] == sum(r["status"] == "applied" for r in results.values())
    finally:
        c.close()
        stop_edge(edge)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_signals_stop_cleanly_with_watchdog_and_exit_0(tmp_path, signum):
    edge = start_edge(tmp_path, watchdog_usec=300_000, workers=1)
    c = Client()
    try:
        daemon = edge.daemon
        beats = lambda: [n for n in daemon.notes if n.has("WATCHDOG=1") and n.t_s > daemon.ready_at_s]
        daemon.wait_for(lambda: len(beats()) >= 6, WAIT_S, "6 WATCHDOG=1 after READY=1")
        # within half of WATCHDOG_USEC, i.e. every 0.15 s at least: 6 in the first second after READY=1
        assert beats()[5].t_s - daemon.ready_at_s <= 1.0, daemon.notes
        assert any(n.text.startswith("STATUS=") for n in daemon.notes), daemon.notes
        worker_pid = edge.stats()["workers"]["0"]["pid"]
        dealer = c.socket(zmq.DEALER, edge.upload, VEHICLE.encode())
        frame_id, _ = c.upload(dealer, make_frame(1), 1)
        assert recv_results(dealer, 1)[frame_id]["status"] == "applied"
        t0 = time.monotonic()
        edge.proc.send_signal(signum)
        assert edge.proc.wait(10) == 0, edge.log()
        assert time.monotonic() - t0 < 5.0
        with pytest.raises(ProcessLookupError):
            os.kill(worker_pid, 0)  # the worker went with it
        wait_until(lambda: any(n.has("STOPPING=1") for n in daemon.notes), WAIT_S, "STOPPING=1", context=daemon.log)
    finally:
        c.close()
        stop_edge(edge)
