"""The vehicle daemon end to end: the real ``livemap-vehicle`` process against a minimal fake edge.

The fake edge is real ZeroMQ on random 127.0.0.1 ports: it answers uploads with RESULT applied (after
running the edge stages into a ``LiveMap``), publishes the deltas, answers heartbeats, control requests and
snapshot requests. Every wait is bounded, and ``tools.processes`` stops every daemon a test started.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import socket
import threading
import time
from pathlib import Path

import pytest
import yaml
import zmq

from livemap import wire
from livemap.config import DataPlaneConfig, GeneratorConfig
from livemap.control import Decision
from livemap.geometry import camera_ground_pose
from livemap.map import LiveMap
from livemap.pipeline import data_plane_from_config
from livemap.trace import open_trace
from tools.processes import VEHICLE, Daemon, Supervisor, trace_source
from tools.processes import write_config as write_daemon_config

from tests.conftest import SMALL_TRACE

FRAMES = 8  # cav_0 of the session's small trace: 1.6 s at 5 fps
RUN_TIMEOUT_S = 60.0  # a bound for a hang: a vehicle run took 20 s with the load average at 20 on 2 cores
# For runs that stop before connecting (bad configuration or source): port 9 on loopback, never contacted.
NO_ENDPOINTS = {name: "tcp://127.0.0.1:9" for name in ("upload", "deltas", "snapshots")}


class FakeEdge:
    """A minimal edge on 127.0.0.1: ROUTER uploads, PUB deltas, ROUTER snapshots, in a thread.

    ``x``/``y``: the control answer. ``delay_s``: after the first message from a vehicle, read nothing for
    this long (the vehicle must go local, then resynchronise). ``answer_uploads`` False: uploads are taken
    but never answered. ``gap_after``: skip one map version after that many frames (a gap in the deltas).
    ``drop``: frame indices answered ``dropped``. ``restart_after``: after that many frames the edge
    restarts (a new epoch and an empty map) and the upload in flight is lost with it. ``mute_after``: after
    that many frames no more deltas are published (results and heartbeats still are).
    """

    def __init__(self, trace_dir: Path, x: int = 1, y: int = 3, delay_s: float = 0.0, answer_uploads: bool = True,
                 gap_after: int | None = None, drop: tuple[int, ...] = (), restart_after: int | None = None,
                 mute_after: int | None = None):
        self.plane = data_plane_from_config(DataPlaneConfig(), trace=open_trace(trace_dir))
        self.map = LiveMap()
        self.x, self.y, self.delay_s = x, y, delay_s
        self.answer_uploads, self.gap_after, self.drop = answer_uploads, gap_after, drop
        self.restart_after, self.mute_after = restart_after, mute_after
        self.epoch = 7
        self.received: list[tuple[str, dict]] = []  # (message type name, header)
        self.uploaded_y: list[int] = []
        self.identities: set[bytes] = set()
        self.errors: list[str] = []
        self.on_upload = None  # called with the number of uploads so far, in the edge's thread, as each arrives
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> FakeEdge:
        self._thread.start()
        assert self._ready.wait(5), "fake edge did not start"
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(5)
        assert not self._thread.is_alive(), "fake edge did not shut down"

    def endpoints(self) -> dict:
        return {name: f"tcp://127.0.0.1:{port}" for name, port in self.ports.items()}

    def count(self, type_name: str) -> int:
        return sum(1 for name, _ in self.received if name == type_name)

    def _run(self) -> None:
        ctx = zmq.Context()
        sockets = []
        try:
            router, pub, snaps = (ctx.socket(kind) for kind in (zmq.ROUTER, zmq.PUB, zmq.ROUTER))
            sockets = [router, pub, snaps]
            for s in sockets:
                s.setsockopt(zmq.LINGER, 0)
            self.ports = {"upload": router.bind_to_random_port("tcp://127.0.0.1"),
                          "deltas": pub.bind_to_random_port("tcp://127.0.0.1"),
                          "snapshots": snaps.bind_to_random_port("tcp://127.0.0.1")}
            self._ready.set()
            poller = zmq.Poller()
            poller.register(router, zmq.POLLIN)
            poller.register(snaps, zmq.POLLIN)
            first_heard = None
            while not self._stop.is_set():
                if first_heard is not None and time.monotonic() < first_heard + self.delay_s:
                    time.sleep(0.01)  # silent: messages queue up unread
                    continue
                events = dict(poller.poll(20))
                if events and first_heard is None:
                    first_heard = time.monotonic()  # the first message starts the silence, left unread
                    if self.delay_s:
                        continue
                if router in events:
                    identity, *frames = router.recv_multipart()
                    self.identities.add(identity)
                    self._on_upload_socket(router, pub, identity, wire.decode(frames))
                if snaps in events:
                    identity, *frames = snaps.recv_multipart()
                    msg = wire.decode(frames, expect=(wire.SnapshotRequest,))
                    self.received.append((wire.TYPE_NAMES[msg.TYPE], msg))
                    reply = wire.encode(wire.SnapshotMessage(self.map.snapshot(), 0, str(self.epoch), msg.seq))
                    snaps.send_multipart([identity, *reply])
        except Exception as exc:  # surfaced by the test, not swallowed
            self.errors.append(repr(exc))
            raise
        finally:
            for s in sockets:
                s.close(linger=0)
            ctx.term()

    def _on_upload_socket(self, router, pub, identity: bytes, msg) -> None:
        self.received.append((wire.TYPE_NAMES[msg.TYPE], msg))
        if isinstance(msg, wire.Heartbeat):
            reply = wire.Heartbeat(msg.seq, epoch=str(self.epoch), version=self.map.version)
            router.send_multipart([identity, *wire.encode(reply)])
        elif isinstance(msg, wire.ControlRequest):
            router.send_multipart([identity, *wire.encode(wire.ControlResponse(msg.seq, Decision(self.x, self.y)))])
        elif isinstance(msg, wire.Upload):
            inter, seq = msg.intermediate, msg.seq
            self.uploaded_y.append(inter.y)
            if self.on_upload is not None:
                self.on_upload(len(self.uploaded_y))
            if not self.answer_uploads:
                return
            if self.restart_after is not None and len(self.uploaded_y) == self.restart_after + 1:
                self.map, self.epoch = LiveMap(), self.epoch + 1  # this upload dies with the old edge
                return
            if inter.header["index"] in self.drop:
                # "deadline": a reason the real edge gives (edge_server.daemon)
                result = wire.Result(inter.header["frame_id"], seq, "dropped", "deadline", self.map.version,
                                     str(self.epoch))
                router.send_multipart([identity, *wire.encode(result)])
                return
            obs, proposals, version = self.plane.edge_stages(inter)
            if self.gap_after is not None and len(self.uploaded_y) == self.gap_after + 1:
                self.map.version += 1  # a delta the vehicle never sees
            delta = self.map.apply(obs, proposals, version)
            if self.mute_after is None or len(self.uploaded_y) <= self.mute_after:
                pub.send_multipart(wire.encode(wire.DeltaMessage(delta, 0, str(self.epoch))))
            result = wire.Result(inter.header["frame_id"], seq, "applied", None, delta.version, str(self.epoch))
            router.send_multipart([identity, *wire.encode(result)])


@contextlib.contextmanager
def unused_endpoints():
    """Endpoints nothing listens on: the ports stay bound (never listening) until the block ends, so no
    other process can take them meanwhile."""
    with contextlib.ExitStack() as stack:
        ports = []
        for _ in range(3):
            s = stack.enter_context(socket.socket())
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
        yield {name: f"tcp://127.0.0.1:{p}" for name, p in zip(("upload", "deltas", "snapshots"), ports)}


def write_config(tmp_path: Path, trace: Path, endpoints: dict, **values) -> Path:
    """A vehicle on ``trace``; its edge is down after 2 s of silence (a loaded CPU can keep a responsive edge
    quiet for half a second; the tests about an edge that goes away set their own, shorter, timeout)."""
    config = {"vehicle_id": "cav_0", **trace_source(trace, replay="fast"),
              "heartbeat_s": 0.1, "edge_timeout_s": 2.0, "records": str(tmp_path / "records.jsonl"),
              "endpoints": endpoints, **values}
    return write_daemon_config(VEHICLE, config, tmp_path / "vehicle.yaml")


def run_daemon(config: Path, *extra: str, python_flags: tuple[str, ...] = (), env: dict | None = None) -> Daemon:
    """The vehicle daemon run to its end (at most RUN_TIMEOUT_S), its log and notifications kept."""
    with Supervisor(config.parent) as supervisor:
        vehicle = supervisor.start(VEHICLE, config, extra_args=extra, python_flags=python_flags, env=env)
        vehicle.wait(RUN_TIMEOUT_S)
    return vehicle


def run_vehicle(config: Path, *extra: str, python_flags: tuple[str, ...] = (),
                env: dict | None = None) -> tuple[int, str, float]:
    t0 = time.monotonic()
    vehicle = run_daemon(config, *extra, python_flags=python_flags, env=env)
    return vehicle.returncode, vehicle.log(), time.monotonic() - t0


def read_records(config: Path) -> list[dict]:
    path = Path(yaml.safe_load(config.read_text())["records"])
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def assert_one_record_per_frame(records: list[dict], frames: int = FRAMES, vehicle: str = "cav_0") -> None:
    ids = [r["frame_id"] for r in records]
    assert sorted(ids, key=lambda f: int(f.split(":")[1])) == [f"{vehicle}:{i}" for i in range(frames)], ids
    for r in records:
        assert set(r) == {"vehicle_id", "frame_id", "index", "t_s", "x", "y", "mode", "status", "reason", "stage_ms",
                          "bytes", "latency_ms"}
        assert r["vehicle_id"] == vehicle


# ------------------------------------------------------------------------------------------------ tests


def test_configured_partition_uploads_every_frame_once(small_trace, tmp_path):
    """A trace's vehicle replayed under another id: the frames are that vehicle's (the edge checks)."""
    with FakeEdge(small_trace, y=0) as edge:
        config = write_config(tmp_path, small_trace, edge.endpoints(), vehicle_id="veh-a",
                              source={"type": "trace", "path": str(small_trace), "vehicle": "cav_0"},
                              partition=2, max_in_flight=2)
        rc, err, _ = run_vehicle(config)
        assert rc == 0, err
        assert not edge.errors
    records = read_records(config)
    assert_one_record_per_frame(records, vehicle="veh-a")
    for r in records:
        assert (r["mode"], r["status"], r["y"]) == ("edge", "applied", 2), r
        assert r["latency_ms"] > 0 and r["bytes"] > 0 and "project_ms" in r["stage_ms"]
    assert edge.uploaded_y == [2] * FRAMES
    assert edge.identities == {b"veh-a"}
    assert edge.count("control_request") == 0  # a fixed partition asks nobody
    assert edge.count("snapshot_request") >= 1  # the initial synchronisation
    assert "8 frames (edge 8, local 0" in err and "latency edge p50" in err


@pytest.mark.parametrize("x, y", [(1, 4), (1, 0), (0, 1)])
def test_partition_from_the_control_response(small_trace, tmp_path, x, y):
    with FakeEdge(small_trace, x=x, y=y) as edge:
        config = write_config(tmp_path, small_trace, edge.endpoints(), control={"interval_s": 0.01})
        rc, err, _ = run_vehicle(config)
        assert rc == 0, err
        assert not edge.errors
    records = read_records(config)
    assert_one_record_per_frame(records)
    requests = [m for name, m in edge.received if name == "control_request"]
    # (A request sent before the connection is up is lost: the first one received need not be seq 1.)
    assert requests and all(m.vehicle_id == "cav_0" for m in requests)
    first = requests[0].report
    assert first.coverage_radius_m == 50.0 and first.hardware.cpu_cores == len(os.sched_getaffinity(0))
    assert all((r.position_m, r.y_last) == (None, None) for r in (m.report for m in requests) if r.frames == 0)
    # Later reports carry the pose of a frame it processed: its camera's ground position and heading.
    poses = {f.t_s: camera_ground_pose(f.cam_to_world) for f in open_trace(small_trace).frames("cav_0")}
    later = [m.report for m in requests if m.report.position_m is not None]
    assert later, [m.report for m in requests]
    assert all((r.position_m, r.heading_rad) == poses[r.t_s] and r.frames >= 1 for r in later)
    later = records[1:]  # the very first frame may still use the default y=3
    if x == 1:
        assert all((r["mode"], r["status"], r["y"]) == ("edge", "applied", y) for r in later), later
        assert all(r["latency_ms"] > 0 for r in records)
        assert set(edge.uploaded_y[1:]) == {y}
    else:
        assert all((r["mode"], r["status"], r["reason"]) == ("local", "local", "not_scheduled") for r in later)


def test_gap_in_the_deltas_asks_for_a_snapshot_and_drops_are_recorded(small_trace, tmp_path):
    with FakeEdge(small_trace, gap_after=3, drop=(6,)) as edge:
        config = write_config(tmp_path, small_trace, edge.endpoints(), partition=4, max_in_flight=1)
        rc, err, _ = run_vehicle(config)
        assert rc == 0, err
    records = {r["index"]: r for r in read_records(config)}
    assert_one_record_per_frame(list(records.values()))
    assert (records[6]["status"], records[6]["reason"], records[6]["latency_ms"]) == ("dropped", "deadline", None)
    assert all(r["status"] == "applied" and r["latency_ms"] > 0 for i, r in records.items() if i != 6)
    assert edge.count("snapshot_request") >= 2, edge.received  # the start, and the gap
    assert "gaps=1" in err


def test_missed_deltas_of_a_quiet_edge_are_caught_by_the_heartbeat(small_trace, tmp_path):
    with FakeEdge(small_trace, mute_after=5) as edge:
        config = write_config(tmp_path, small_trace, edge.endpoints(), partition=3)
        rc, err, _ = run_vehicle(config)
        assert rc == 0, err
    records = read_records(config)
    assert_one_record_per_frame(records)
    # the last frames' deltas never came: the snapshot the heartbeat check asked for covers them
    assert all(r["status"] == "applied" and r["latency_ms"] > 0 for r in records), records
    assert edge.count("snapshot_request") >= 2 and "a heartbeat ago" in err


def test_without_an_edge_everything_runs_locally(small_trace, tmp_path):
    """Also: systemd READY/WATCHDOG notifications, and no torch import (``-X importtime`` lists every module)."""
    with unused_endpoints() as endpoints:
        config = write_config(tmp_path, small_trace, endpoints, edge_timeout_s=0.3)
        vehicle = run_daemon(config, python_flags=("-X", "importtime"), env={"WATCHDOG_USEC": "100000"})
    rc, err = vehicle.returncode, vehicle.log()
    notifications = [n.text for n in vehicle.notes]  # like systemd: read as they came, on the daemon's NOTIFY_SOCKET
    assert rc == 0, err
    assert "READY=1" in notifications and "WATCHDOG=1" in notifications and "STOPPING=1" in notifications
    records = read_records(config)
    assert_one_record_per_frame(records)
    for r in records:
        assert (r["mode"], r["status"], r["reason"], r["bytes"]) == ("local", "local", "edge_down", 0), r
        assert r["latency_ms"] > 0 and "combine_ms" in r["stage_ms"]
    assert "8 frames (edge 0, local 8" in err
    imported = {line.split("|")[-1].strip() for line in err.splitlines() if line.startswith("import time:")}
    assert "livemap.pipeline" in imported and "zmq" in imported  # -X importtime did report
    assert not {m for m in imported if m == "torch" or m.startswith("torch.")}, "the vehicle imported torch"


def test_late_edge_goes_local_then_resynchronises(small_trace, tmp_path):
    with FakeEdge(small_trace, delay_s=0.8) as edge:
        config = write_config(tmp_path, small_trace, edge.endpoints(), replay="realtime", partition=3,
                              edge_timeout_s=0.3)
        rc, err, wall_s = run_vehicle(config)
        assert rc == 0, err
        assert not edge.errors
    records = read_records(config)
    assert_one_record_per_frame(records)
    modes = [r["mode"] for r in sorted(records, key=lambda r: r["index"])]
    assert modes[0] == "local" and modes[-1] == "edge", modes
    assert all(r["status"] == "local" and r["reason"] in ("edge_down", "syncing") for r in records
               if r["mode"] == "local")
    assert all(r["t_s"] == pytest.approx(0.2 * r["index"]) for r in records)
    assert all(r["status"] == "applied" and r["latency_ms"] > 0 for r in records if r["mode"] == "edge")
    assert edge.count("snapshot_request") >= 1
    assert "edge heard" in err and "edge up" in err
    assert wall_s >= 1.4  # realtime: the frames span 1.4 s of recording


@pytest.fixture(scope="session")
def longer_trace(tmp_path_factory) -> Path:
    """One vehicle for 6 s (15 frames at 2.5 fps): a realtime replay long enough that a vehicle which lost its
    edge is back on the restarted one well before the last frame, also on a loaded CPU."""
    from tools.citygen.generate import generate_trace

    out = tmp_path_factory.mktemp("traces") / "longer"
    generate_trace(GeneratorConfig(**{**SMALL_TRACE, "vehicles": 1, "seconds": 6.0, "fps": 2.5}), out, progress=False)
    return out


def test_edge_restart_loses_the_frame_in_flight_then_resynchronises(longer_trace, tmp_path):
    """The frames are named by what the edge received, not by their index: on a loaded CPU the first frames
    may run locally before the link is up, or come late. The link goes down 1.5 s after the lost upload (so that
    a slow answer is not taken for the restart), at about 2 s: 3.6 s of frames remain for the vehicle to
    resynchronise with the restarted edge (it was back 1.2 to 2.4 s after the link went down, with both cores busy
    and the load average at 12 to 16)."""
    with FakeEdge(longer_trace, restart_after=1) as edge:
        config = write_config(tmp_path, longer_trace, edge.endpoints(), replay="realtime", partition=3,
                              max_in_flight=1, edge_timeout_s=1.5)
        rc, err, _ = run_vehicle(config)
        assert rc == 0, err
        assert not edge.errors
    records = {r["frame_id"]: r for r in read_records(config)}
    assert_one_record_per_frame(list(records.values()), frames=15)
    uploads = [m.intermediate.header["frame_id"] for name, m in edge.received if name == "upload"]
    before, lost, after = uploads[:1], uploads[1], uploads[2:]
    assert [(records[f]["status"], records[f]["reason"]) for f in before] == [("applied", None)], records
    assert (records[lost]["status"], records[lost]["reason"], records[lost]["latency_ms"]) == \
        ("lost", "edge_down", None)
    # back on the restarted edge: every later upload applied, and the frames between ran here
    assert after and all(records[f]["status"] == "applied" for f in after), (uploads, records)
    others = [r for f, r in records.items() if f not in uploads]
    assert all((r["status"], r["reason"]) in {("local", "edge_down"), ("local", "syncing"), ("skipped", "late")}
               for r in others), others
    assert edge.count("snapshot_request") >= 2 and "edge up: epoch 8" in err


def test_sigterm_exits_zero_with_every_frame_recorded(small_trace, tmp_path):
    with FakeEdge(small_trace, answer_uploads=False) as edge:
        # edge_timeout_s long: a drain that SIGTERM did not cut to SHUTDOWN_WAIT_S (1 s) would wait 30 s
        config = write_config(tmp_path, small_trace, edge.endpoints(), replay="realtime", partition=3,
                              edge_timeout_s=30.0, max_in_flight=8)
        with Supervisor(tmp_path) as supervisor:
            signalled_s = []

            def sigterm_at_the_third_upload(uploads: int) -> None:  # at once: a loaded CPU may be slow to poll
                if uploads == 3:
                    signalled_s.append(time.monotonic())
                    vehicle.send_signal(signal.SIGTERM)

            edge.on_upload = sigterm_at_the_third_upload
            vehicle = supervisor.start(VEHICLE, config)
            vehicle.wait_for(lambda: signalled_s, RUN_TIMEOUT_S, "the vehicle's first 3 uploads")
            vehicle.wait(20)  # bounded: a vehicle waiting out edge_timeout_s fails here, with its log
            stop_s = time.monotonic() - signalled_s[0]
    err = vehicle.log()
    assert vehicle.returncode == 0, err
    # It waited at most 1 s for the results, not 30 s: the margin up to 20 s is for a loaded CPU (signal to exit
    # measured 1.4 s idle, 2.2 to 3.0 s with both cores busy and the load average at 12 to 15).
    assert re.search(r"stopping; waiting up to 1 s for [3-7] frames in flight", err), err
    assert stop_s < 20.0, stop_s
    records = read_records(config)
    ids = [r["frame_id"] for r in records]
    assert len(ids) == len(set(ids)) and 3 <= len(ids) < FRAMES
    assert sorted(r["index"] for r in records) == list(range(len(records)))
    assert {(r["status"], r["reason"]) for r in records} <= {("lost", "shutdown"), ("skipped", "shutdown")}
    assert sum(r["status"] == "lost" for r in records) >= 3
    assert "lost" in err


@pytest.mark.parametrize("setting, key", [("max_in_flight=0", "max_in_flight"), ("bogus_key=1", "bogus_key"),
                                          ("partition=5", "partition"), ("endpoints.upload=nowhere", "endpoints.upload"),
                                          ("heartbeat_s=2.0", "heartbeat_s")])
def test_bad_config_exits_2_naming_the_set_and_key(small_trace, tmp_path, setting, key):
    config = write_config(tmp_path, small_trace, NO_ENDPOINTS)
    rc, err, _ = run_vehicle(config, "--set", setting)
    assert rc == 2
    lines = [line for line in err.splitlines() if line.strip()]
    # a value the configuration check rejects is blamed on its --set; what the daemon finds wrong at start
    # (an endpoint zmq refuses, heartbeat_s against edge_timeout_s) names the file and the key
    blamed = str(config) if key in ("heartbeat_s", "endpoints.upload") else f"--set {key}"
    assert len(lines) == 1 and lines[0].startswith("livemap-vehicle: error: ") and blamed in lines[0], err
    assert key in lines[0], err


def test_missing_source_and_print_config(small_trace, tmp_path):
    config = write_config(tmp_path, small_trace, NO_ENDPOINTS)
    rc, err, _ = run_vehicle(config, "--set", f"source.path={tmp_path / 'nowhere'}")
    assert rc == 2 and "does not exist" in err and len(err.strip().splitlines()) == 1, err
    rc, err, _ = run_vehicle(config, "--set", "source.vehicle=cav_9")
    assert rc == 2 and "cav_9" in err, err
    with Supervisor(tmp_path) as supervisor:
        vehicle = supervisor.start(VEHICLE, config, name="print-config", split_stdout=True,
                                   extra_args=("--print-config", "--set", "partition=1"))
        vehicle.wait(RUN_TIMEOUT_S)
    out, err = vehicle.stdout(), vehicle.log()
    assert vehicle.returncode == 0, err
    printed = yaml.safe_load(out)
    assert printed["vehicle_id"] == "cav_0" and printed["partition"] == 1 and printed["replay"] == "fast"
