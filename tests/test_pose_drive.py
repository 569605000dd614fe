"""A recorded drive replayed as a live vehicle runs it: a RealSense recording of the small trace's ``cav_0`` and
an NMEA receiver on a pseudo-terminal fed in real time with the trace's poses plus noise, unplugged part-way.

The recording's timestamps are wall-clock times a few seconds ahead (``T0``): the vehicle replays it in real
time (``replay_start_unix_s: 0``: a frame is due at its own Unix time) while the test plays the receiver, each
fix written ``LEAD_S`` before its time (the camera's frames reach the daemon that much after the receiver's
fixes, so each frame lies between two fixes). The drive is slowed threefold (frames 0.6 s apart), so that the
receiver can be unplugged and plugged back between two frames on a loaded machine.

Accuracy: every fix has Gaussian noise, ``SIGMA_POS_M`` per horizontal axis and ``SIGMA_HEADING_DEG`` on the
course over ground. The frames fall on fix times, so a frame's pose error is one fix's: the antenna (the camera:
no lever arm) is off by at most 4 sigma (a 2D Gaussian exceeds 4 sigma with probability e^-8 = 3.4e-4) and the
heading by at most 4 sigma, so an object at horizontal distance d from the camera is placed within
``4 SIGMA_POS_M + d 4 SIGMA_HEADING`` (0.8 m + 0.028 m per metre: 1.36 m at 20 m) of where the true poses place
it. The reference is the same recording replayed with its true poses (its sidecar).
"""

from __future__ import annotations

import dataclasses
import fcntl
import math
import struct
import termios
import time

import numpy as np
import pytest

from livemap import wire
from livemap.config import Wgs84Point
from livemap.pose import EnuFrame, Fix, heading_from_yaw
from livemap.trace import open_trace
from tests.test_pose import FakeReceiver
from tests.test_vehicle_agent import FakeEdge, read_records, run_vehicle
from tools.processes import VEHICLE, Supervisor, wait_until
from tools.processes import write_config as write_daemon_config

pytest.importorskip("pyrealsense2")
pytest.importorskip("serial")

ORIGIN = Wgs84Point(latitude_deg=52.52, longitude_deg=13.405, height_m=34.0)
SLOW = 3.0  # the trace's 0.2 s between frames become 0.6 s
FIX_S = 0.1  # a 10 Hz receiver
LEAD_S = 0.25
SIGMA_POS_M, SIGMA_HEADING_DEG = 0.2, 0.4
SEG1_END_S, SEG2_START_S = 1.3, 3.5  # the receiver's fixes stop after 1.3 s (unplugged) and start again at 3.5 s
MARGIN_S = 15.0  # the daemon's start (imports, the detector) before the recording's first frame is due
FRAMES = 8


def drive_fixes(truth: list[tuple[float, np.ndarray]], rng: np.random.Generator) -> list[Fix]:
    """10 Hz fixes along the camera's true track (linear between frames), with noise."""
    frame = EnuFrame(ORIGIN)
    times = np.array([t for t, _ in truth])
    positions = np.array([m[:3, 3] for _, m in truth])
    fixes = []
    for k in range(int(round((times[-1] - times[0]) / FIX_S)) + 3):
        t = times[0] + k * FIX_S
        e, n = (np.interp(t, times, positions[:, axis]) for axis in (0, 1))
        j = min(int(np.searchsorted(times, t, side="right")), len(times) - 1)
        velocity = (positions[j] - positions[j - 1]) / (times[j] - times[j - 1])
        course = heading_from_yaw(math.atan2(velocity[1], velocity[0]))
        de, dn = rng.normal(0.0, SIGMA_POS_M, 2)
        lat, lon, h = frame.to_wgs84(e + de, n + dn, 0.0)
        fixes.append(Fix(t_s=round(t, 2), valid=True, latitude_deg=lat, longitude_deg=lon, height_m=h,
                         course_deg=course + rng.normal(0.0, SIGMA_HEADING_DEG),
                         speed_mps=float(np.hypot(velocity[0], velocity[1]))))
    return fixes


def unread_bytes(fd: int) -> int:
    return struct.unpack("i", fcntl.ioctl(fd, termios.FIONREAD, b"\0\0\0\0"))[0]


def vehicle_config(tmp_path, name: str, recording, endpoints: dict, **values) -> dict:
    return {"vehicle_id": "cav_0", "source": {"type": "recording", "path": str(recording)}, "partition": 2,
            "heartbeat_s": 0.1, "edge_timeout_s": 2.0, "records": str(tmp_path / f"{name}.jsonl"),
            "endpoints": endpoints, "replay": "fast",
            "data_plane": {"detector": "shipped:detector.onnx", "features": "none", "onnx_threads": 1}, **values}


def uploads(edge: FakeEdge) -> dict[int, np.ndarray]:
    return {msg.intermediate.header["index"]: np.asarray(msg.intermediate.arrays["positions"], np.float64)
            for name, msg in edge.received if isinstance(msg, wire.Upload)}


def test_a_recorded_drive_with_nmea_places_objects_and_survives_an_unplugged_receiver(small_trace, tmp_path):
    from livemap.realsense import record_frames_to_file

    t0 = math.ceil(time.time() + MARGIN_S)
    frames = [dataclasses.replace(f, t_s=t0 + SLOW * f.t_s) for f in open_trace(small_trace).frames("cav_0")]
    assert len(frames) == FRAMES
    recording = tmp_path / "drive.db3"
    record_frames_to_file(recording, frames)  # and drive.poses.jsonl: the true poses
    truth = [(f.t_s, f.cam_to_world) for f in frames]
    fixes = drive_fixes(truth, np.random.default_rng(23))
    receiver = FakeReceiver(tmp_path / "gnss0")
    pose = {"type": "nmea", "port": str(receiver.link), "baud": 115200, "antenna_height_m": 1.5,
            "reconnect_s": 0.1, "max_age_s": 0.3, "max_gap_s": 1.0}
    try:
        with FakeEdge(small_trace, y=2) as edge, Supervisor(tmp_path) as supervisor:
            config = write_daemon_config(VEHICLE, vehicle_config(
                tmp_path, "live", recording, edge.endpoints(), origin=ORIGIN.model_dump(), pose=pose,
                replay="realtime", replay_start_unix_s=0.0), tmp_path / "live.yaml")
            vehicle = supervisor.start(VEHICLE, config)
            vehicle.wait_ready(MARGIN_S - 2.0)  # the port is open: what is written now is read
            assert time.time() < t0 - 0.5, "the vehicle took too long to start: its first frames would be late"

            def play(segment):
                for fix in segment:
                    # a receiver sends at its own pace: this is the pace, not a wait for a condition
                    time.sleep(max(0.0, fix.t_s - LEAD_S - time.time()))
                    receiver.send([fix])

            play([f for f in fixes if f.t_s <= t0 + SEG1_END_S + 1e-6])
            wait_until(lambda: unread_bytes(receiver.slave) == 0, 5.0, "the receiver's sentences read")
            receiver.unplug()
            vehicle.wait_for(lambda: "lost (" in vehicle.log(), 5.0, "the vehicle noticing the unplugged receiver")
            receiver.plug()
            vehicle.wait_for(lambda: ": back" in vehicle.log(), 5.0, "the vehicle finding the receiver again")
            assert time.time() < t0 + SEG2_START_S - LEAD_S, "the receiver came back too late for this check"
            play([f for f in fixes if f.t_s >= t0 + SEG2_START_S - 1e-6])
            vehicle.wait(60.0)
            log = vehicle.log()
            assert vehicle.returncode == 0, log
            live = uploads(edge)
        with FakeEdge(small_trace, y=2) as edge:
            reference_config = write_daemon_config(VEHICLE, vehicle_config(
                tmp_path, "truth", recording, edge.endpoints()), tmp_path / "truth.yaml")
            rc, reference_log, _ = run_vehicle(reference_config)
            assert rc == 0, reference_log
            reference = uploads(edge)
    finally:
        receiver.close()

    # frames 3, 4, 5 (1.8, 2.4, 3.0 s) fall in the outage: not sent, counted; the others are
    stale = {3, 4, 5}
    records = {r["index"]: r for r in read_records(config)}
    assert sorted(records) == list(range(FRAMES))
    for index, record in records.items():
        expected = ("skipped", "pose_stale") if index in stale else ("applied", None)
        assert (record["status"], record["reason"]) == expected, record
    assert sorted(live) == sorted(set(range(FRAMES)) - stale) and sorted(reference) == list(range(FRAMES))
    assert "pose_stale=3" in log and "gnss_disconnects=1" in log and "nmea_bad" not in log, log

    errors, bounds = [], []
    for index in live:
        placed, true = live[index], reference[index]
        assert placed.shape == true.shape and len(true) > 0, index  # the same detections, placed apart
        camera = truth[index][1][:3, 3]
        distance_m = np.hypot(*(true[:, :2] - camera[:2]).T)
        errors.append(np.linalg.norm(placed - true, axis=1))
        bounds.append(4 * SIGMA_POS_M + 4 * math.radians(SIGMA_HEADING_DEG) * distance_m)
    errors, bounds = np.concatenate(errors), np.concatenate(bounds)
    assert np.all(errors <= bounds), list(zip(errors.round(3), bounds.round(3)))
    assert errors.mean() > 0.05  # the poses are the receiver's, noise and all, not the recording's own
