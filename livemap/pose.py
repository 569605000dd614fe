"""Where a live camera is in the world: pose sources behind one protocol, chosen by the vehicle's ``pose:``.

Every source answers ``pose_at(t_s)`` with a ``PoseLookup``: the camera-to-world matrix for a frame taken at
``t_s`` (seconds on the frame's clock), or why there is none (``reason``: a counter name; the frame is not
sent). Types (``livemap.config.PoseConfig``):

* ``nmea`` -> ``NmeaPoseSource``: a GNSS receiver speaking NMEA 0183 on a serial device (pyserial), parsed with
  pynmea2: RMC (time, date, validity, position, course, speed), GGA (fix quality, altitude), VTG (course,
  speed), HDT (true heading from a dual-antenna receiver).
* ``gpsd`` -> ``GpsdPoseSource``: the same receiver shared through gpsd (gpsdclient; TPV reports, ATT's
  heading).
* ``static`` -> ``StaticPoseSource``: a fixed roadside camera.
* ``sidecar`` -> ``SidecarPoseSource``: a recording's JSON-lines camera-to-world poses.

Frames
------
World coordinates are a local east-north-up frame (``EnuFrame``, pymap3d) anchored at the configured WGS84
``origin``, the same on the edge and every vehicle, so a map position means one place everywhere: x east,
y north, z up, metres (``livemap.geometry``'s world). A vehicle's pose is its antenna's position and its
heading (yaw only: one antenna gives no pitch or roll); the camera's pose adds the mount
(``MountConfig``: lever arm and rotation in the vehicle frame, x forward, y left, z up).

Time
----
GNSS fixes are stamped with the receiver's UTC time (Unix seconds). A frame is matched to them by its own
timestamp, which for a live RealSense camera is the host's clock (the camera's global time,
``livemap.realsense``), so the two agree to the host's clock discipline (NTP or the receiver's PPS). A frame
between two fixes at most ``max_gap_s`` apart gets the pose interpolated between them; a frame after the
newest fix by at most ``max_age_s`` gets the pose extrapolated at the last velocity; any other frame is
``pose_stale``; a frame whose fixes the receiver marks invalid (RMC status V, GGA quality 0) is ``no_fix``; a
valid position without a heading yet (standing still since start, with no HDT) is ``no_heading``.

A receiver that disappears (USB unplugged, gpsd gone) is looked for again every ``reconnect_s``; while it is
gone the frames turn ``pose_stale`` and the counters say why (``gnss_disconnects``).
"""

from __future__ import annotations

import abc
import bisect
import collections
import dataclasses
import datetime as dt
import importlib
import logging
import math
import socket
import threading
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, NamedTuple, Protocol, Sequence, runtime_checkable

import numpy as np

from livemap.config import (
    GpsdPoseConfig,
    MountConfig,
    NmeaPoseConfig,
    PoseConfig,
    SidecarPoseConfig,
    StaticPoseConfig,
    Wgs84Point,
    _GnssPoseConfig,
)
from livemap.geometry import camera_pose
from livemap.trace import TraceError, _matrix4, read_jsonl

log = logging.getLogger("livemap.pose")

DEFAULT_POSE_TOLERANCE_S = 0.05
KNOTS_TO_MPS = 1852.0 / 3600.0
TRACK_HORIZON_S = 60.0  # fixes older than this behind the newest are forgotten


class PoseSourceError(RuntimeError):
    """A pose source cannot be opened (no such device, gpsd not answering); the message names it."""


class PoseNotFoundError(TraceError):
    """No pose in a sidecar lies within the tolerance of a frame's time."""


class PoseLookup(NamedTuple):
    cam_to_world: np.ndarray | None
    reason: str | None = None  # None with a pose; else the counter the frame is counted under


# ---------------------------------------------------------------------------------------------- frames


class EnuFrame:
    """The local east-north-up frame at a WGS84 origin (pymap3d's geodetic2enu on the WGS84 ellipsoid)."""

    def __init__(self, origin: Wgs84Point):
        import pymap3d  # the vehicle extra; only WGS84 poses need it

        self._pymap3d = pymap3d
        self.origin = origin

    def to_enu(self, latitude_deg: float, longitude_deg: float, height_m: float) -> np.ndarray:
        o = self.origin
        return np.array(self._pymap3d.geodetic2enu(latitude_deg, longitude_deg, height_m,
                                                   o.latitude_deg, o.longitude_deg, o.height_m), dtype=np.float64)

    def to_wgs84(self, east_m: float, north_m: float, up_m: float) -> tuple[float, float, float]:
        o = self.origin
        lat, lon, h = self._pymap3d.enu2geodetic(east_m, north_m, up_m, o.latitude_deg, o.longitude_deg, o.height_m)
        return float(lat), float(lon), float(h)


def yaw_from_heading(heading_deg: float) -> float:
    """A compass heading (degrees clockwise from north) as the world's yaw (radians from east, counter-clockwise)."""
    return math.radians(90.0 - heading_deg)


def heading_from_yaw(yaw_rad: float) -> float:
    return (90.0 - math.degrees(yaw_rad)) % 360.0


def mount_matrix(mount: MountConfig) -> np.ndarray:
    """Camera-to-vehicle: the camera's axes (up, right, forward) and position in the vehicle frame."""
    m = camera_pose(mount.lever_arm_m, math.radians(mount.yaw_deg), math.radians(mount.pitch_deg))
    if mount.roll_deg:
        c, s = math.cos(math.radians(mount.roll_deg)), math.sin(math.radians(mount.roll_deg))
        # clockwise about the view (camera Z): up turns towards right
        roll = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        m[:3, :3] = m[:3, :3] @ roll
    return m


def vehicle_matrix(position_m, yaw_rad: float) -> np.ndarray:
    """Vehicle-to-world for a vehicle at ``position_m`` facing ``yaw_rad`` (level: no pitch or roll)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    m = np.eye(4)
    m[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    m[:3, 3] = np.asarray(position_m, dtype=np.float64)
    return m


# ---------------------------------------------------------------------------------------------- sidecars


class PoseTable:
    """Camera-to-world poses by time (a recording's JSON-lines sidecar), looked up by the nearest ``t_s``."""

    def __init__(self, t_s: Sequence[float], cam_to_world: Sequence[np.ndarray], source: str = "poses"):
        order = np.argsort(np.asarray(t_s, dtype=np.float64), kind="stable")
        self.t_s = [float(t_s[i]) for i in order]
        self.cam_to_world = [np.asarray(cam_to_world[i], dtype=np.float64) for i in order]
        self.source = source

    @classmethod
    def from_file(cls, path) -> "PoseTable":
        """Read a JSON-lines sidecar (one ``{"t_s": float, "cam_to_world": [[4x4]]}`` per line); errors name the
        file and line."""
        path = Path(path)
        times, matrices = [], []
        for line_no, row in read_jsonl(path, "no poses sidecar"):
            where = f"{path}:{line_no}"
            try:
                t_s = float(row["t_s"])
            except (KeyError, TypeError, ValueError):
                raise TraceError(f"{where}: pose needs a numeric t_s") from None
            if not math.isfinite(t_s):
                raise TraceError(f"{where}: t_s must be finite, got {t_s}")
            if "cam_to_world" not in row:
                raise TraceError(f"{where}: pose needs cam_to_world")
            times.append(t_s)
            matrices.append(_matrix4(row["cam_to_world"], where))
        if not times:
            raise TraceError(f"{path}: no poses")
        return cls(times, matrices, source=str(path))

    def at(self, t_s: float, tolerance_s: float = DEFAULT_POSE_TOLERANCE_S) -> np.ndarray:
        """The pose nearest ``t_s``; ``PoseNotFoundError`` when none lies within ``tolerance_s``."""
        i = bisect.bisect_left(self.t_s, t_s)
        candidates = [j for j in (i - 1, i) if 0 <= j < len(self.t_s)]
        best = min(candidates, key=lambda j: abs(self.t_s[j] - t_s))
        gap_s = abs(self.t_s[best] - t_s)
        if not gap_s <= tolerance_s:
            raise PoseNotFoundError(f"{self.source}: no pose within {tolerance_s} s of t_s={t_s:.6f} "
                                    f"(nearest at {self.t_s[best]:.6f}, {gap_s:.6f} s away)")
        return self.cam_to_world[best].copy()


# ---------------------------------------------------------------------------------------------- fixes


@dataclass(frozen=True)
class Fix:
    """One receiver epoch: what its sentences (or gpsd's report) said about one instant."""

    t_s: float  # Unix seconds (the receiver's UTC)
    valid: bool
    latitude_deg: float | None = None
    longitude_deg: float | None = None
    height_m: float | None = None  # ellipsoidal (GGA's altitude plus its geoid separation)
    course_deg: float | None = None  # over ground, clockwise from true north
    speed_mps: float | None = None
    heading_deg: float | None = None  # true heading (HDT, ATT): where the vehicle points, moving or not


class NmeaDecoder:
    """NMEA 0183 lines -> ``Fix`` per epoch. Sentences of one epoch share its time of day (RMC, GGA) or come
    after one of them (VTG, HDT carry no time and join the epoch before them); each gives the epoch's fix as
    known so far (a later sentence of the same epoch gives it again, more complete: ``PoseTrack.add``
    replaces it). The date is
    the last RMC's, else the host's UTC date nearest the time of day. Counters: ``nmea_sentences``,
    ``nmea_bad`` (checksum or syntax), ``nmea_ignored`` (other sentence types)."""

    def __init__(self, counters: collections.Counter | None = None, now_unix_s: Callable[[], float] | None = None):
        import pynmea2  # the vehicle extra

        self._pynmea2 = pynmea2
        self.counters = counters if counters is not None else collections.Counter()
        self._now = now_unix_s or (lambda: dt.datetime.now(dt.timezone.utc).timestamp())
        self._date: dt.date | None = None
        self._epoch: dict | None = None  # the current epoch's fields; "tod": its time of day

    def feed(self, line: str) -> Fix | None:
        line = line.strip()
        if not line.startswith(("$", "!")):
            return None
        try:
            msg = self._pynmea2.parse(line, check=True)
        except (self._pynmea2.ParseError, ValueError, TypeError, AttributeError):
            self.counters["nmea_bad"] += 1
            return None
        self.counters["nmea_sentences"] += 1
        kind = getattr(msg, "sentence_type", "")
        try:
            if kind == "RMC":
                return self._rmc(msg)
            if kind == "GGA":
                return self._gga(msg)
            if kind == "VTG":
                return self._vtg(msg)
            if kind == "HDT":
                return self._hdt(msg)
            self.counters["nmea_ignored"] += 1
        except (ValueError, TypeError, AttributeError):  # a field pynmea2 parsed but cannot read as a number
            self.counters["nmea_bad"] += 1
        return None

    # -- sentences

    def _start(self, tod: dt.time | None) -> dict | None:
        if tod is None:
            return None
        if self._epoch is None or self._epoch["tod"] != tod:
            self._epoch = {"tod": tod, "valid": True}
        return self._epoch

    def _rmc(self, msg) -> Fix | None:
        if msg.datestamp is not None:
            self._date = msg.datestamp
        epoch = self._start(msg.timestamp)
        if epoch is None:
            return None
        mode = getattr(msg, "mode_indicator", None)
        epoch["valid"] &= msg.status == "A" and mode != "N"
        self._position(epoch, msg)
        if msg.true_course is not None:
            epoch["course_deg"] = float(msg.true_course)
        if msg.spd_over_grnd is not None:
            epoch["speed_mps"] = float(msg.spd_over_grnd) * KNOTS_TO_MPS
        return self._fix(epoch)

    def _gga(self, msg) -> Fix | None:
        epoch = self._start(msg.timestamp)
        if epoch is None:
            return None
        epoch["valid"] &= bool(msg.gps_qual) and int(msg.gps_qual) > 0
        self._position(epoch, msg)
        if msg.altitude is not None:
            epoch["height_m"] = float(msg.altitude) + float(msg.geo_sep or 0.0)
        return self._fix(epoch)

    def _vtg(self, msg) -> Fix | None:
        if self._epoch is None:
            return None
        if msg.true_track is not None:
            self._epoch["course_deg"] = float(msg.true_track)
        if msg.spd_over_grnd_kmph is not None:
            self._epoch["speed_mps"] = float(msg.spd_over_grnd_kmph) / 3.6
        return self._fix(self._epoch)

    def _hdt(self, msg) -> Fix | None:
        if self._epoch is None or msg.heading is None or not str(msg.heading).strip():
            return None
        self._epoch["heading_deg"] = float(msg.heading)
        return self._fix(self._epoch)

    @staticmethod
    def _position(epoch: dict, msg) -> None:
        if msg.lat and msg.lon:
            epoch["latitude_deg"], epoch["longitude_deg"] = float(msg.latitude), float(msg.longitude)

    def _fix(self, epoch: dict) -> Fix:
        tod: dt.time = epoch["tod"]
        now = self._now()
        if self._date is not None:
            date = self._date
        else:  # no RMC yet: the host's date that puts the time of day nearest now
            today = dt.datetime.fromtimestamp(now, dt.timezone.utc).date()
            date = min((today + dt.timedelta(days=d) for d in (-1, 0, 1)),
                       key=lambda d: abs(_unix(d, tod) - now))
        has_position = "latitude_deg" in epoch
        return Fix(t_s=_unix(date, tod), valid=epoch["valid"] and has_position,
                   latitude_deg=epoch.get("latitude_deg"), longitude_deg=epoch.get("longitude_deg"),
                   height_m=epoch.get("height_m"), course_deg=epoch.get("course_deg"),
                   speed_mps=epoch.get("speed_mps"), heading_deg=epoch.get("heading_deg"))


def _unix(date: dt.date, tod: dt.time) -> float:
    tz = tod.tzinfo or dt.timezone.utc
    return dt.datetime.combine(date, tod.replace(tzinfo=tz)).timestamp()


def nmea_sentences(fix: Fix, talker: str = "GP") -> list[str]:
    """A fix as a receiver would send it: RMC, GGA (with ``height_m`` as altitude, no geoid separation) and,
    with a heading, HDT; checksummed by pynmea2. Positions to 1e-6 minutes (about 2 mm), time to 10 ms. For
    replaying recorded drives and for tests."""
    import pynmea2

    when = dt.datetime.fromtimestamp(round(fix.t_s, 2), dt.timezone.utc)
    hhmmss = when.strftime("%H%M%S") + f".{when.microsecond // 10000:02d}"

    def angle(value: float, degree_digits: int, signs: str) -> tuple[str, str]:
        minutes_total = round(abs(value) * 60.0, 6)
        degrees, minutes = divmod(minutes_total, 60.0)
        return f"{int(degrees):0{degree_digits}d}{minutes:09.6f}", signs[0] if value >= 0 else signs[1]

    lat, ns = angle(fix.latitude_deg or 0.0, 2, "NS") if fix.latitude_deg is not None else ("", "")
    lon, ew = angle(fix.longitude_deg or 0.0, 3, "EW") if fix.longitude_deg is not None else ("", "")
    speed_kn = "" if fix.speed_mps is None else f"{fix.speed_mps / KNOTS_TO_MPS:.3f}"
    course = "" if fix.course_deg is None else f"{fix.course_deg % 360.0:.3f}"
    status, quality = ("A", "1") if fix.valid else ("V", "0")
    sentences = [
        pynmea2.RMC(talker, "RMC", (hhmmss, status, lat, ns, lon, ew, speed_kn, course, when.strftime("%d%m%y"),
                                    "", "", "A" if fix.valid else "N")),
        pynmea2.GGA(talker, "GGA", (hhmmss, lat, ns, lon, ew, quality, "12", "0.8",
                                    "" if fix.height_m is None else f"{fix.height_m:.3f}", "M", "0.0", "M", "", "")),
    ]
    if fix.heading_deg is not None:
        sentences.append(pynmea2.HDT(talker, "HDT", (f"{fix.heading_deg % 360.0:.3f}", "T")))
    return [str(sentence) for sentence in sentences]


def fix_from_tpv(report: dict) -> Fix | None:
    """A gpsd TPV report as a ``Fix`` (None without a time). Its ``mode`` 2 or 3 is a fix; ``status`` 0 is not."""
    when = report.get("time")
    if not isinstance(when, str):
        return None
    try:
        t_s = dt.datetime.fromisoformat(when.replace("Z", "+00:00")).timestamp()
    except ValueError:
        return None

    def number(key: str) -> float | None:
        value = report.get(key)
        return float(value) if isinstance(value, (int, float)) and math.isfinite(value) else None

    lat, lon = number("lat"), number("lon")
    valid = report.get("mode") in (2, 3) and report.get("status", 1) != 0 and lat is not None and lon is not None
    height = number("altHAE")
    if height is None and number("altMSL") is not None:
        height = number("altMSL") + (number("geoidSep") or 0.0)
    return Fix(t_s=t_s, valid=bool(valid), latitude_deg=lat, longitude_deg=lon, height_m=height,
               course_deg=number("track"), speed_mps=number("speed"))


# ---------------------------------------------------------------------------------------------- the track


class _Sample(NamedTuple):
    t_s: float
    valid: bool
    position_m: np.ndarray | None  # the antenna in the local frame
    yaw_rad: float | None


class PoseTrack:
    """A vehicle's poses by time (thread-safe: a reader thread adds, the frame loop looks up)."""

    def __init__(self, max_age_s: float, max_gap_s: float, horizon_s: float = TRACK_HORIZON_S):
        self.max_age_s, self.max_gap_s, self.horizon_s = float(max_age_s), float(max_gap_s), float(horizon_s)
        self._samples: deque[_Sample] = deque()
        self._lock = threading.Lock()

    def add(self, t_s: float, valid: bool, position_m=None, yaw_rad: float | None = None) -> bool:
        """One epoch. The same time again replaces it (a more complete epoch); an older one is refused (False)."""
        sample = _Sample(float(t_s), bool(valid) and position_m is not None,
                         None if position_m is None else np.asarray(position_m, np.float64), yaw_rad)
        with self._lock:
            if self._samples and sample.t_s < self._samples[-1].t_s:
                return False
            if self._samples and sample.t_s == self._samples[-1].t_s:
                self._samples.pop()
            self._samples.append(sample)
            while self._samples[0].t_s < sample.t_s - self.horizon_s:
                self._samples.popleft()
        return True

    def newest_s(self) -> float | None:
        with self._lock:
            return self._samples[-1].t_s if self._samples else None

    def at(self, t_s: float) -> tuple[np.ndarray, float] | str:
        """``(position_m, yaw_rad)`` of the vehicle at ``t_s``, or the reason there is none."""
        with self._lock:
            samples = list(self._samples)
        times = [s.t_s for s in samples]
        i = bisect.bisect_right(times, t_s)
        before = samples[i - 1] if i > 0 else None
        after = samples[i] if i < len(samples) else None
        if before is not None and before.t_s == t_s:  # at a fix: that fix alone
            after = None
        if before is not None and after is not None and after.t_s - before.t_s <= self.max_gap_s:
            if not (before.valid and after.valid):
                return "no_fix"
            if before.yaw_rad is None or after.yaw_rad is None:
                return "no_heading"
            return _between(before, after, (t_s - before.t_s) / (after.t_s - before.t_s))
        if before is not None and t_s - before.t_s <= self.max_age_s:
            if not before.valid:
                return "no_fix"
            if before.yaw_rad is None:
                return "no_heading"
            earlier = samples[i - 2] if i > 1 and before.t_s != t_s else None
            if earlier is not None and earlier.valid and earlier.yaw_rad is not None and \
                    0.0 < before.t_s - earlier.t_s <= self.max_gap_s:  # on at the last velocity
                return _between(earlier, before, (t_s - earlier.t_s) / (before.t_s - earlier.t_s))
            return before.position_m.copy(), before.yaw_rad
        return "pose_stale"


def _between(a: _Sample, b: _Sample, w: float) -> tuple[np.ndarray, float]:
    """Linear in position and in the shorter way round in yaw; ``w`` > 1 extrapolates."""
    turn = math.remainder(b.yaw_rad - a.yaw_rad, math.tau)
    return a.position_m + w * (b.position_m - a.position_m), math.remainder(a.yaw_rad + w * turn, math.tau)


# ---------------------------------------------------------------------------------------------- sources


@runtime_checkable
class PoseSource(Protocol):
    counters: collections.Counter

    def open(self) -> None: ...  # raises PoseSourceError naming the device

    def pose_at(self, t_s: float) -> PoseLookup: ...

    def close(self) -> None: ...


class StaticPoseSource:
    """A fixed camera: one pose at every time."""

    def __init__(self, cam_to_world: np.ndarray):
        self.cam_to_world = np.asarray(cam_to_world, np.float64)
        self.counters: collections.Counter = collections.Counter()

    @classmethod
    def from_config(cls, config: StaticPoseConfig, origin: Wgs84Point | None) -> "StaticPoseSource":
        if config.position is not None:
            p = config.position
            position = EnuFrame(origin).to_enu(p.latitude_deg, p.longitude_deg, p.height_m)
        else:
            position = np.asarray(config.enu_m, np.float64)
        return cls(vehicle_matrix(position, yaw_from_heading(config.heading_deg)) @ mount_matrix(config.mount))

    def open(self) -> None:
        """Nothing to open."""

    def pose_at(self, t_s: float) -> PoseLookup:
        return PoseLookup(self.cam_to_world.copy())

    def close(self) -> None:
        """Nothing to release."""


class SidecarPoseSource:
    """A recording's JSON-lines camera-to-world poses, the nearest within ``tolerance_s`` (else ``no_pose``)."""

    def __init__(self, path, tolerance_s: float):
        self.path, self.tolerance_s = path, float(tolerance_s)
        self.table = None
        self.counters: collections.Counter = collections.Counter()

    @classmethod
    def from_config(cls, config: SidecarPoseConfig, origin: Wgs84Point | None) -> "SidecarPoseSource":
        return cls(config.path, config.tolerance_s)

    def open(self) -> None:
        try:
            self.table = PoseTable.from_file(self.path)
        except TraceError as exc:
            raise PoseSourceError(str(exc)) from None

    def pose_at(self, t_s: float) -> PoseLookup:
        try:
            return PoseLookup(self.table.at(t_s, self.tolerance_s))
        except PoseNotFoundError:
            return PoseLookup(None, "no_pose")

    def close(self) -> None:
        """Nothing to release: the file was read at open."""


class GnssPoseSource(abc.ABC):
    """Fixes from a receiver, read on a thread, into a ``PoseTrack``; ``pose_at`` adds the mount.

    Subclasses give ``_connect()`` (raises ``OSError`` or ``PoseSourceError`` when the receiver is not
    there), ``_fixes(connection)`` (the fixes until the connection fails or ``close()``) and ``_disconnect``.
    Counters: ``gnss_fixes``, ``gnss_invalid``, ``gnss_out_of_order``, ``gnss_disconnects``, and the decoder's.
    """

    name = "GNSS receiver"

    def __init__(self, config: _GnssPoseConfig, origin: Wgs84Point):
        self.config = config
        self.frame = EnuFrame(origin)
        self.mount = mount_matrix(config.mount)
        self.track = PoseTrack(config.max_age_s, config.max_gap_s)
        self.counters: collections.Counter = collections.Counter()
        self._yaw_rad: float | None = None  # the last heading, held while the vehicle stands
        self._last_epoch: tuple[float | None, bool] = (None, False)  # (t_s, valid) of the newest epoch
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._connection = None
        self._clock_warned = False

    def open(self) -> None:
        """Connect once (a receiver missing at start is an error naming it), then read on a thread."""
        if self._thread is not None:
            return
        try:
            self._connection = self._connect()
        except (OSError, PoseSourceError) as exc:
            raise PoseSourceError(f"{self.describe()}: {exc}") from None
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="pose-reader", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        connection, self._connection = self._connection, None
        if connection is not None:
            self._disconnect(connection)
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    def describe(self) -> str:
        return self.name

    def _run(self) -> None:
        connection = self._connection
        while not self._stop.is_set():
            if connection is None:
                try:
                    connection = self._connect()
                except Exception:  # noqa: BLE001 -- not there yet: the thread must live on to look again
                    self._stop.wait(self.config.reconnect_s)
                    continue
                self._connection = connection
                log.info("%s: back", self.describe())
            try:
                for fix in self._fixes(connection):
                    self.add_fix(fix)
                    if self._stop.is_set():
                        break
                reason = "ended"
            except Exception as exc:  # noqa: BLE001 -- unplugged, gpsd gone: counted, and looked for again
                reason = str(exc) or type(exc).__name__
            if self._stop.is_set():
                break
            self.counters["gnss_disconnects"] += 1
            log.warning("%s: lost (%s); frames are not sent until it is back (looking every %g s)",
                        self.describe(), reason, self.config.reconnect_s)
            self._connection = None
            self._disconnect(connection)
            connection = None
            self._stop.wait(self.config.reconnect_s)

    def add_fix(self, fix: Fix) -> None:
        """One epoch into the track: the antenna's local position and the vehicle's heading. The counters count
        epochs (``gnss_fixes``; ``gnss_invalid`` those without a valid fix), not the sentences that made them."""
        new_epoch = fix.t_s != self._last_epoch[0]
        if not fix.valid:
            if new_epoch or self._last_epoch[1]:
                self.counters["gnss_invalid"] += 1
            added = self.track.add(fix.t_s, False)
        else:
            if self.config.antenna_height_m is not None or fix.height_m is None:
                position = self.frame.to_enu(fix.latitude_deg, fix.longitude_deg, self.frame.origin.height_m)
                position[2] = self.config.antenna_height_m or 0.0
            else:
                position = self.frame.to_enu(fix.latitude_deg, fix.longitude_deg, fix.height_m)
            self._update_heading(fix)
            added = self.track.add(fix.t_s, True, position, self._yaw_rad)
        if not added:
            self.counters["gnss_out_of_order"] += 1
            return
        if new_epoch:
            self.counters["gnss_fixes"] += 1
        self._last_epoch = (fix.t_s, fix.valid)

    def _update_heading(self, fix: Fix) -> None:
        mode = self.config.heading
        if fix.heading_deg is not None and mode in ("auto", "hdt"):
            self._yaw_rad = yaw_from_heading(fix.heading_deg)
        elif mode in ("auto", "course") and fix.course_deg is not None and fix.speed_mps is not None and \
                fix.speed_mps >= self.config.min_course_speed_mps:
            self._yaw_rad = yaw_from_heading(fix.course_deg)

    def pose_at(self, t_s: float) -> PoseLookup:
        found = self.track.at(t_s)
        if isinstance(found, str):
            newest = self.track.newest_s()
            if newest is not None and abs(t_s - newest) > 3600.0 and not self._clock_warned:
                self._clock_warned = True
                log.warning("%s: a frame at t=%.3f is %.0f s from the newest fix (%.3f): are the camera's and the "
                            "receiver's clocks one clock (the camera's global time, UTC)?", self.describe(), t_s,
                            t_s - newest, newest)
            return PoseLookup(None, found)
        position, yaw = found
        return PoseLookup(vehicle_matrix(position, yaw) @ self.mount)

    # -- what a receiver's transport provides (NmeaPoseSource: a serial port; GpsdPoseSource: gpsd)
    @abc.abstractmethod
    def _connect(self):
        """Open the receiver: a connection, or OSError / PoseSourceError (looked for again after reconnect_s)."""

    @abc.abstractmethod
    def _fixes(self, connection) -> Iterable[Fix]:
        """The receiver's fixes as they come, until it goes away."""

    @abc.abstractmethod
    def _disconnect(self, connection) -> None:
        """Close what ``_connect`` opened."""


class NmeaPoseSource(GnssPoseSource):
    """NMEA 0183 from a serial device (pyserial), decoded by ``NmeaDecoder``."""

    name = "GNSS receiver"
    READ_TIMEOUT_S = 0.2  # a read returns this often so that close() is seen

    def __init__(self, config: NmeaPoseConfig, origin: Wgs84Point):
        super().__init__(config, origin)
        self.decoder = NmeaDecoder(self.counters)

    @classmethod
    def from_config(cls, config: NmeaPoseConfig, origin: Wgs84Point | None) -> "NmeaPoseSource":
        return cls(config, origin)

    def describe(self) -> str:
        return f"GNSS receiver at {self.config.port}"

    def _connect(self):
        import serial  # pyserial: the vehicle extra

        try:
            return serial.Serial(str(self.config.port), self.config.baud, timeout=self.READ_TIMEOUT_S)
        except Exception as exc:  # noqa: BLE001 -- SerialException, and termios.error from a device going away
            raise PoseSourceError(str(exc) or type(exc).__name__) from None

    def _fixes(self, connection) -> Iterable[Fix]:
        import serial

        pending = b""
        while not self._stop.is_set():
            try:
                chunk = connection.readline()
            except (serial.SerialException, TypeError) as exc:  # TypeError: closed under the reader by close()
                raise PoseSourceError(str(exc)) from None
            if not chunk:
                continue
            pending += chunk
            if not pending.endswith(b"\n"):
                if len(pending) > 4096:  # no line ends: not NMEA (wrong baud rate)
                    self.counters["nmea_bad"] += 1
                    pending = b""
                continue
            line, pending = pending.decode("ascii", errors="replace"), b""
            fix = self.decoder.feed(line)
            if fix is not None:
                yield fix

    def _disconnect(self, connection) -> None:
        try:
            connection.close()
        except Exception:  # noqa: BLE001 -- a device already gone may fail to close; nothing to keep
            pass


class GpsdPoseSource(GnssPoseSource):
    """TPV reports (and ATT's heading) from gpsd through gpsdclient."""

    SILENCE_S = 3.0  # gpsd reports every second while it has a receiver: this long without one, it is lost

    def __init__(self, config: GpsdPoseConfig, origin: Wgs84Point):
        super().__init__(config, origin)
        self._heading_deg: float | None = None  # the last ATT heading

    @classmethod
    def from_config(cls, config: GpsdPoseConfig, origin: Wgs84Point | None) -> "GpsdPoseSource":
        return cls(config, origin)

    def describe(self) -> str:
        return f"gpsd at {self.config.host}:{self.config.port}"

    def _connect(self):
        from gpsdclient import GPSDClient  # the vehicle extra

        client = GPSDClient(self.config.host, self.config.port, timeout=self.SILENCE_S)
        lines = client.json_stream(filter=["VERSION", "TPV", "ATT"])
        try:
            next(lines)  # connects; gpsdclient checks that the first line is gpsd's VERSION header
        except StopIteration:
            client.close()
            raise PoseSourceError("gpsd closed the connection") from None
        except OSError as exc:  # refused, timed out, or not gpsd (gpsdclient's EnvironmentError)
            client.close()
            raise PoseSourceError(str(exc).splitlines()[0] if str(exc) else type(exc).__name__) from None
        return client, lines

    def _fixes(self, connection) -> Iterable[Fix]:
        import json

        _client, lines = connection
        for line in lines:  # a silence past SILENCE_S raises TimeoutError (an OSError): the receiver is lost
            try:
                report = json.loads(line)
            except json.JSONDecodeError:
                self.counters["gpsd_bad"] += 1
                continue
            if not isinstance(report, dict):
                self.counters["gpsd_bad"] += 1
                continue
            if report.get("class") == "ATT":
                heading = report.get("heading")
                if isinstance(heading, (int, float)) and math.isfinite(heading):
                    self._heading_deg = float(heading)
                continue
            fix = fix_from_tpv(report)
            if fix is None:
                self.counters["gpsd_bad"] += 1
                continue
            if self._heading_deg is not None:
                fix = dataclasses.replace(fix, heading_deg=self._heading_deg)
            yield fix
        raise PoseSourceError("gpsd closed the connection")

    def _disconnect(self, connection) -> None:
        client = connection[0]
        if client.sock is not None:
            try:
                client.sock.shutdown(socket.SHUT_RDWR)  # wakes a reader blocked on it
            except OSError:
                pass
        client.close()


# type -> "module:class"; the class has ``from_config(config, origin)``.
POSE_SOURCES: dict[str, str] = {
    "nmea": "livemap.pose:NmeaPoseSource",
    "gpsd": "livemap.pose:GpsdPoseSource",
    "static": "livemap.pose:StaticPoseSource",
    "sidecar": "livemap.pose:SidecarPoseSource",
}


def pose_source_class(kind: str) -> type:
    module, _, name = POSE_SOURCES[kind].partition(":")
    return getattr(importlib.import_module(module), name)


def open_pose_source(config: PoseConfig, origin: Wgs84Point | None) -> PoseSource:
    """The pose source a ``pose:`` section names, opened (a receiver connected, a sidecar read). Raises
    ``PoseSourceError`` naming the device or file, ``ImportError`` without the vehicle extra's libraries."""
    source = pose_source_class(config.type).from_config(config, origin)
    source.open()
    return source
