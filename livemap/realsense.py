"""Intel RealSense frame sources: recordings and live cameras, yielding ``livemap.trace.Frame`` objects.

* ``RealSenseRecordingSource`` plays a recording back, every frame, as fast as it is read, with poses from a
  JSON-lines sidecar (one ``{"t_s": float, "cam_to_world": [[4x4]]}`` per line, ``t_s`` on the clock of the
  colour frames' timestamps).
* ``RealSenseLiveSource`` streams a connected camera through ``rs.pipeline``, with poses from a callable.
* ``record_frames_to_file`` writes frames (say, a synthetic trace) as a recording with ``rs.software_device``
  and ``rs.recorder``, plus the poses sidecar.

Both sources convert with ``frameset_to_frame``: colour to H x W x 3 uint8 RGB, Z16 depth to float32 metres
with the frame's depth units (0 = invalid), intrinsics from the colour stream (float32 in RealSense files;
distortion coefficients are ignored), ``t_s`` from the colour timestamp (ms -> s). Depth is aligned to colour
with ``rs.align(rs.stream.color)``; a recording whose depth already shares the colour stream's size and
intrinsics with identity extrinsics (what ``record_frames_to_file`` writes) is passed through unaligned, which
keeps the playback lossless (aligning even such a recording changes about a tenth of the depth pixels).

What pyrealsense2 2.59.1 does (found by experiment)
----------------------------------------------------
* ``rs.recorder`` writes only rosbag2 files: one SQLite ``.db3`` file (no ``metadata.yaml`` beside it), CDR
  messages on RealSense's topics (``/device_0/sensor_0/Depth_0/image/data/compressedDepth``, ...). Any other
  extension is refused ("Output file must have .db3 extension"). Images are stored as lossless PNG (colour as
  "rgb8; png compressed bgr8", depth as 16-bit PNG), and frame metadata as text: timestamps in ms with 6
  decimals (1 ns), depth units with 6 decimals. Writing runs on a background thread; destroying the recorder
  waits for it (about 25 ms per 741x540 frame pair).
* Playback picks the reader by extension: ``.db3`` is read as rosbag2/SQLite, anything else as a ROS 1 bag
  (older SDKs' ``.bag``; the ROS 1 reader is still built in). So ``.bag`` files from older SDKs are accepted,
  but a ``.db3`` file renamed to ``.bag`` is not. No ``.bag`` file could be written here, so ``.bag`` playback
  is untested.
* ``rs.pipeline`` with ``enable_device_from_file`` is unfit for lossless playback: it lost the first two frames
  of a five-frame recording, its syncer paired colour frame n with depth frame n + 1, and real-time mode can
  only be switched off after ``pipeline.start`` has begun playing. The recording source therefore loads the
  file with ``rs.context().load_device``, calls ``set_real_time(False)`` before any sensor starts, takes frames
  through a bounded queue (the blocked sensor callbacks hold the non-real-time playback back, so a slow reader
  loses nothing), and pairs every colour frame with the depth frame nearest in time.
* Playback starts with the first sensor started, so another sensor's first frames can be lost (about one run
  in three with 2 ms between the starts): the playback is paused while the sensors start, then resumed on a
  helper thread, because ``resume`` can wait (10 s) on the reader thread while it is blocked on the full queue.
* The playback reports "stopped" only after the last frame callback has returned, which marks the end of the
  file. A playback stopped early is still "playing"; when it turns "stopped" at interpreter shutdown, its
  Python status callback aborts the process ("FATAL: exception not rethrown"), so an early stop seeks to the
  end first, and an ``atexit`` hook stops playbacks left running.
"""

from __future__ import annotations

import atexit
import itertools
import json
import os
import queue
import tempfile
import threading
import time
import weakref
from collections import deque
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterable, Iterator, Literal, Sequence, Union

import cv2
import numpy as np
import pyrealsense2 as rs

from livemap.geometry import Intrinsics
from livemap.pose import DEFAULT_POSE_TOLERANCE_S, PoseNotFoundError, PoseTable  # noqa: F401 (re-exported)
from livemap.trace import DEPTH_UNITS_M, Frame, FrameRef, TraceError, _matrix4, depth_m_to_mm, depth_mm_to_m

if TYPE_CHECKING:
    from livemap.config import RealSenseSourceConfig, RecordingSourceConfig

POSES_SUFFIX = ".poses.jsonl"
RECORDING_SUFFIX = ".db3"  # the only format rs.recorder writes in 2.59
SQLITE_MAGIC = b"SQLite format 3\x00"

Align = Union[bool, Literal["auto"]]
PoseProvider = Callable[[float], np.ndarray]


class RealSenseError(RuntimeError):
    """A live RealSense camera is missing or failed."""


def default_poses_path(recording_path) -> Path:
    """The sidecar beside a recording: ``drive.db3`` -> ``drive.poses.jsonl``."""
    return Path(recording_path).with_suffix(POSES_SUFFIX)


# ---------------------------------------------------------------------------------------------- poses


def write_poses(path, t_s: Sequence[float], cam_to_world: Sequence[np.ndarray]) -> Path:
    """Write a poses sidecar atomically (full float precision)."""
    path = Path(path)
    lines = [json.dumps({"t_s": float(t), "cam_to_world": np.asarray(m, dtype=np.float64).tolist()})
             for t, m in zip(t_s, cam_to_world)]
    _write_atomic(path, lambda tmp: tmp.write_text("".join(line + "\n" for line in lines), encoding="utf-8"))
    return path


def _write_atomic(path: Path, write: Callable[[Path], None]) -> None:
    """Call ``write`` on a temporary file beside ``path`` (same suffix), then rename it into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.stem}.tmp-", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        tmp.unlink()  # rs.recorder wants to create its file itself
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


# ---------------------------------------------------------------------------------------------- conversion


def _color_to_rgb(color: "rs.video_frame") -> np.ndarray:
    """A colour frame's pixels as a fresh H x W x 3 uint8 RGB array."""
    fmt = color.get_profile().format()
    data = np.asanyarray(color.get_data())
    if fmt == rs.format.rgb8:
        rgb = data
    elif fmt == rs.format.bgr8:
        rgb = data[..., ::-1]
    elif fmt == rs.format.rgba8:
        rgb = data[..., :3]
    elif fmt == rs.format.bgra8:
        rgb = data[..., 2::-1]
    elif fmt == rs.format.yuyv:
        rgb = cv2.cvtColor(data.reshape(color.get_height(), color.get_width(), 2), cv2.COLOR_YUV2RGB_YUYV)
    elif fmt == rs.format.uyvy:
        rgb = cv2.cvtColor(data.reshape(color.get_height(), color.get_width(), 2), cv2.COLOR_YUV2RGB_UYVY)
    else:
        raise TraceError(f"unsupported colour format {fmt} (expected RGB8, BGR8, RGBA8, BGRA8, YUYV or UYVY)")
    return np.array(rgb, dtype=np.uint8, order="C", copy=True)


def _intrinsics(profile: "rs.stream_profile") -> Intrinsics:
    i = profile.as_video_stream_profile().get_intrinsics()
    return Intrinsics(fx=float(i.fx), fy=float(i.fy), cx=float(i.ppx), cy=float(i.ppy),
                      width=int(i.width), height=int(i.height))


def frameset_to_frame(frameset: "rs.composite_frame", vehicle_id: str, index: int, pose_at: PoseProvider,
                      aligner: "rs.align | None" = None) -> Frame:
    """Convert one RealSense frameset (colour + Z16 depth) to a ``Frame``, aligning depth to colour first
    when ``aligner`` is given. ``pose_at(t_s)`` gives the camera-to-world matrix of the colour frame's time."""
    if aligner is not None:
        frameset = aligner.process(frameset)
    color, depth = frameset.get_color_frame(), frameset.get_depth_frame()
    if not color or not depth:
        raise TraceError("frameset lacks a colour or a depth frame")
    if depth.get_profile().format() != rs.format.z16:
        raise TraceError(f"unsupported depth format {depth.get_profile().format()} (expected Z16)")
    rgb = _color_to_rgb(color)
    depth_m = depth_mm_to_m(np.asanyarray(depth.get_data()), depth.get_units())  # a fresh float32 array
    if depth_m.shape != rgb.shape[:2]:
        raise TraceError(f"depth {depth_m.shape} is not registered to colour {rgb.shape[:2]}: align it")
    t_s = color.get_timestamp() / 1000.0
    return Frame(vehicle_id=vehicle_id, index=index, t_s=t_s, color=rgb, depth_m=depth_m,
                 intrinsics=_intrinsics(color.get_profile()), cam_to_world=np.asarray(pose_at(t_s), np.float64))


class _FramesetMaker:
    """Bundles separate depth and colour frames into one ``rs.composite_frame``."""

    def __init__(self) -> None:
        self._parts: list = []
        self._out: list = []
        self._block = rs.processing_block(self._combine)
        self._block.start(self._out.append)

    def _combine(self, _frame, source) -> None:
        source.frame_ready(source.allocate_composite_frame(self._parts))

    def make(self, depth: "rs.frame", color: "rs.frame") -> "rs.composite_frame":
        self._parts, self._out[:] = [depth, color], []
        self._block.invoke(depth)  # runs _combine on this thread
        self._parts = []
        if not self._out:
            raise TraceError("could not bundle a depth and a colour frame into a frameset")
        return self._out.pop().as_frameset()


# ---------------------------------------------------------------------------------------------- recordings


def _is_identity(extrinsics: "rs.extrinsics", atol: float = 1e-9) -> bool:
    return bool(np.allclose(np.reshape(extrinsics.rotation, (3, 3)), np.eye(3), rtol=0.0, atol=atol)
                and np.allclose(extrinsics.translation, 0.0, rtol=0.0, atol=atol))


def _already_registered(depth: "rs.video_stream_profile", color: "rs.video_stream_profile") -> bool:
    """Same size and intrinsics, identity extrinsics: depth pixels are colour pixels."""
    di, ci = depth.get_intrinsics(), color.get_intrinsics()
    same = ((di.width, di.height, di.model) == (ci.width, ci.height, ci.model)
            and np.allclose([di.fx, di.fy, di.ppx, di.ppy, *di.coeffs], [ci.fx, ci.fy, ci.ppx, ci.ppy, *ci.coeffs],
                            rtol=1e-7, atol=0.0))
    try:
        return same and _is_identity(depth.get_extrinsics_to(color))
    except RuntimeError:  # no extrinsics recorded
        return False


class RealSenseRecordingSource:
    """Plays a RealSense recording (``.db3``, or an older SDK's ``.bag``) back as ``Frame`` objects.

    Every colour frame that has a depth frame within ``max_pair_gap_s`` (default: half the frame period of the
    slower stream) becomes one ``Frame``; ``index`` counts the frames yielded. Poses come from ``poses_path`` (default
    ``default_poses_path(path)``): the nearest within ``pose_tolerance_s``, else ``PoseNotFoundError``, or the
    frame is skipped when ``on_missing_pose="skip"``. ``align``: ``True`` always aligns depth to colour,
    ``"auto"`` skips aligning an already registered recording, ``False`` never aligns.
    Each iteration plays the file from its start; ``close()`` ends a playback in progress.
    """

    live = False  # played as fast as it is read; the vehicle paces it like a trace

    def __init__(self, path, poses_path=None, vehicle_id: str = "rs0", align: Align = "auto",
                 pose_tolerance_s: float = DEFAULT_POSE_TOLERANCE_S,
                 on_missing_pose: Literal["raise", "skip"] = "raise", max_pair_gap_s: float | None = None,
                 stall_timeout_s: float = 10.0, queue_size: int = 4, with_poses: bool = True):
        if align not in (True, False, "auto"):
            raise ValueError(f"align must be True, False or 'auto', got {align!r}")
        if on_missing_pose not in ("raise", "skip"):
            raise ValueError(f"on_missing_pose must be 'raise' or 'skip', got {on_missing_pose!r}")
        self.path = Path(path)
        self.poses_path = Path(poses_path) if poses_path is not None else default_poses_path(self.path)
        self.vehicle_id = vehicle_id
        self.pose_tolerance_s = float(pose_tolerance_s)
        self.on_missing_pose = on_missing_pose
        self.stall_timeout_s = float(stall_timeout_s)
        self.queue_size = int(queue_size)
        device = self._load()  # checks the recording before the sidecar
        depth_profile, color_profile = self._pick_profiles(device)[1:]
        self.intrinsics = _intrinsics(color_profile)
        self.depth_intrinsics = _intrinsics(depth_profile)
        depth_sensors = [s for s in device.query_sensors() if s.is_depth_sensor()]
        self.depth_units_m = (float(depth_sensors[0].as_depth_sensor().get_depth_scale()) if depth_sensors
                              else DEPTH_UNITS_M)  # informative: frames are converted with their own units
        self.fps = float(color_profile.fps())
        slowest_fps = max(min(self.fps, float(depth_profile.fps())), 1e-9)
        self.max_pair_gap_s = float(max_pair_gap_s) if max_pair_gap_s is not None else 0.5 / slowest_fps
        registered = _already_registered(depth_profile, color_profile)
        self.aligned = align is True or (align == "auto" and not registered)
        if not self.aligned and (self.depth_intrinsics.width, self.depth_intrinsics.height) != \
                (self.intrinsics.width, self.intrinsics.height):
            raise TraceError(f"{self.path}: depth is {self.depth_intrinsics.width}x{self.depth_intrinsics.height}, "
                             f"colour {self.intrinsics.width}x{self.intrinsics.height}: it needs align=True")
        del device
        # without poses (a pose source places the frames: the vehicle's pose:), frames carry the identity
        self.poses = PoseTable.from_file(self.poses_path) if with_poses else None
        self._playbacks: "weakref.WeakSet[_Playback]" = weakref.WeakSet()

    @classmethod
    def from_config(cls, config: RecordingSourceConfig, vehicle_id: str | None = None,
                    own_poses: bool = True) -> "RealSenseRecordingSource":
        """From its ``source:`` section; the frames carry ``vehicle_id`` (default: the
        recording's name). ``own_poses`` False: no sidecar is read (the vehicle's ``pose:`` places the frames)."""
        return cls(config.path, poses_path=config.poses, vehicle_id=vehicle_id or Path(config.path).stem,
                   with_poses=own_poses)

    def open(self) -> None:
        """Nothing more to open: the recording and its sidecar were checked when the source was made."""

    def close(self) -> None:
        """Stop the playbacks in progress (an iteration then ends); the source can be iterated again."""
        for playback in list(self._playbacks):
            playback.stop()

    # -- opening

    def _load(self) -> "rs.playback":
        if self.path.is_dir():
            raise TraceError(f"{self.path}: a folder, not a recording (a trace is source type 'trace')")
        if not self.path.is_file():
            raise TraceError(f"{self.path}: missing (no such recording)")
        try:
            device = rs.context().load_device(str(self.path))
        except RuntimeError as exc:
            hint = ""
            if self.path.suffix.lower() != RECORDING_SUFFIX and _starts_with(self.path, SQLITE_MAGIC):
                hint = "; it looks like a rosbag2 (SQLite) file: name it *.db3"
            raise TraceError(f"{self.path}: not a RealSense recording ({exc}){hint}") from None
        playback = device.as_playback()
        playback.set_real_time(False)  # before any sensor starts: read every frame, as fast as it is taken
        return playback

    def _pick_profiles(self, device) -> tuple[dict, "rs.video_stream_profile", "rs.video_stream_profile"]:
        """Per sensor the profiles to open, and the first depth and the first colour stream."""
        depth = color = None
        to_open: dict = {}
        for sensor in device.query_sensors():
            for profile in sensor.get_stream_profiles():
                kind = profile.stream_type()
                if kind == rs.stream.depth and depth is None:
                    depth = profile.as_video_stream_profile()
                elif kind == rs.stream.color and color is None:
                    color = profile.as_video_stream_profile()
                else:
                    continue
                to_open.setdefault(id(sensor), (sensor, []))[1].append(profile)
        if depth is None or color is None:
            missing = " and ".join(n for n, p in (("depth", depth), ("colour", color)) if p is None)
            raise TraceError(f"{self.path}: the recording has no {missing} stream")
        if depth.format() != rs.format.z16:
            raise TraceError(f"{self.path}: depth stream is {depth.format()}, expected Z16")
        return to_open, depth, color

    # -- playing

    def __iter__(self) -> Iterator[Frame]:
        for ref in self.refs():
            yield ref.load()

    def refs(self) -> Iterator[FrameRef]:
        """The paired frames with their time (the colour frame's) and pose, each converted (aligned, copied out of
        the SDK's buffers) only when its ``load()`` is called; call it before taking the ref after next, the SDK's
        frame pools are small."""
        device = self._load()
        playback = _Playback(device, self._pick_profiles(device)[0], self.queue_size)
        self._playbacks.add(playback)
        try:
            playback.start()
            yield from self._refs(self._pairs(playback.arrivals(self.stall_timeout_s, self.path)))
        finally:
            playback.stop()

    def _pairs(self, arrivals: Iterable["rs.frame"]) -> Iterator[tuple["rs.frame", "rs.frame"]]:
        """(depth, colour) pairs: each colour frame with the depth frame nearest in time.

        A colour frame waits until a depth frame at or after its time has arrived (or the file has ended), so
        the nearest depth frame is known; older depth frames are then dropped.
        """
        colors: deque = deque()
        depths: deque = deque()
        n_colors = n_pairs = 0
        max_pending = 2 * self.queue_size + 4  # bounds the frames held (the SDK's frame pools are small)

        def resolve(final: bool) -> Iterator[tuple]:
            nonlocal n_pairs
            while colors:
                t_c = colors[0].get_timestamp()
                if not final and len(colors) <= max_pending and \
                        not (depths and depths[-1].get_timestamp() >= t_c):
                    return
                color = colors.popleft()
                if not depths:
                    continue
                best = min(range(len(depths)), key=lambda j: abs(depths[j].get_timestamp() - t_c))
                for _ in range(best):
                    depths.popleft()
                if abs(depths[0].get_timestamp() - t_c) / 1000.0 <= self.max_pair_gap_s:
                    n_pairs += 1
                    yield depths[0], color

        for frame in arrivals:
            kind = frame.get_profile().stream_type()
            if kind == rs.stream.color:
                colors.append(frame)
                n_colors += 1
            elif kind == rs.stream.depth:
                depths.append(frame)
                while len(depths) > max_pending:
                    depths.popleft()
            yield from resolve(final=False)
        yield from resolve(final=True)
        if n_colors and not n_pairs:
            raise TraceError(f"{self.path}: no colour frame has a depth frame within {self.max_pair_gap_s} s "
                             "(are both streams on one clock?)")

    def _refs(self, pairs: Iterable[tuple]) -> Iterator[FrameRef]:
        maker = _FramesetMaker()
        aligner = rs.align(rs.stream.color) if self.aligned else None
        index = 0
        for depth, color in pairs:
            t_s = color.get_timestamp() / 1000.0
            try:
                cam_to_world = np.asarray(self._pose_at(t_s), np.float64)
            except PoseNotFoundError:
                if self.on_missing_pose == "skip":
                    continue
                raise
            yield FrameRef(self.vehicle_id, index, t_s, cam_to_world,
                           _Conversion(self, maker, aligner, depth, color, index, cam_to_world))
            index += 1

    def _pose_at(self, t_s: float) -> np.ndarray:
        return np.eye(4) if self.poses is None else self.poses.at(t_s, self.pose_tolerance_s)


class _Conversion:
    """One recorded (depth, colour) pair into a ``Frame`` of ``source``, when the frame is loaded."""

    def __init__(self, source: RealSenseRecordingSource, maker: _FramesetMaker, aligner: "rs.align | None",
                 depth: "rs.frame", color: "rs.frame", index: int, cam_to_world: np.ndarray):
        self.source, self.maker, self.aligner = source, maker, aligner
        self.depth, self.color, self.index, self.cam_to_world = depth, color, index, cam_to_world

    def __call__(self) -> Frame:
        path = self.source.path
        try:
            return frameset_to_frame(self.maker.make(self.depth, self.color), self.source.vehicle_id, self.index,
                                     lambda _t_s: self.cam_to_world, self.aligner)
        except TraceError as exc:
            raise TraceError(f"{path}: {exc}") from None
        except RuntimeError as exc:  # from rs.align or the frame API
            raise TraceError(f"{path}: could not convert a frame ({exc})") from None


class _Playback:
    """One pass over a recording: the chosen streams' frames, in file order, through a bounded queue.

    Sensor callbacks block while the queue is full, which holds the non-real-time playback back. The playback
    is paused while the sensors start (it begins with the first one and would drop the others' first frames)
    and resumed on a helper thread: ``resume`` can wait for the reader thread, which may be blocked on a full
    queue that only the consumer empties.
    """

    def __init__(self, device: "rs.playback", to_open: dict, queue_size: int):
        self.device, self.to_open = device, to_open
        self.queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self.ended, self.closing = threading.Event(), threading.Event()
        self.started: list = []
        self.resumer: threading.Thread | None = None

    def _on_frame(self, frame) -> None:  # on a sensor thread
        while not self.closing.is_set():
            try:
                self.queue.put(frame, timeout=0.05)
                return
            except queue.Full:
                pass

    def _on_status(self, status) -> None:  # "stopped" comes after the last frame callback has returned
        if status == rs.playback_status.stopped:
            self.ended.set()

    def start(self) -> None:
        _LIVE_PLAYBACKS.add(self)
        self.device.set_status_changed_callback(self._on_status)
        self.device.pause()
        for sensor, profiles in self.to_open.values():
            sensor.open(profiles)
            self.started.append(sensor)
            sensor.start(self._on_frame)
        self.resumer = threading.Thread(target=self.device.resume, name="rs-playback-resume", daemon=True)
        self.resumer.start()

    def arrivals(self, stall_timeout_s: float, path: Path) -> Iterator["rs.frame"]:
        """Frames in arrival order until the playback has stopped and the queue is empty, or ``stop()``."""
        last_s = time.monotonic()
        while not self.closing.is_set():  # stop() (the source's close()) ends the pass
            try:
                frame = self.queue.get(timeout=0.05)
            except queue.Empty:
                if self.ended.is_set() and self.queue.empty():
                    return
                if time.monotonic() - last_s > stall_timeout_s:
                    raise TraceError(f"{path}: playback stalled for {stall_timeout_s} s") from None
                continue
            last_s = time.monotonic()
            yield frame

    def stop(self) -> None:
        """Stop the sensors (idempotent); safe while callbacks are blocked on the queue."""
        self.closing.set()
        _drain(self.queue)
        if self.resumer is not None:
            self.resumer.join(timeout=15.0)
        while self.started:
            sensor = self.started.pop()
            try:
                sensor.stop()
                sensor.close()
            except RuntimeError:
                pass
        _drain(self.queue)
        if not self.ended.is_set():
            # Stopped early: end the playback now, while Python runs; its "stopped" status callback firing
            # during interpreter shutdown aborts the process ("FATAL: exception not rethrown").
            try:
                self.device.seek(self.device.get_duration())
            except RuntimeError:
                pass
            self.ended.wait(timeout=2.0)
        _LIVE_PLAYBACKS.discard(self)


_LIVE_PLAYBACKS: "weakref.WeakSet[_Playback]" = weakref.WeakSet()


@atexit.register
def _stop_live_playbacks() -> None:
    """Stop playbacks left running (an unfinished loop): sensor threads alive at exit abort the interpreter."""
    for playback in list(_LIVE_PLAYBACKS):
        playback.stop()


def _starts_with(path: Path, magic: bytes) -> bool:
    try:
        with open(path, "rb") as fh:
            return fh.read(len(magic)) == magic
    except OSError:
        return False


def _drain(q: queue.Queue) -> None:
    while True:
        try:
            q.get_nowait()
        except queue.Empty:
            return


# ---------------------------------------------------------------------------------------------- live camera


class RealSenseLiveSource:
    """Frames from a connected RealSense camera: colour (RGB8) and Z16 depth aligned to colour.

    ``poses`` is either a callable ``pose_provider(t_s) -> 4x4`` or one fixed 4x4 camera-to-world matrix
    (default: identity).
    Iterating starts the camera and yields frames until the loop ends or ``close()``; use as a context manager
    to stop the camera on exit. Raises ``RealSenseError`` when no (matching) camera is connected.
    """

    live = True  # the camera paces itself

    def __init__(self, poses: PoseProvider | np.ndarray | Sequence | None = None, width: int = 640,
                 height: int = 480, fps: int = 30, vehicle_id: str = "rs0", serial: str | None = None,
                 timeout_ms: int = 5000):
        if callable(poses):
            self.pose_provider: PoseProvider = poses
        else:
            fixed = _matrix4(np.eye(4) if poses is None else poses, "RealSenseLiveSource(poses=...)").copy()
            self.pose_provider = lambda _t_s: fixed.copy()
        self.width, self.height, self.fps = int(width), int(height), int(fps)
        self.vehicle_id, self.serial, self.timeout_ms = vehicle_id, serial, int(timeout_ms)
        self._pipeline: rs.pipeline | None = None

    @classmethod
    def from_config(cls, config: RealSenseSourceConfig, vehicle_id: str | None = None,
                    own_poses: bool = True) -> "RealSenseLiveSource":
        """From its ``source:`` section: the camera with ``serial`` (default: any), frames
        carrying ``vehicle_id`` (default ``rs_SERIAL`` or ``rs0``), the identity pose (the vehicle's ``pose:``
        source places them)."""
        serial = config.serial
        return cls(poses=np.eye(4), serial=serial, vehicle_id=vehicle_id or (f"rs_{serial}" if serial else "rs0"))

    def open(self) -> None:
        """Start the camera now (the vehicle reports READY after it): ``RealSenseError`` when it is missing."""
        self.start()

    def start(self) -> None:
        """Start the camera (no-op when started). Its sensors' timestamps are put on the host's clock (global
        time), the clock GNSS fixes are matched on."""
        if self._pipeline is not None:
            return
        serials = [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]
        if not serials:
            raise RealSenseError("no RealSense camera connected (check the USB cable and the udev rules)")
        if self.serial is not None and self.serial not in serials:
            raise RealSenseError(f"no RealSense camera with serial {self.serial}; connected: {serials}")
        config = rs.config()
        if self.serial is not None:
            config.enable_device(self.serial)
        config.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, self.fps)
        config.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, self.fps)
        pipeline = rs.pipeline()
        try:
            profile = pipeline.start(config)
        except RuntimeError as exc:
            raise RealSenseError(f"could not start the camera at {self.width}x{self.height} @ {self.fps} fps "
                                 f"({exc})") from None
        for sensor in profile.get_device().query_sensors():
            if sensor.supports(rs.option.global_time_enabled):
                sensor.set_option(rs.option.global_time_enabled, 1.0)
        self._pipeline = pipeline

    def close(self) -> None:
        if self._pipeline is not None:
            pipeline, self._pipeline = self._pipeline, None
            pipeline.stop()

    def __iter__(self) -> Iterator[Frame]:
        self.start()
        aligner = rs.align(rs.stream.color)
        index = 0
        try:
            while self._pipeline is not None:
                try:
                    frameset = self._pipeline.wait_for_frames(self.timeout_ms)
                except RuntimeError as exc:
                    raise RealSenseError(f"camera stopped sending frames ({exc})") from None
                yield frameset_to_frame(frameset, self.vehicle_id, index, self.pose_provider, aligner)
                index += 1
        finally:
            self.close()

    def refs(self) -> Iterator[FrameRef]:
        """The camera's frames, decoded as they come: a live camera gives its newest frame, nothing to skip."""
        return (FrameRef.of(frame) for frame in self)

    def __enter__(self) -> "RealSenseLiveSource":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------- writing


def _rs_intrinsics(intr: Intrinsics) -> "rs.intrinsics":
    out = rs.intrinsics()
    out.width, out.height = intr.width, intr.height
    out.fx, out.fy, out.ppx, out.ppy = intr.fx, intr.fy, intr.cx, intr.cy
    out.model, out.coeffs = rs.distortion.none, [0.0] * 5
    return out


def _video_stream(kind: "rs.stream", fmt: "rs.format", bpp: int, uid: int, intr: Intrinsics,
                  fps: int) -> "rs.video_stream":
    vs = rs.video_stream()
    vs.type, vs.index, vs.uid, vs.fmt, vs.bpp = kind, 0, uid, fmt, bpp
    vs.width, vs.height, vs.fps = intr.width, intr.height, fps
    vs.intrinsics = _rs_intrinsics(intr)
    return vs


def _check_frame(frame: Frame, intr: Intrinsics) -> None:
    where = f"frame {frame.frame_id}"
    if frame.intrinsics != intr:
        raise ValueError(f"{where}: intrinsics {frame.intrinsics} differ from the first frame's {intr}")
    shape = (intr.height, intr.width)
    if frame.color.shape != (*shape, 3) or frame.color.dtype != np.uint8:
        raise ValueError(f"{where}: colour must be {(*shape, 3)} uint8, got {frame.color.shape} {frame.color.dtype}")
    if frame.depth_m.shape != shape:
        raise ValueError(f"{where}: depth must be {shape}, got {frame.depth_m.shape}")


def record_frames_to_file(path, frames: Iterable[Frame], poses_path=None, fps: int = 30,
                          overwrite: bool = False) -> int:
    """Write ``frames`` as a RealSense recording (``.db3``) plus its poses sidecar; returns the frame count.

    A ``rs.software_device`` gets a depth sensor (Z16, depth units 0.001 m) and a colour sensor (RGB8) with the
    frames' intrinsics and identity extrinsics between them, and ``rs.recorder`` records what is fed to it.
    Depth is stored in millimetres (``depth_m_to_mm``: invalid or beyond 65.535 m becomes 0); the timestamp is
    ``t_s`` in ms. All frames must share their intrinsics. Both files are written under temporary names and
    renamed into place.
    """
    path = Path(path)
    if path.suffix.lower() != RECORDING_SUFFIX:
        raise ValueError(f"{path}: pyrealsense2 records only rosbag2 files: the name must end in .db3")
    poses_path = Path(poses_path) if poses_path is not None else default_poses_path(path)
    for target in (path, poses_path):
        if target.exists() and not overwrite:
            raise FileExistsError(f"{target}: already exists (pass overwrite=True to replace it)")
    frames_iter = iter(frames)
    first = next(frames_iter, None)
    if first is None:
        raise ValueError("no frames to record")
    times: list[float] = []
    poses: list[np.ndarray] = []

    def write(tmp: Path) -> None:
        intr = first.intrinsics
        device = rs.software_device()
        device.register_info(rs.camera_info.name, "LiveMap software camera")
        device.register_info(rs.camera_info.serial_number, "livemap-synthetic")
        depth_sensor, color_sensor = device.add_sensor("Stereo Module"), device.add_sensor("RGB Camera")
        depth_profile = depth_sensor.add_video_stream(
            _video_stream(rs.stream.depth, rs.format.z16, 2, 0, intr, fps)).as_video_stream_profile()
        color_profile = color_sensor.add_video_stream(
            _video_stream(rs.stream.color, rs.format.rgb8, 3, 1, intr, fps)).as_video_stream_profile()
        depth_sensor.add_read_only_option(rs.option.depth_units, DEPTH_UNITS_M)
        identity = rs.extrinsics()
        identity.rotation, identity.translation = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], [0.0, 0.0, 0.0]
        depth_profile.register_extrinsics_to(color_profile, identity)
        recorder = rs.recorder(str(tmp), device)
        sensors = ((depth_sensor, depth_profile), (color_sensor, color_profile))
        for sensor, profile in sensors:
            sensor.open(profile)
            sensor.start(rs.frame_queue(1))  # the recorder sees every frame; nobody reads them here
        try:
            for number, frame in enumerate(itertools.chain([first], frames_iter)):
                _check_frame(frame, intr)
                timestamp_ms = frame.t_s * 1000.0
                mm = np.ascontiguousarray(depth_m_to_mm(frame.depth_m))
                rgb = np.ascontiguousarray(frame.color)
                for (sensor, profile), pixels, bpp in zip(sensors, (mm, rgb), (2, 3)):
                    sw = rs.software_video_frame()
                    sw.pixels, sw.bpp, sw.stride = pixels, bpp, intr.width * bpp
                    sw.timestamp, sw.frame_number, sw.profile = timestamp_ms, number, profile
                    sw.domain = rs.timestamp_domain.hardware_clock
                    if sensor is depth_sensor:
                        sw.depth_units = DEPTH_UNITS_M
                    sensor.on_video_frame(sw)
                times.append(frame.t_s)
                poses.append(np.asarray(frame.cam_to_world, dtype=np.float64))
        finally:
            for sensor, _ in sensors:
                sensor.stop()
                sensor.close()
            recorder.pause()
            del recorder  # destroying the recorder flushes and closes the file

    _write_atomic(path, write)
    write_poses(poses_path, times, poses)
    return len(times)
