"""Pose sources (``livemap.pose``): the local frame, the mount, NMEA decoding, the track's matching in time, and
the receivers themselves: NMEA replayed through a pseudo-terminal that pyserial reads (unplugged and plugged
back), and gpsd's JSON from a fake gpsd on loopback."""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import math
import os
import pty
import socket
import threading
import tty
from pathlib import Path

import numpy as np
import pytest
from pydantic import TypeAdapter

from livemap.config import MountConfig, PoseConfig, Wgs84Point
from livemap.pose import (
    EnuFrame,
    Fix,
    NmeaDecoder,
    PoseSourceError,
    PoseTrack,
    StaticPoseSource,
    mount_matrix,
    nmea_sentences,
    open_pose_source,
    vehicle_matrix,
    yaw_from_heading,
)
from tools.processes import wait_until

POSE = TypeAdapter(PoseConfig)
ORIGIN = Wgs84Point(latitude_deg=48.137, longitude_deg=11.575, height_m=520.0)
WAIT_S = 10.0  # bound for a reader thread to see what the test wrote


# ---------------------------------------------------------------------------------------------- frames


def test_enu_frame_matches_the_meridian_arc_and_round_trips():
    at_equator = EnuFrame(Wgs84Point(latitude_deg=0.0, longitude_deg=0.0, height_m=0.0))
    # WGS84 meridian radius at the equator a(1 - e^2) = 6335439.327 m: 1e-3 degrees of latitude is 110.5743 m
    east, north, up = at_equator.to_enu(0.001, 0.0, 0.0)
    assert north == pytest.approx(6335439.327 * math.radians(0.001), abs=1e-3) and abs(east) < 1e-9
    # and 1e-3 degrees of longitude there is a * 1e-3 rad = 111.3195 m
    assert at_equator.to_enu(0.0, 0.001, 0.0)[0] == pytest.approx(6378137.0 * math.radians(0.001), abs=1e-3)
    frame = EnuFrame(ORIGIN)
    assert np.allclose(frame.to_enu(48.137, 11.575, 520.0), 0.0, atol=1e-9)
    lat, lon, h = frame.to_wgs84(120.0, -35.5, 1.5)
    assert np.allclose(frame.to_enu(lat, lon, h), [120.0, -35.5, 1.5], atol=1e-6)


def test_mount_and_heading_place_the_camera():
    assert yaw_from_heading(90.0) == pytest.approx(0.0) and yaw_from_heading(0.0) == pytest.approx(math.pi / 2)
    mount = mount_matrix(MountConfig(lever_arm_m=(2.0, 0.0, 0.5)))
    east = vehicle_matrix([10.0, 20.0, 1.5], yaw_from_heading(90.0)) @ mount  # facing east
    assert np.allclose(east[:3, 3], [12.0, 20.0, 2.0]) and np.allclose(east[:3, 2], [1, 0, 0], atol=1e-12)
    north = vehicle_matrix([10.0, 20.0, 1.5], yaw_from_heading(0.0)) @ mount
    assert np.allclose(north[:3, 3], [10.0, 22.0, 2.0])
    # columns: the camera's up, right and forward (livemap.geometry)
    assert np.allclose(north[:3, :3], [[0, 1, 0], [0, 0, 1], [1, 0, 0]], atol=1e-12)
    left = vehicle_matrix([0, 0, 0], yaw_from_heading(0.0)) @ mount_matrix(MountConfig(yaw_deg=90.0, pitch_deg=-10.0))
    c, s = math.cos(math.radians(10)), math.sin(math.radians(10))
    assert np.allclose(left[:3, 2], [-c, 0.0, -s], atol=1e-12)  # looks west and down
    rolled = mount_matrix(MountConfig(roll_deg=90.0))  # turned clockwise about its view: its up is the right
    assert np.allclose(rolled[:3, 0], [0, -1, 0], atol=1e-12) and np.allclose(rolled[:3, 1], [0, 0, -1], atol=1e-12)


def test_a_static_pose_from_wgs84_or_enu():
    config = POSE.validate_python({"type": "static", "position": {"latitude_deg": 48.137, "longitude_deg": 11.575,
                                                                   "height_m": 520.0}, "heading_deg": 180.0,
                                   "mount": {"lever_arm_m": [0, 0, 6.0], "pitch_deg": -20.0}})
    pose = open_pose_source(config, ORIGIN)
    m = pose.pose_at(123.0).cam_to_world
    c, s = math.cos(math.radians(20)), math.sin(math.radians(20))
    assert np.allclose(m[:3, 3], [0.0, 0.0, 6.0], atol=1e-6) and np.allclose(m[:3, 2], [0.0, -c, -s], atol=1e-9)
    enu = open_pose_source(POSE.validate_python({"type": "static", "enu_m": [5, 6, 7]}), None)
    assert isinstance(enu, StaticPoseSource)
    assert np.allclose(enu.pose_at(0.0).cam_to_world[:3, 3], [5, 6, 7]) and enu.pose_at(1e9).reason is None


def test_a_sidecar_pose_source(tmp_path):
    path = tmp_path / "poses.jsonl"
    path.write_text("".join(json.dumps({"t_s": t, "cam_to_world": (np.eye(4) * (1 + t)).tolist()}) + "\n"
                            for t in (0.0, 1.0)))
    pose = open_pose_source(POSE.validate_python({"type": "sidecar", "path": str(path), "tolerance_s": 0.1}), None)
    assert np.array_equal(pose.pose_at(1.05).cam_to_world, np.eye(4) * 2)
    assert pose.pose_at(0.5) == (None, "no_pose")
    with pytest.raises(PoseSourceError, match=r"none\.jsonl: missing \(no poses sidecar\)"):
        open_pose_source(POSE.validate_python({"type": "sidecar", "path": str(tmp_path / "none.jsonl")}), None)


# ---------------------------------------------------------------------------------------------- NMEA


RMC = "$GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W*6A"
GGA = "$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47"


def test_nmea_decoder_merges_an_epoch():
    decoder = NmeaDecoder()
    first = decoder.feed(RMC)
    t_s = dt.datetime(1994, 3, 23, 12, 35, 19, tzinfo=dt.timezone.utc).timestamp()
    assert first == Fix(t_s=t_s, valid=True, latitude_deg=48.1173, longitude_deg=11.516666666666667,
                        course_deg=84.4, speed_mps=pytest.approx(22.4 * 1852 / 3600, rel=1e-15))
    merged = decoder.feed(GGA)
    assert merged.t_s == t_s and merged.height_m == pytest.approx(545.4 + 46.9) and merged.course_deg == 84.4
    assert decoder.feed("$GPHDT,274.07,T*03").heading_deg == 274.07
    assert decoder.feed(RMC[:-2] + "00") is None  # a wrong checksum
    assert decoder.feed("$GPGSA,A,3,04,05,,09,12,,,24,,,,,2.5,1.3,2.1*39") is None
    assert decoder.feed("garbage") is None
    assert dict(decoder.counters) == {"nmea_sentences": 4, "nmea_bad": 1, "nmea_ignored": 1}


def test_nmea_without_a_fix_is_invalid():
    decoder = NmeaDecoder()
    assert decoder.feed(_checksummed("$GPRMC,123520,V,,,,,,,230394,,,N*")).valid is False
    fix = decoder.feed(_checksummed("$GPGGA,123521,4807.038,N,01131.000,E,0,00,,,M,,M,,*"))
    assert fix.valid is False and fix.t_s == dt.datetime(1994, 3, 23, 12, 35, 21, tzinfo=dt.timezone.utc).timestamp()


def _checksummed(sentence: str) -> str:
    """``$...*`` with its checksum (the XOR of the characters between ``$`` and ``*``) appended."""
    value = 0
    for char in sentence[1:-1]:
        value ^= ord(char)
    return f"{sentence}{value:02X}"


def test_a_gga_before_any_rmc_takes_the_hosts_date():
    now = dt.datetime(2027, 1, 15, 0, 0, 5, tzinfo=dt.timezone.utc).timestamp()
    decoder = NmeaDecoder(now_unix_s=lambda: now)
    fix = decoder.feed(_checksummed("$GPGGA,235959,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*"))  # yesterday
    assert fix.t_s == now - 6.0


def test_written_sentences_decode_to_the_same_fix():
    fix = Fix(t_s=1.8e9 + 0.37, valid=True, latitude_deg=-33.8688123, longitude_deg=151.2092956, height_m=58.25,
              course_deg=359.5, speed_mps=13.9, heading_deg=2.25)
    decoder = NmeaDecoder()
    fixes = [decoder.feed(line) for line in nmea_sentences(fix)]
    last = fixes[-1]
    assert len(fixes) == 3 and last.t_s == pytest.approx(fix.t_s, abs=1e-6) and last.valid
    assert last.latitude_deg == pytest.approx(fix.latitude_deg, abs=1e-6 / 60 * 1.01)
    assert last.longitude_deg == pytest.approx(fix.longitude_deg, abs=1e-6 / 60 * 1.01)
    assert (last.height_m, last.course_deg, last.heading_deg) == (58.25, 359.5, 2.25)
    assert last.speed_mps == pytest.approx(13.9, abs=0.0005 * 1852 / 3600)
    invalid = [decoder.feed(line) for line in nmea_sentences(Fix(t_s=1.8e9 + 1, valid=False))]
    assert [f.valid for f in invalid] == [False, False]


# ---------------------------------------------------------------------------------------------- the track


def test_track_interpolates_extrapolates_and_goes_stale():
    track = PoseTrack(max_age_s=0.3, max_gap_s=1.0)
    track.add(10.0, True, [0.0, 0.0, 1.5], math.radians(350))
    track.add(10.1, True, [1.0, 2.0, 1.5], math.radians(10))
    position, yaw = track.at(10.05)
    assert np.allclose(position, [0.5, 1.0, 1.5]) and math.remainder(yaw, math.tau) == pytest.approx(0.0, abs=1e-12)
    position, yaw = track.at(10.3)  # past the newest: on at the last velocity
    assert np.allclose(position, [3.0, 6.0, 1.5]) and yaw == pytest.approx(math.radians(50))  # 350 + 3 x 20
    assert track.at(10.41) == "pose_stale"
    assert track.at(9.99) == "pose_stale"  # before the first fix
    track.add(12.0, True, [5.0, 5.0, 1.5], 0.0)  # 1.9 s later: a gap not interpolated across
    assert track.at(11.0) == "pose_stale"
    assert np.allclose(track.at(12.2)[0], [5.0, 5.0, 1.5])  # one fix since the gap: held
    track.add(12.1, False)
    assert track.at(12.05) == "no_fix" and track.at(12.2) == "no_fix"
    assert track.add(11.5, True, [0, 0, 0], 0.0) is False  # out of order
    track.add(12.1, True, [6.0, 5.0, 1.5], 0.0)  # the same epoch again, now complete
    assert np.allclose(track.at(12.05)[0], [5.5, 5.0, 1.5])
    assert PoseTrack(0.3, 1.0).at(0.0) == "pose_stale"
    heading_less = PoseTrack(0.3, 1.0)
    heading_less.add(1.0, True, [0, 0, 0], None)
    assert heading_less.at(1.0) == "no_heading"


def gnss_config(port, **extra) -> dict:
    return {"type": "nmea", "port": str(port), "baud": 115200, "antenna_height_m": 1.5, "reconnect_s": 0.05,
            "mount": {"lever_arm_m": [1.0, 0.0, 0.2]}, **extra}


def test_course_over_ground_holds_while_standing():
    source = open_pose_source.__globals__["pose_source_class"]("nmea").from_config(
        POSE.validate_python(gnss_config("/dev/null")), ORIGIN)
    frame = EnuFrame(ORIGIN)
    lat, lon, _ = frame.to_wgs84(10.0, 0.0, 0.0)
    source.add_fix(Fix(t_s=1.0, valid=True, latitude_deg=lat, longitude_deg=lon, course_deg=90.0, speed_mps=5.0))
    source.add_fix(Fix(t_s=1.1, valid=True, latitude_deg=lat, longitude_deg=lon, course_deg=200.0, speed_mps=0.2))
    m = source.pose_at(1.1).cam_to_world  # the course of a standing vehicle is noise: east still
    assert np.allclose(m[:3, 3], [11.0, 0.0, 1.7], atol=1e-6) and np.allclose(m[:3, 2], [1, 0, 0], atol=1e-9)
    assert dict(source.counters) == {"gnss_fixes": 2}


# ---------------------------------------------------------------------------------------------- receivers


class FakeReceiver:
    """A GNSS receiver on a pseudo-terminal, reached through a udev-like symlink (``link``) that survives an
    unplug: ``unplug()`` closes the terminal (its reader sees the device go), ``plug()`` makes a new one."""

    def __init__(self, link: Path):
        self.link = link
        self.master = self.slave = None
        self.plug()

    def plug(self) -> None:
        self.master, self.slave = pty.openpty()
        tty.setraw(self.slave)  # no echo, no line editing: bytes as a UART gives them
        tmp = self.link.with_suffix(".new")
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(os.ttyname(self.slave))
        os.replace(tmp, self.link)

    def unplug(self) -> None:
        os.close(self.master)
        os.close(self.slave)
        self.master = self.slave = None

    def send(self, fixes) -> None:
        for fix in fixes:
            os.write(self.master, "".join(line + "\r\n" for line in nmea_sentences(fix)).encode())

    def close(self) -> None:
        if self.master is not None:
            self.unplug()
        self.link.unlink(missing_ok=True)


def fixes_along(frame: EnuFrame, times, start_m, velocity_mps) -> list[Fix]:
    out = []
    for t in times:
        e, n = np.asarray(start_m) + (t - times[0]) * np.asarray(velocity_mps)
        lat, lon, h = frame.to_wgs84(e, n, 0.0)
        speed = float(np.hypot(*velocity_mps))
        course = math.degrees(math.atan2(velocity_mps[0], velocity_mps[1])) % 360.0
        out.append(Fix(t_s=t, valid=True, latitude_deg=lat, longitude_deg=lon, height_m=h, course_deg=course,
                       speed_mps=speed))
    return out


def test_nmea_through_a_pseudo_terminal_unplugged_and_back(tmp_path):
    pytest.importorskip("serial")
    receiver = FakeReceiver(tmp_path / "gnss0")
    source = open_pose_source(POSE.validate_python(gnss_config(receiver.link)), ORIGIN)
    try:
        frame = EnuFrame(ORIGIN)
        t0 = 1.8e9
        receiver.send(fixes_along(frame, [t0 + k * 0.1 for k in range(5)], (0.0, 0.0), (0.0, 10.0)))  # north
        wait_until(lambda: source.counters["gnss_fixes"] == 5 and source.counters["nmea_sentences"] == 10, WAIT_S,
                   "the fixes read through the terminal")
        m = source.pose_at(t0 + 0.25).cam_to_world  # between the 3rd and 4th fix: 2.5 m north, 1 m lever arm
        assert np.allclose(m[:3, 3], [0.0, 3.5, 1.7], atol=0.005) and np.allclose(m[:3, 2], [0, 1, 0], atol=1e-6)
        assert source.pose_at(t0 + 0.75) == (None, "pose_stale")
        receiver.unplug()
        wait_until(lambda: source.counters["gnss_disconnects"] == 1, WAIT_S, "the unplugged receiver noticed")
        receiver.plug()
        resumed = [t0 + 2.0 + k * 0.1 for k in range(3)]
        # the reader reopens the device within reconnect_s and flushes what came before: resend until read
        wait_until(lambda: receiver.send(fixes_along(frame, resumed, (0.0, 20.0), (0.0, 10.0))) or
                   (source.track.newest_s() or 0.0) >= resumed[-1] - 1e-3, WAIT_S, "fixes after the receiver came back",
                   interval_s=0.2)
        m = source.pose_at(resumed[1]).cam_to_world
        assert np.allclose(m[:3, 3], [0.0, 22.0, 1.7], atol=0.005)
        assert source.pose_at(t0 + 1.0) == (None, "pose_stale")  # the outage: no pose across it
        assert source.counters["gnss_disconnects"] == 1 and source.counters["nmea_bad"] == 0
    finally:
        source.close()
        receiver.close()


def test_a_missing_serial_device_is_one_error_naming_it(tmp_path):
    pytest.importorskip("serial")
    port = tmp_path / "ttyNONE"
    with pytest.raises(PoseSourceError, match=f"GNSS receiver at {port}: .*No such file or directory"):
        open_pose_source(POSE.validate_python(gnss_config(port)), ORIGIN)


class FakeGpsd:
    """gpsd's side of the protocol on loopback: the VERSION banner, then the lines the test queues."""

    def __init__(self):
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.lines: list[str] = []
        self.watch: list[bytes] = []
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        with contextlib.suppress(OSError):
            conn, _ = self.server.accept()
            with conn:
                conn.sendall(b'{"class":"VERSION","release":"3.25","rev":"3.25","proto_major":3,"proto_minor":15}\n')
                self.watch.append(conn.recv(1024))
                for line in self.lines:
                    conn.sendall(line.encode() + b"\n")
                conn.recv(1)  # until the client goes

    def close(self) -> None:
        self.server.close()


def test_gpsd_reports_become_poses():
    pytest.importorskip("gpsdclient")
    frame = EnuFrame(ORIGIN)
    lat, lon, h = frame.to_wgs84(30.0, 40.0, 0.0)
    gpsd = FakeGpsd()
    gpsd.lines = [
        json.dumps({"class": "ATT", "device": "/dev/ttyACM0", "heading": 90.0}),
        json.dumps({"class": "TPV", "mode": 3, "time": "2027-01-15T08:00:00.000Z", "lat": lat, "lon": lon,
                    "altHAE": h, "track": 10.0, "speed": 0.0}),
        '{"class":"TPV","mode":3,"time":',  # cut short
        json.dumps({"class": "TPV", "mode": 1, "time": "2027-01-15T08:00:01.000Z"}),
    ]
    config = POSE.validate_python({"type": "gpsd", "port": gpsd.port, "antenna_height_m": 2.0})
    source = open_pose_source(config, ORIGIN)
    try:
        wait_until(lambda: source.counters["gnss_invalid"] == 1, WAIT_S, "gpsd's reports read")
        t_s = dt.datetime(2027, 1, 15, 8, 0, 0, tzinfo=dt.timezone.utc).timestamp()
        m = source.pose_at(t_s).cam_to_world
        assert np.allclose(m[:3, 3], [30.0, 40.0, 2.0], atol=1e-6)
        assert np.allclose(m[:3, 2], [1, 0, 0], atol=1e-9)  # ATT's heading, not the standing vehicle's track
        assert source.pose_at(t_s + 1.0) == (None, "no_fix")
        assert source.counters["gpsd_bad"] == 1 and source.counters["gnss_fixes"] == 2
        assert gpsd.watch and b"?WATCH=" in gpsd.watch[0]
    finally:
        source.close()
        gpsd.close()


def test_gpsd_not_running_is_one_error_naming_it():
    pytest.importorskip("gpsdclient")
    with socket.create_server(("127.0.0.1", 0)) as holder:
        port = holder.getsockname()[1]
    with pytest.raises(PoseSourceError, match=f"gpsd at 127.0.0.1:{port}: .*[Cc]onnection refused"):
        open_pose_source(POSE.validate_python({"type": "gpsd", "port": port}), ORIGIN)
