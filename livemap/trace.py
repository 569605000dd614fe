"""The trace format: what a vehicle's RGB-D camera could have produced, plus ground truth.

See ``docs/trace-format.md`` for the layout on disk. ``open_trace`` reads and checks a trace folder;
``TraceWriter`` writes one atomically (into a temporary folder renamed into place at the end, so a trace
folder with a ``trace.json`` is always complete).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterator, Sequence

import cv2
import numpy as np

from livemap.classes import CLASS_NAMES
from livemap.geometry import Intrinsics

TRACE_FORMAT = "livemap-trace"
TRACE_VERSION = 1
META_FILE = "trace.json"
OBJECTS_FILE = "objects.jsonl"
FRAMES_FILE = "frames.jsonl"
DEPTH_UNITS_M = 0.001  # 16-bit depth in millimetres, the RealSense convention
MAX_DEPTH_M = 65.535


class TraceError(ValueError):
    """A trace file is missing, corrupt or inconsistent; the message names the file."""


@dataclass(frozen=True)
class ObjectTruth:
    """Ground truth of one object at one time step, seen from one camera (``bbox`` None: not visible)."""

    id: int
    cls: str
    center_m: tuple[float, float, float]
    size_m: tuple[float, float, float]  # length, width, height
    yaw_rad: float
    bbox: tuple[float, float, float, float] | None = None  # u0, v0, u1, v1 in pixels, inclusive
    visible_fraction: float = 0.0


def observable(obj: ObjectTruth, camera_position_m, min_visible_fraction: float, min_box_px: float,
               range_m: float) -> bool:
    """Whether a camera at ``camera_position_m`` could be expected to detect ``obj``: a box at least
    ``min_box_px`` on both sides, enough of it visible, its centre within ``range_m``. The oracle detector
    and the evaluation share this one definition."""
    if obj.bbox is None or obj.visible_fraction < min_visible_fraction:
        return False
    u0, v0, u1, v1 = obj.bbox
    if u1 - u0 + 1 < min_box_px or v1 - v0 + 1 < min_box_px:
        return False
    return float(np.linalg.norm(np.asarray(obj.center_m, np.float64) - camera_position_m)) <= range_m


@dataclass(frozen=True)
class Frame:
    """One RGB-D frame of one vehicle, whatever its source."""

    vehicle_id: str
    index: int
    t_s: float
    color: np.ndarray  # H x W x 3 uint8 RGB
    depth_m: np.ndarray  # H x W float32, 0 = invalid
    intrinsics: Intrinsics
    cam_to_world: np.ndarray  # 4 x 4
    objects: tuple[ObjectTruth, ...] = ()

    @property
    def frame_id(self) -> str:
        return f"{self.vehicle_id}:{self.index}"


@dataclass(frozen=True)
class FrameRef:
    """A frame known by its index, time and pose before its images are decoded: ``load()`` decodes them. A
    realtime replay picks the frame it will process from these and decodes that one only."""

    vehicle_id: str
    index: int
    t_s: float
    cam_to_world: np.ndarray  # 4 x 4
    loader: Callable[[], Frame] = field(repr=False, compare=False)

    @property
    def frame_id(self) -> str:
        return f"{self.vehicle_id}:{self.index}"

    def load(self) -> Frame:
        """The frame with its images (read and checked now: a bad image raises ``TraceError`` here)."""
        return self.loader()

    @classmethod
    def of(cls, frame: Frame) -> "FrameRef":
        """A frame decoded already (a live camera's)."""
        return cls(frame.vehicle_id, frame.index, frame.t_s, frame.cam_to_world, lambda: frame)

    def as_vehicle(self, vehicle_id: str) -> "FrameRef":
        """The same frame under another vehicle id (its loaded frame too)."""
        if vehicle_id == self.vehicle_id:
            return self
        return replace(self, vehicle_id=vehicle_id, loader=lambda: replace(self.load(), vehicle_id=vehicle_id))


def depth_m_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """Metric depth to 16-bit millimetres; invalid (<= 0, NaN) and out-of-range depth become 0.

    float32 arithmetic is exact enough: a float32 depth read from millimetres comes back to the same
    millimetre (its error is under 0.01 mm at 65 m)."""
    mm = np.rint(np.asarray(depth_m, dtype=np.float32) * np.float32(1.0 / DEPTH_UNITS_M))
    mm[~((mm > 0) & (mm <= np.iinfo(np.uint16).max))] = 0  # also NaN
    return mm.astype(np.uint16)


def depth_mm_to_m(depth_mm: np.ndarray, depth_units_m: float = DEPTH_UNITS_M) -> np.ndarray:
    return (np.asarray(depth_mm, dtype=np.float32) * np.float32(depth_units_m)).astype(np.float32)


# ---------------------------------------------------------------------------------------------- reading


def _read_json(path: Path) -> dict:
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except FileNotFoundError:
        raise TraceError(f"{path}: missing") from None
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise TraceError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise TraceError(f"{path}: expected a JSON object")
    return data


def read_jsonl(path: Path, what: str = "") -> list[tuple[int, dict]]:
    """The JSON objects of a JSON-lines file with their line numbers (blank lines skipped); errors name
    the file and the line. ``what`` says what the file is, for the message when it is missing."""
    rows = []
    try:
        with open(path, encoding="utf-8") as fh:
            for line_no, line in enumerate(fh, 1):
                if not line.strip():
                    continue
                try:
                    row = json.loads(line)
                except json.JSONDecodeError as exc:
                    raise TraceError(f"{path}:{line_no}: not valid JSON ({exc.msg})") from None
                if not isinstance(row, dict):
                    raise TraceError(f"{path}:{line_no}: expected a JSON object")
                rows.append((line_no, row))
    except FileNotFoundError:
        raise TraceError(f"{path}: missing{f' ({what})' if what else ''}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise TraceError(f"{path}: unreadable ({exc})") from None
    return rows


def read_color(path: Path, intrinsics: Intrinsics) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if bgr is None:
        raise TraceError(f"{path}: missing or not a readable image")
    expected = (intrinsics.height, intrinsics.width, 3)
    if bgr.dtype != np.uint8 or bgr.shape != expected:
        raise TraceError(f"{path}: colour image must be {expected} uint8, got {bgr.shape} {bgr.dtype}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_depth(path: Path, intrinsics: Intrinsics, depth_units_m: float = DEPTH_UNITS_M) -> np.ndarray:
    mm = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if mm is None:
        raise TraceError(f"{path}: missing or not a readable image")
    expected = (intrinsics.height, intrinsics.width)
    if mm.dtype != np.uint16 or mm.shape != expected:
        raise TraceError(f"{path}: depth image must be {expected} uint16 millimetres, got {mm.shape} {mm.dtype}")
    return depth_mm_to_m(mm, depth_units_m)


def _matrix4(value, where: str) -> np.ndarray:
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise TraceError(f"{where}: cam_to_world is not numeric") from None
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise TraceError(f"{where}: cam_to_world must be a finite 4x4 matrix, got shape {m.shape}")
    return m


def _vec3(value, key: str, where: str) -> tuple[float, float, float]:
    try:
        v = tuple(float(x) for x in value)
    except (TypeError, ValueError):
        raise TraceError(f"{where}: {key} must be three numbers") from None
    if len(v) != 3:
        raise TraceError(f"{where}: {key} must be three numbers, got {len(v)}")
    return v  # type: ignore[return-value]


def _parse_object(row: dict, where: str) -> ObjectTruth:
    try:
        obj_id, cls = int(row["id"]), str(row["cls"])
        yaw = float(row["yaw_rad"])
    except (KeyError, TypeError, ValueError) as exc:
        raise TraceError(f"{where}: object needs id, cls, center_m, size_m, yaw_rad ({exc})") from None
    if cls not in CLASS_NAMES:
        raise TraceError(f"{where}: object {obj_id} has unknown class {cls!r}")
    return ObjectTruth(obj_id, cls, _vec3(row.get("center_m"), "center_m", where),
                       _vec3(row.get("size_m"), "size_m", where), yaw)


class Trace:
    """A checked trace folder. ``frames(vehicle_id)`` loads images lazily, checking each."""

    def __init__(self, path: Path):
        self.path = Path(path)
        meta_path = self.path / META_FILE
        if not self.path.is_dir():
            raise TraceError(f"{self.path}: not a trace folder (missing)")
        self.meta = _read_json(meta_path)
        if self.meta.get("format") != TRACE_FORMAT:
            raise TraceError(f"{meta_path}: not a LiveMap trace (format {self.meta.get('format')!r})")
        if self.meta.get("version") != TRACE_VERSION:
            raise TraceError(f"{meta_path}: unsupported trace version {self.meta.get('version')!r}")
        self.depth_units_m = float(self.meta.get("depth_units_m", DEPTH_UNITS_M))
        self.fps = float(self.meta.get("fps", 0.0))
        self._intrinsics: dict[str, Intrinsics] = {}
        self.vehicle_object_ids: dict[str, int | None] = {}
        for entry in self.meta.get("vehicles", []):
            try:
                vid = str(entry["id"])
                self._intrinsics[vid] = Intrinsics.from_dict(entry["intrinsics"])
            except (KeyError, TypeError, ValueError) as exc:
                raise TraceError(f"{meta_path}: bad vehicle entry {entry!r} ({exc})") from None
            self.vehicle_object_ids[vid] = entry.get("object_id")
        self.vehicles: list[str] = list(self._intrinsics)
        self._steps: list[dict] | None = None

    def intrinsics(self, vehicle_id: str) -> Intrinsics:
        try:
            return self._intrinsics[vehicle_id]
        except KeyError:
            raise TraceError(f"{self.path}: no vehicle {vehicle_id!r}; vehicles are {self.vehicles}") from None

    def steps(self) -> list[dict]:
        """Per time step ``{"step", "t_s", "objects": {id: ObjectTruth}}`` for every object in the world."""
        if self._steps is None:
            path = self.path / OBJECTS_FILE
            steps = []
            for line_no, row in read_jsonl(path):
                where = f"{path}:{line_no}"
                try:
                    step, t_s = int(row["step"]), float(row["t_s"])
                    objects = {o.id: o for o in (_parse_object(r, where) for r in row["objects"])}
                except (KeyError, TypeError, ValueError) as exc:
                    raise TraceError(f"{where}: step needs step, t_s, objects ({exc})") from None
                steps.append({"step": step, "t_s": t_s, "objects": objects})
            self._steps = steps
        return self._steps

    def frame_records(self, vehicle_id: str) -> list[dict]:
        self.intrinsics(vehicle_id)
        return [row for _, row in read_jsonl(self.path / "vehicles" / vehicle_id / FRAMES_FILE)]

    def frames(self, vehicle_id: str, load_images: bool = True) -> Iterator[Frame]:
        """The vehicle's frames in order, each image read and checked as its frame is yielded; without
        ``load_images`` the frames carry empty images (ground truth and poses only)."""
        for ref in self.frame_refs(vehicle_id):
            yield ref.load() if load_images else ref.loader.header

    def frame_refs(self, vehicle_id: str) -> Iterator[FrameRef]:
        """The vehicle's frames in order, each read from disk only when its ``load()`` is called (the index,
        time, pose and ground truth come from ``frames.jsonl`` and ``objects.jsonl``)."""
        intr = self.intrinsics(vehicle_id)
        vdir = self.path / "vehicles" / vehicle_id
        steps = {s["step"]: s for s in self.steps()}
        for line_no, rec in read_jsonl(vdir / FRAMES_FILE):
            where = f"{vdir / FRAMES_FILE}:{line_no}"
            try:
                index, step, t_s = int(rec["index"]), int(rec["step"]), float(rec["t_s"])
                color_rel, depth_rel = str(rec["color"]), str(rec["depth"])
                visible = {int(v["id"]): v for v in rec.get("visible", [])}
            except (KeyError, TypeError, ValueError) as exc:
                raise TraceError(f"{where}: frame needs index, step, t_s, color, depth ({exc})") from None
            if step not in steps:
                raise TraceError(f"{where}: step {step} has no ground truth in {OBJECTS_FILE}")
            objects = []
            for obj in steps[step]["objects"].values():
                vis = visible.get(obj.id)
                if vis is None:
                    objects.append(obj)
                    continue
                bbox = tuple(float(x) for x in vis["bbox"])
                objects.append(ObjectTruth(obj.id, obj.cls, obj.center_m, obj.size_m, obj.yaw_rad, bbox,
                                           float(vis["visible_fraction"])))
            header = Frame(vehicle_id, index, t_s, _EMPTY_COLOR, _EMPTY_DEPTH, intr,
                           _matrix4(rec.get("cam_to_world"), where), tuple(objects))
            loader = _ImageLoader(header, vdir / color_rel, vdir / depth_rel, self.depth_units_m)
            yield FrameRef(vehicle_id, index, t_s, header.cam_to_world, loader)


_EMPTY_COLOR = np.zeros((0, 0, 3), np.uint8)
_EMPTY_DEPTH = np.zeros((0, 0), np.float32)


@dataclass(frozen=True)
class _ImageLoader:
    """Reads one trace frame's images into its ``header`` (the frame without them)."""

    header: Frame
    color_path: Path
    depth_path: Path
    depth_units_m: float

    def __call__(self) -> Frame:
        intr = self.header.intrinsics
        return replace(self.header, color=read_color(self.color_path, intr),
                       depth_m=read_depth(self.depth_path, intr, self.depth_units_m))


def open_trace(path) -> Trace:
    """Open and check a trace folder (the name every tool relies on)."""
    return Trace(Path(path))


# ---------------------------------------------------------------------------------------------- writing


def _write_png(path: Path, image: np.ndarray, compression: int) -> None:
    if not cv2.imwrite(str(path), image, [cv2.IMWRITE_PNG_COMPRESSION, compression]):
        raise TraceError(f"{path}: could not be written")


class AtomicDir:
    """A folder built under a temporary name beside ``target`` and renamed into place on ``commit``."""

    def __init__(self, target, overwrite: bool = False):
        self.target = Path(target)
        if self.target.exists() and not overwrite:
            raise FileExistsError(f"{self.target}: already exists (pass --force to replace it)")
        self.target.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.target.name}.tmp-", dir=self.target.parent))

    def commit(self) -> Path:
        if self.target.exists():
            old = self.target.with_name(f".{self.target.name}.old-{os.getpid()}")
            os.replace(self.target, old)
            os.replace(self.tmp, self.target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(self.tmp, self.target)
        return self.target

    def abort(self) -> None:
        shutil.rmtree(self.tmp, ignore_errors=True)


def write_json_atomic(path, data) -> None:
    """Write JSON under a temporary name, then rename: a reader never sees half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(data, fh, indent=2)
            fh.write("\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class TraceWriter:
    """Writes a trace; use as a context manager. Images are PNG-encoded on a thread pool."""

    def __init__(self, out_dir, meta: dict, overwrite: bool = False, png_compression: int = 1, threads: int = 2):
        self._dir = AtomicDir(out_dir, overwrite=overwrite)
        self.root = self._dir.tmp
        self.meta = dict(meta)
        self._vehicles: dict[str, dict] = {}
        self._frame_files: dict[str, object] = {}
        self._objects_file = open(self.root / OBJECTS_FILE, "w", encoding="utf-8")
        self._pool = ThreadPoolExecutor(max_workers=threads)
        self._pending: list[Future] = []
        self._compression = png_compression

    def add_vehicle(self, vehicle_id: str, intrinsics: Intrinsics, object_id: int | None = None) -> None:
        vdir = self.root / "vehicles" / vehicle_id
        (vdir / "color").mkdir(parents=True)
        (vdir / "depth").mkdir()
        self._vehicles[vehicle_id] = {"id": vehicle_id, "intrinsics": intrinsics.as_dict(),
                                      "object_id": object_id, "n_frames": 0}
        self._frame_files[vehicle_id] = open(vdir / FRAMES_FILE, "w", encoding="utf-8")

    def add_step(self, step: int, t_s: float, objects: Sequence[ObjectTruth]) -> None:
        rows = [{"id": o.id, "cls": o.cls, "center_m": [round(x, 4) for x in o.center_m],
                 "size_m": [round(x, 4) for x in o.size_m], "yaw_rad": round(o.yaw_rad, 5)} for o in objects]
        self._objects_file.write(json.dumps({"step": step, "t_s": round(t_s, 6), "objects": rows}) + "\n")

    def add_frame(self, vehicle_id: str, step: int, t_s: float, color_rgb: np.ndarray, depth_m: np.ndarray,
                  cam_to_world: np.ndarray, visible: Sequence[dict]) -> None:
        entry = self._vehicles[vehicle_id]
        index = entry["n_frames"]
        entry["n_frames"] += 1
        vdir = self.root / "vehicles" / vehicle_id
        color_rel, depth_rel = f"color/{index:06d}.png", f"depth/{index:06d}.png"
        bgr = cv2.cvtColor(np.ascontiguousarray(color_rgb), cv2.COLOR_RGB2BGR)
        mm = depth_m_to_mm(depth_m)
        self._pending.append(self._pool.submit(_write_png, vdir / color_rel, bgr, self._compression))
        self._pending.append(self._pool.submit(_write_png, vdir / depth_rel, mm, self._compression))
        record = {"index": index, "step": step, "t_s": round(t_s, 6), "color": color_rel, "depth": depth_rel,
                  "cam_to_world": np.round(np.asarray(cam_to_world), 6).tolist(), "visible": list(visible)}
        self._frame_files[vehicle_id].write(json.dumps(record) + "\n")
        if len(self._pending) > 64:  # bound memory held by queued images
            self._drain(keep=16)

    def _drain(self, keep: int = 0) -> None:
        while len(self._pending) > keep:
            self._pending.pop(0).result()

    def close(self) -> Path:
        self._drain()
        self._pool.shutdown()
        self._objects_file.close()
        for fh in self._frame_files.values():
            fh.close()
        meta = {"format": TRACE_FORMAT, "version": TRACE_VERSION, "depth_units_m": DEPTH_UNITS_M,
                "classes": list(CLASS_NAMES), **self.meta, "vehicles": list(self._vehicles.values())}
        write_json_atomic(self.root / META_FILE, meta)
        return self._dir.commit()

    def abort(self) -> None:
        self._pool.shutdown(cancel_futures=True)
        self._objects_file.close()
        for fh in self._frame_files.values():
            fh.close()
        self._dir.abort()

    def __enter__(self) -> "TraceWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
