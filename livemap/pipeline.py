"""The partitioned data plane (docs/design.md, "The two planes"): the stage functions, and where they run
by ``y`` as ``livemap.partition.PARTITION_TABLE`` declares it.

The stages are typed functions, each taking the previous one's output::

    acquire(Frame) -> Acquired -> detect -> Detected -> project -> Located -> extract -> Described
                                                                   (y = 4: the replica) -> match -> Proposed

They are pure functions of typed inputs. Randomness (the depth sampler) is seeded from the frame's identity and
the detection's index, and every stage reads the same representation wherever it runs: depth as 16-bit
millimetres, positions as float32, crops as the exact pixels. So with lossless codecs the map is the same
whatever ``y`` was (``tests/test_pipeline.py`` checks it on generated traces, through the production encoder).

``DataPlane.vehicle_stages(frame, y)`` runs the table's vehicle stages and returns an ``Intermediate`` (a
header and the arrays the table says ``y`` ships; ``livemap.wire.Upload`` puts it on the wire);
``DataPlane.edge_stages(intermediate)`` runs the rest into ``FrameObservations`` (and y = 4's proposals) for
``LiveMap.apply``. ``validate_intermediate`` checks an upload against the table; a bad one raises
``PipelineError`` with a counter key, never crashes the edge.
"""

from __future__ import annotations

import time
import zlib
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from livemap.classes import (CLASS_FOOTPRINT_M, CLASS_NAMES, CONFUSABLE_CLASS_GROUPS, FOOTPRINT_FIT_CLASSES,
                             class_group_ids)
from livemap.codec import pack_ragged, unpack_ragged
from livemap.detection import Detections
from livemap.features import crop_boxes
from livemap.limits import MAX_DETECTIONS, MAX_FRAME_ID_CHARS, MAX_IMAGE_SIDE_PX, MAX_VEHICLE_ID_CHARS
from livemap.geometry import (Intrinsics, camera_to_world, centre_offset_m, footprint_centre_m, footprint_samples_px,
                              pixel_to_camera, robust_depth, robust_depth_window, surface_angle_rad,
                              visible_outline_m)
from livemap.map import (FEATURE_LATENT, FEATURE_NONE, FEATURE_ORB, FrameObservations, LocalMapReplica,
                         unique_by_footprint)
from livemap.partition import ARRAY_DTYPES, PARTITIONS, Partition, partition
from livemap.trace import Frame, depth_m_to_mm, depth_mm_to_m

DEPTH_UNITS_M = 0.001


class PipelineError(ValueError):
    """A malformed intermediate; ``reason`` is the counter key."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass(frozen=True)
class Acquired:
    """The acquisition stage's output: the frame as every later stage reads it."""

    frame_id: str
    vehicle_id: str
    index: int
    t_s: float
    color: np.ndarray  # H x W x 3 uint8 RGB
    depth_mm: np.ndarray  # H x W uint16 millimetres, 0 = invalid
    intrinsics: Intrinsics
    cam_to_world: np.ndarray  # 4 x 4 float64
    frame: Frame | None = None  # the source frame, for detectors that read ground truth (the oracle)


def acquire(frame: Frame) -> Acquired:
    return Acquired(frame.frame_id, frame.vehicle_id, frame.index, float(frame.t_s),
                    np.ascontiguousarray(frame.color, np.uint8), depth_m_to_mm(frame.depth_m), frame.intrinsics,
                    np.asarray(frame.cam_to_world, np.float64), frame)


def detection_seed(frame_id: str, index: int) -> list[int]:
    """Seed of the depth sampler for one detection: the same on a vehicle and on the edge."""
    return [zlib.crc32(frame_id.encode()), int(index)]


def depth_patches(depth_mm: np.ndarray, boxes_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The depth each detection's sampler can read: flat uint16 and (N, 4) rects ``c0, r0, c1, r1``."""
    height, width = depth_mm.shape
    rects = np.array([robust_depth_window(b, (width, height)) for b in boxes_px], np.int32).reshape(-1, 4)
    flat, _ = pack_ragged([depth_mm[r0:r1, c0:c1] for c0, r0, c1, r1 in rects], 2, np.uint16)
    return flat, rects


def depth_windows(flat: np.ndarray, rects: np.ndarray) -> list[np.ndarray]:
    """``depth_patches``' flat depth back as one (rows, cols) uint16 window per rect."""
    return unpack_ragged(flat, np.stack([rects[:, 3] - rects[:, 1], rects[:, 2] - rects[:, 0]], axis=1))


def footprint_grid_shapes(boxes_px: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """(N, 2) rows and columns of each box's footprint depth grid (``livemap.geometry.footprint_samples_px``)."""
    shapes = [tuple(len(x) for x in reversed(footprint_samples_px(b, image_size))) for b in boxes_px]
    return np.array(shapes, np.int64).reshape(-1, 2)


def footprint_depth(depth_mm: np.ndarray, boxes_px: np.ndarray) -> np.ndarray:
    """The depth each detection's footprint fit reads (its grid of ``footprint_samples_px``), flat uint16."""
    height, width = depth_mm.shape
    grids = []
    for b in boxes_px:
        cols, rows = footprint_samples_px(b, (width, height))
        grids.append(depth_mm[np.ix_(rows, cols)])
    return pack_ragged(grids, 2, np.uint16)[0]


def footprint_grids(flat: np.ndarray, boxes_px: np.ndarray, image_size: tuple[int, int]) -> list[np.ndarray]:
    """``footprint_depth``'s flat depth back as one (rows, cols) uint16 grid per box."""
    return unpack_ragged(flat, footprint_grid_shapes(boxes_px, image_size))


def project(frame_id: str, boxes_px: np.ndarray, windows_mm: list[np.ndarray], rects: np.ndarray,
            intrinsics: Intrinsics, cam_to_world: np.ndarray, class_ids: np.ndarray | None = None,
            footprints_mm: list[np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World positions (float32) of the box centres at their robust depth (paper eqs. 3-4); ``valid`` False
    where the depth was invalid (such a detection makes no object). ``windows_mm[i]`` is detection ``i``'s depth
    window (``rects[i]``, 16-bit millimetres). With ``class_ids`` each point is moved from the surface seen to
    the object's estimated centre, so that views of one object from different sides agree: for a vehicle
    (``FOOTPRINT_FIT_CLASSES``) with ``footprints_mm[i]`` (its ``footprint_depth`` grid) the centre of the
    footprint fitted to the outline of its visible faces (``footprint_centre_m``), where the fit is trusted; else
    along the viewing ray by ``centre_offset_m``."""
    n = len(boxes_px)
    positions = np.zeros((n, 3), np.float32)
    valid = np.zeros(n, bool)
    size = (intrinsics.width, intrinsics.height)
    for i, (box, window_mm, (c0, r0, _, _)) in enumerate(zip(boxes_px, windows_mm, rects)):
        window = depth_mm_to_m(window_mm)
        d = robust_depth(window, box, seed=detection_seed(frame_id, i), origin_px=(int(c0), int(r0)),
                         image_size=size)
        if not np.isfinite(d):
            continue
        u, v = (box[0] + box[2]) / 2.0, (box[1] + box[3]) / 2.0
        surface = camera_to_world(pixel_to_camera(u, v, d, intrinsics), cam_to_world)
        if class_ids is not None:
            name = CLASS_NAMES[int(class_ids[i])]
            length_m, width_m = CLASS_FOOTPRINT_M[name]
            ray = surface[:2] - cam_to_world[:2, 3]
            norm = float(np.linalg.norm(ray))
            centre = None
            if footprints_mm is not None and name in FOOTPRINT_FIT_CLASSES and norm > 1e-6:
                centre = _fitted_centre(box, depth_mm_to_m(footprints_mm[i]), intrinsics, cam_to_world, norm,
                                        length_m, width_m)
            if centre is not None:
                surface[:2] = centre
            elif norm > 1e-6:
                # From the surface the camera sees to the object's centre, along the horizontal viewing ray.
                apparent_m = (box[2] - box[0] + 1.0) * d / intrinsics.fx
                angle = surface_angle_rad(window, (int(c0), int(r0)), intrinsics, cam_to_world)
                surface[:2] += ray / norm * centre_offset_m(length_m, width_m, apparent_m, angle)
        positions[i] = surface.astype(np.float32)
        valid[i] = np.all(np.isfinite(positions[i]))
    return positions, valid


def _fitted_centre(box, grid_m: np.ndarray, intrinsics: Intrinsics, cam_to_world: np.ndarray, seed_range_m: float,
                   length_m: float, width_m: float) -> np.ndarray | None:
    """``footprint_centre_m`` of one box's footprint grid; None where the fit is not trusted."""
    size = (intrinsics.width, intrinsics.height)
    cols, rows = footprint_samples_px(box, size)
    outline, first, last = visible_outline_m(grid_m, cols, rows, intrinsics, cam_to_world, seed_range_m,
                                             (box[0] + box[2]) / 2.0, float(np.hypot(length_m, width_m)))
    # A grid at the image border may cut its object: the outline's end there is open.
    open_first = first and len(cols) > 0 and cols[0] == 0
    open_last = last and len(cols) > 0 and cols[-1] == intrinsics.width - 1
    return footprint_centre_m(outline, cam_to_world[:2, 3], length_m, width_m, open_first, open_last)


class onnx_detect:  # noqa: N801 -- used like the function it replaced: a detect stage from a detector
    """Detection with an ``OnnxDetector`` (or anything with ``detect(color_rgb)``); ``detector`` stays reachable
    (its providers and counters)."""

    def __init__(self, detector):
        self.detector = detector

    def __call__(self, acq: Acquired) -> Detections:
        return self.detector.detect(acq.color)

    @property
    def counters(self) -> dict | None:
        """The detector's own counters, if it keeps any (the edge's ``GET /stats`` reads them)."""
        return getattr(self.detector, "counters", None)


def oracle_detect(oracle, trace=None) -> Callable[[Acquired], Detections]:
    """Detection from ground truth with an ``OracleDetector``. On the edge (y = 0) the frame's ground truth is
    not shipped, so it is looked up in ``trace`` by vehicle and frame index."""
    cache: dict[str, dict[int, Frame]] = {}

    def run(acq: Acquired) -> Detections:
        frame = acq.frame
        if frame is None:  # the vehicle and index come from the network: a frame the trace lacks is its drop
            if trace is None:
                raise PipelineError("no_ground_truth", "the oracle detector needs the trace to detect on the edge")
            if acq.vehicle_id not in cache:
                if acq.vehicle_id not in trace.vehicles:
                    raise PipelineError("no_ground_truth", f"vehicle {acq.vehicle_id!r} is not in the trace")
                cache[acq.vehicle_id] = {f.index: f for f in trace.frames(acq.vehicle_id, load_images=False)}
            frame = cache[acq.vehicle_id].get(acq.index)
            if frame is None:
                raise PipelineError("no_ground_truth", f"{acq.vehicle_id!r} has no frame {acq.index} in the trace")
        return oracle.detect_frame(frame)

    return run


@dataclass
class Extraction:
    """The feature extractor a data plane uses: its kind and the callable over crops."""

    kind: str = FEATURE_NONE
    extract: Callable[[list[np.ndarray]], object] | None = None
    latent_dim: int = 0

    @classmethod
    def none(cls) -> "Extraction":
        return cls()

    @classmethod
    def vae(cls, encoder) -> "Extraction":
        return cls(FEATURE_LATENT, encoder.extract, int(encoder.latent_dim))

    @classmethod
    def orb(cls, extractor) -> "Extraction":
        return cls(FEATURE_ORB, extractor.extract, 0)


# ------------------------------------------------------------------------------------ the stages' outputs


@dataclass
class Detected:
    """After ``detect``: boxes with their depth windows (and crops, when an extractor will need them)."""

    frame_id: str
    vehicle_id: str
    t_s: float
    boxes: np.ndarray  # (N, 4) float32 pixels x0, y0, x1, y1
    class_ids: np.ndarray  # (N,) int32
    confidences: np.ndarray  # (N,) float32
    patches: np.ndarray  # flat uint16 depth windows (depth_patches)
    rects: np.ndarray  # (N, 4) int32 c0, r0, c1, r1
    footprints: np.ndarray  # flat uint16 footprint depth grids (footprint_depth)
    intrinsics: Intrinsics
    cam_to_world: np.ndarray  # 4 x 4 float64
    crops: list[np.ndarray] | None  # RGB crops, or None without an extractor


@dataclass
class _Placed:
    """Detections with world positions: what ``project`` gives and every later stage keeps."""

    frame_id: str
    vehicle_id: str
    t_s: float
    boxes: np.ndarray
    class_ids: np.ndarray
    confidences: np.ndarray
    positions: np.ndarray  # (N, 3) float32 world metres
    invalid_depth: int  # detections dropped for want of depth


@dataclass
class Located(_Placed):
    """After ``project``: world positions of the detections that had depth (and were not duplicates)."""

    crops: list[np.ndarray] | None = None


@dataclass
class Described(_Placed):
    """After ``extract``: what matching needs (features: (N, D) latents, a list of ORB arrays, or None)."""

    features: object = None

    def observations(self) -> FrameObservations:
        return FrameObservations(self.frame_id, self.vehicle_id, self.t_s, self.class_ids, self.positions,
                                 self.confidences, self.features)


@dataclass
class Proposed(Described):
    """After ``match`` on a vehicle (y = 4): each detection's proposed map object (-1: a new one)."""

    proposals: np.ndarray | None = None  # (N,) int64
    proposals_version: int = 0  # the replica's map version the proposals were made against


# The output type that ships at each y: the vehicle's last stage's.
_SHIPPED_TYPE = {0: Acquired, 1: Detected, 2: Located, 3: Described, 4: Proposed}


@dataclass
class Intermediate:
    """What a vehicle ships for partition point ``y``: a small header and the arrays the partition table names.
    On the wire it is ``livemap.wire.Upload``'s body (the one encoder, used by the daemons and the evaluation)."""

    header: dict
    arrays: dict[str, np.ndarray]

    @property
    def y(self) -> int:
        return int(self.header["y"])

    def nbytes_raw(self) -> int:
        return sum(a.nbytes for a in self.arrays.values())


# ----------------------------------------------------------------------------------------- validation


def _fail(reason: str, detail: str):
    raise PipelineError(reason, detail)


def _is_int(value) -> bool:
    return type(value) is int


def validate_intermediate(inter: Intermediate) -> None:
    """Every check the edge needs before trusting a vehicle's intermediate (network input is untrusted); what
    each ``y`` must and may carry comes from the partition table."""
    h, a = inter.header, inter.arrays
    for key, kind in (("frame_id", str), ("vehicle_id", str), ("index", int), ("t_s", (int, float)), ("y", int)):
        if not isinstance(h.get(key), kind) or isinstance(h.get(key), bool):
            _fail("bad_header", f"header field {key!r} missing or of the wrong type")
    y = h["y"]
    if y not in PARTITIONS:
        _fail("bad_partition", f"y={y!r}")
    row = partition(y)
    if not np.isfinite(h["t_s"]) or len(h["frame_id"]) > MAX_FRAME_ID_CHARS \
            or len(h["vehicle_id"]) > MAX_VEHICLE_ID_CHARS:
        _fail("bad_header", "t_s not finite or ids too long")
    for key in row.header:
        if key in h and not _is_int(h[key]):
            _fail("bad_header", f"header field {key!r} must be an integer")
    allowed = row.allowed_arrays()
    for name in row.ships:
        if name not in a:
            _fail("missing_array", f"y={y} needs {name!r}")
    for name, arr in a.items():
        if name not in allowed:
            _fail("unexpected_array", f"{name!r} at y={y}")
        if arr.dtype.name != ARRAY_DTYPES[name]:
            _fail("bad_dtype", f"{name!r} is {arr.dtype}, expected {ARRAY_DTYPES[name]}")
    if y == 0:
        color, depth = a["color"], a["depth_mm"]
        if color.ndim != 3 or color.shape[2] != 3 or depth.shape != color.shape[:2] \
                or max(color.shape[:2]) > MAX_IMAGE_SIDE_PX or min(color.shape[:2]) < 1:
            _fail("bad_shape", f"colour {color.shape} and depth {depth.shape} must be HxWx3 and HxW")
    if "cam_to_world" in a:
        if a["cam_to_world"].shape != (4, 4) or not np.all(np.isfinite(a["cam_to_world"])):
            _fail("bad_value", "cam_to_world must be a finite 4x4 matrix")
        intr = a["intrinsics"]
        if intr.shape != (6,) or not np.all(np.isfinite(intr)) or intr[0] <= 0 or intr[1] <= 0 \
                or not (1 <= intr[4] <= MAX_IMAGE_SIDE_PX and 1 <= intr[5] <= MAX_IMAGE_SIDE_PX):
            _fail("bad_value", "intrinsics must be fx, fy, cx, cy, width, height")
        if y == 0 and (int(intr[4]), int(intr[5])) != (a["color"].shape[1], a["color"].shape[0]):
            _fail("bad_shape", "intrinsics size differs from the image")
    if y == 0:
        return
    n = a["boxes"].shape[0] if a["boxes"].ndim else -1
    if a["boxes"].shape != (n, 4) or n > MAX_DETECTIONS or not np.all(np.isfinite(a["boxes"])):
        _fail("bad_shape", "boxes must be a finite (N, 4) array")
    for name in ("class_ids", "confidences") + (("proposals",) if "proposals" in row.ships else ()):
        if a[name].shape != (n,):
            _fail("bad_shape", f"{name} must have {n} entries")
    if n and (a["class_ids"].min() < 0 or a["class_ids"].max() >= len(CLASS_NAMES)):
        _fail("bad_value", "class id out of range")
    if n and not (np.all(np.isfinite(a["confidences"])) and a["confidences"].min() >= 0
                  and a["confidences"].max() <= 1):
        _fail("bad_value", "confidences must lie in [0, 1]")
    if "positions" in row.ships and a["positions"].shape != (n, 3):
        _fail("bad_shape", f"positions must be ({n}, 3)")
    if "patch_rects" in row.ships:
        rects = a["patch_rects"]
        if rects.shape != (n, 4) or (n and (rects.min() < 0 or np.any(rects[:, 2] < rects[:, 0])
                                            or np.any(rects[:, 3] < rects[:, 1]))):
            _fail("bad_shape", "patch_rects must be (N, 4) c0, r0, c1, r1")
        if a["depth_patches"].ndim != 1 or sum(int(c1 - c0) * int(r1 - r0) for c0, r0, c1, r1 in rects.tolist()) \
                != a["depth_patches"].size:
            _fail("bad_shape", "depth patches do not add up to their rects")
    if "footprint_depth" in row.ships:
        intr = a["intrinsics"]
        grids = footprint_grid_shapes(a["boxes"], (int(intr[4]), int(intr[5])))
        if a["footprint_depth"].ndim != 1 or int(np.prod(grids, axis=1).sum()) != a["footprint_depth"].size:
            _fail("bad_shape", "footprint depth does not add up to the boxes' grids")
    if "crops" in a or "crop_shapes" in a:
        shapes = a.get("crop_shapes")
        if shapes is None or "crops" not in a or shapes.shape != (n, 2) or (n and shapes.min() < 1) \
                or a["crops"].ndim != 1:
            _fail("bad_shape", "crops need crop_shapes (N, 2) of positive sizes")
        if sum(int(hh) * int(ww) * 3 for hh, ww in shapes.tolist()) != a["crops"].size:
            _fail("bad_shape", "crops do not add up to their shapes")
    if "features" in a and (a["features"].ndim != 2 or a["features"].shape[0] != n):
        _fail("bad_shape", f"features must be ({n}, D)")
    if "orb" in a or "orb_counts" in a:
        counts = a.get("orb_counts")
        if counts is None or "orb" not in a or counts.shape != (n, 1) or (n and counts.min() < 0) \
                or a["orb"].ndim != 1 or sum(int(c) for c in counts[:, 0].tolist()) * 32 != a["orb"].size:
            _fail("bad_shape", "orb descriptors need orb_counts (N, 1) adding up to a flat (K * 32,) buffer")


# ----------------------------------------------------------------------------------------- the data plane


@dataclass
class DataPlane:
    """The stages with their models. ``detect`` maps an ``Acquired`` frame to ``Detections``."""

    detect: Callable[[Acquired], Detections]
    extraction: Extraction = field(default_factory=Extraction.none)
    centre_from_class: bool = True  # project to the estimated object centre, not the surface seen
    # One object's several detections in a frame merged after projection (DetectionConfig's defaults); 0: off
    duplicate_width_fraction: float = 1.0
    duplicate_class_groups: tuple[tuple[str, ...], ...] = CONFUSABLE_CLASS_GROUPS
    counters: dict = field(default_factory=lambda: {"invalid_depth": 0, "duplicate_detections": 0,
                                                     "nonfinite_features": 0, "nonfinite_positions": 0})
    last_edge_ms: dict = field(default_factory=dict, repr=False)  # the latest edge_stages' time per stage (ms)

    def __post_init__(self) -> None:
        self._duplicate_group_of_class = class_group_ids(self.duplicate_class_groups)  # once, not per frame

    # -- the stages ----------------------------------------------------------------------------------

    def stage_detect(self, acq: Acquired) -> Detected:
        det = self.detect(acq)
        boxes = np.asarray(det.boxes_px, np.float32).reshape(-1, 4)
        patches, rects = depth_patches(acq.depth_mm, boxes)
        crops = crop_boxes(acq.color, boxes) if self.extraction.kind != FEATURE_NONE else None
        return Detected(acq.frame_id, acq.vehicle_id, acq.t_s, boxes, np.asarray(det.class_ids, np.int32),
                        np.asarray(det.confidences, np.float32), patches, rects,
                        footprint_depth(acq.depth_mm, boxes), acq.intrinsics, acq.cam_to_world, crops)

    def stage_project(self, det: Detected) -> Located:
        size = (det.intrinsics.width, det.intrinsics.height)
        positions, valid = project(det.frame_id, det.boxes, depth_windows(det.patches, det.rects), det.rects,
                                   det.intrinsics, det.cam_to_world, det.class_ids if self.centre_from_class else None,
                                   footprint_grids(det.footprints, det.boxes, size))
        invalid = int((~valid).sum())
        self.counters["invalid_depth"] += invalid
        keep = valid.copy()
        if self.duplicate_width_fraction > 0.0:
            unique = unique_by_footprint(positions[valid], det.class_ids[valid], det.confidences[valid],
                                         self.duplicate_width_fraction, self._duplicate_group_of_class)
            keep[np.flatnonzero(valid)[~unique]] = False
            self.counters["duplicate_detections"] += int((~unique).sum())
        crops = None if det.crops is None else [c for c, ok in zip(det.crops, keep) if ok]
        return Located(det.frame_id, det.vehicle_id, det.t_s, det.boxes[keep], det.class_ids[keep],
                       det.confidences[keep], positions[keep], invalid, crops)

    def stage_extract(self, loc: Located) -> Described:
        if self.extraction.kind == FEATURE_NONE:
            features = None
        else:
            if loc.crops is None:
                raise PipelineError("missing_array", f"features {self.extraction.kind} need crops")
            features = self.extraction.extract(loc.crops)
        return Described(loc.frame_id, loc.vehicle_id, loc.t_s, loc.boxes, loc.class_ids, loc.confidences,
                         loc.positions, loc.invalid_depth, features)

    def stage_match(self, desc: Described, replica: LocalMapReplica | None) -> Proposed:
        if replica is None:
            raise ValueError("partition point 4 matches against a local map replica: pass one")
        proposals = np.array([-1 if p is None else p for p in replica.match(desc.observations()).object_ids],
                             np.int64)
        return Proposed(**vars(desc), proposals=proposals, proposals_version=replica.version)

    def _run(self, name: str, value, replica: LocalMapReplica | None = None):
        if name == "match":
            return self.stage_match(value, replica)
        return {"detect": self.stage_detect, "project": self.stage_project, "extract": self.stage_extract}[name](value)

    # -- vehicle side ------------------------------------------------------------------------------

    def vehicle_stages(self, frame: Frame, y: int, replica: LocalMapReplica | None = None) -> Intermediate:
        row = partition(y)
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        value = acquire(frame)
        timings["acquire_ms"] = (time.perf_counter() - t0) * 1e3
        header = {"frame_id": value.frame_id, "vehicle_id": value.vehicle_id, "index": int(value.index),
                  "t_s": value.t_s, "y": int(y)}
        for name in row.vehicle_stages:
            t0 = time.perf_counter()
            value = self._run(name, value, replica)
            timings[name + "_ms"] = (time.perf_counter() - t0) * 1e3
        header["stage_ms"] = timings
        arrays, extra = self._ship(row, value)
        header.update(extra)
        return Intermediate(header, arrays)

    def _ship(self, row: Partition, value) -> tuple[dict[str, np.ndarray], dict]:
        """The arrays (and header fields) the table says ``row.y`` ships, from its last stage's output."""
        available: dict[str, np.ndarray] = {}
        if isinstance(value, Acquired):
            available.update(color=value.color, depth_mm=value.depth_mm)
        else:
            available.update(boxes=value.boxes, class_ids=value.class_ids, confidences=value.confidences)
        if isinstance(value, (Acquired, Detected)):
            intr = value.intrinsics
            available.update(cam_to_world=value.cam_to_world, intrinsics=np.array(
                [intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height], np.float64))
        if isinstance(value, Detected):
            available.update(depth_patches=value.patches, patch_rects=value.rects, footprint_depth=value.footprints)
        if isinstance(value, _Placed):
            available["positions"] = value.positions
        if isinstance(value, Proposed):
            available["proposals"] = value.proposals
        arrays = {name: available[name] for name in row.ships}
        extra = {key: int(getattr(value, key)) for key in row.header}
        if row.payload == "crops" and value.crops is not None:
            arrays["crops"], arrays["crop_shapes"] = pack_ragged(value.crops, 2, np.uint8)
        elif row.payload == "features":
            arrays.update(_pack_features(self.extraction, value.features, len(value.boxes)))
        return arrays, extra

    # -- edge side ---------------------------------------------------------------------------------

    def received(self, inter: Intermediate):
        """An (already validated) intermediate as the typed output of the vehicle's last stage."""
        h, a = inter.header, inter.arrays
        row = partition(inter.y)
        ids = (h["frame_id"], h["vehicle_id"], float(h["t_s"]))
        kind = self.extraction.kind
        if row.y == 0:
            return Acquired(h["frame_id"], h["vehicle_id"], int(h["index"]), float(h["t_s"]), a["color"],
                            a["depth_mm"], _intrinsics(a["intrinsics"]), a["cam_to_world"], None)
        crops = None
        if row.payload == "crops" and kind != FEATURE_NONE:
            if "crops" not in a:
                raise PipelineError("missing_array", f"features {kind} need crops at y={row.y}")
            crops = unpack_ragged(a["crops"], a["crop_shapes"], (3,))
        detected = (a["boxes"], a["class_ids"], a["confidences"])
        if row.y == 1:
            return Detected(*ids, *detected, a["depth_patches"], a["patch_rects"], a["footprint_depth"],
                            _intrinsics(a["intrinsics"]),
                            a["cam_to_world"], crops)
        invalid = int(h.get("invalid_depth", 0))
        if row.y == 2:
            return Located(*ids, *detected, a["positions"], invalid, crops)
        described = Described(*ids, *detected, a["positions"], invalid, _unpack_features(kind, a))
        if row.y == 3:
            return described
        version = h.get("proposals_version")
        return Proposed(**vars(described), proposals=a["proposals"], proposals_version=version)

    def edge_stages(self, inter: Intermediate) -> tuple[FrameObservations, list[int | None] | None, int | None]:
        """The stages after ``y``; returns the observations for the map, and y=4's proposals and version. Each
        stage's time goes to ``last_edge_ms`` (``decode``: reading the intermediate into the stages' input)."""
        row = partition(inter.y)
        times = self.last_edge_ms = {}
        t0 = time.perf_counter()
        value = self.received(inter)
        times["decode"] = (time.perf_counter() - t0) * 1e3
        for name in row.edge_plane_stages:
            t0 = time.perf_counter()
            value = self._run(name, value)
            times[name] = (time.perf_counter() - t0) * 1e3
        obs = self._clean(value.observations())
        proposals = None
        version = None
        if isinstance(value, Proposed):
            proposals = [None if p < 0 else int(p) for p in value.proposals]
            version = value.proposals_version if _is_int(value.proposals_version) else None
            if len(proposals) != len(obs):
                proposals = None  # some rows were dropped as invalid: re-match
        return obs, proposals, version

    def _clean(self, obs: FrameObservations) -> FrameObservations:
        """Drop detections that must not become objects: non-finite positions or features."""
        keep = np.all(np.isfinite(obs.positions_m), axis=1) if len(obs) else np.zeros(0, bool)
        self.counters["nonfinite_positions"] += int((~keep).sum())
        features = obs.features
        if self.extraction.kind == FEATURE_LATENT and features is not None and len(obs):
            finite = np.all(np.isfinite(features), axis=1)
            self.counters["nonfinite_features"] += int((keep & ~finite).sum())
            keep &= finite
        if keep.all():
            return obs
        if self.extraction.kind == FEATURE_ORB and features is not None:
            features = [f for f, k in zip(features, keep) if k]
        elif features is not None:
            features = np.asarray(features)[keep]
        return FrameObservations(obs.frame_id, obs.vehicle_id, obs.t_s, obs.class_ids[keep], obs.positions_m[keep],
                                 obs.confidences[keep], features)


def _intrinsics(values: np.ndarray) -> Intrinsics:
    return Intrinsics(*[float(x) for x in values[:4]], int(values[4]), int(values[5]))


def _pack_features(extraction: Extraction, features, n: int) -> dict[str, np.ndarray]:
    kind = extraction.kind
    if kind == FEATURE_LATENT:
        return {"features": np.asarray(features, np.float32).reshape(n, extraction.latent_dim)}
    if kind == FEATURE_ORB:
        flat, counts = pack_ragged([np.asarray(f, np.uint8).reshape(-1, 32) for f in features], 1, np.uint8)
        return {"orb": flat, "orb_counts": counts}
    return {}


def _unpack_features(kind: str, arrays: dict[str, np.ndarray]):
    if kind == FEATURE_LATENT:
        if "features" not in arrays:
            raise PipelineError("missing_array", "latent features expected")
        return arrays["features"]
    if kind == FEATURE_ORB:
        if "orb" not in arrays:
            raise PipelineError("missing_array", "orb descriptors expected")
        return unpack_ragged(arrays["orb"], arrays["orb_counts"], (32,))
    return None


def data_plane_from_config(config, trace=None) -> DataPlane:
    """A ``DataPlane`` from a ``livemap.config.DataPlaneConfig``. The oracle detector reads ground truth:
    from the frames themselves on a vehicle, from ``trace`` (or ``config.oracle_trace``) on an edge."""
    from livemap.detection import OnnxDetector, OracleDetector
    from livemap.features import OrbExtractor, VaeEncoder
    from livemap.onnx_model import providers_from_config, session_options
    from livemap.trace import open_trace

    if config.detector == "oracle":
        if trace is None and config.oracle_trace is not None:
            trace = open_trace(config.oracle_trace)
        detect = oracle_detect(OracleDetector(), trace)
    else:
        detect = onnx_detect(OnnxDetector(config.detector, providers=providers_from_config(config.execution),
                                          conf_threshold=config.detection.conf_threshold,
                                          iou_threshold=config.detection.iou_threshold,
                                          nms_class_groups=config.detection.nms_class_groups,
                                          session_options=session_options(config.onnx_threads)))
    if config.features == "vae":
        if config.vae is None:
            raise ValueError("features: vae needs data_plane.vae, the encoder's .onnx path")
        extraction = Extraction.vae(VaeEncoder(config.vae, providers=providers_from_config(config.execution),
                                               session_options=session_options(config.onnx_threads)))
    elif config.features == "orb":
        extraction = Extraction.orb(OrbExtractor())
    else:
        extraction = Extraction.none()
    return DataPlane(detect, extraction, centre_from_class=config.centre_from_class,
                     duplicate_width_fraction=config.detection.duplicate_width_fraction,
                     duplicate_class_groups=tuple(tuple(g) for g in config.detection.nms_class_groups))
