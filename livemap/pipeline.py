"""The partitioned data plane (DESIGN.md, "The two planes"): stage functions, and where they run by ``y``.

    y | vehicle runs            | vehicle ships                                     | edge runs
    0 | nothing                 | colour + depth + pose + intrinsics                | detect .. combine
    1 | detect                  | boxes, classes, confidences, crops, depth patches | project .. combine
    2 | + project               | boxes, world positions, crops                     | extract .. combine
    3 | + extract               | boxes, world positions, features                  | match, combine
    4 | + match (local replica) | the above + proposed object ids                   | combine (verify)

The stages are pure functions of typed inputs. Randomness (the depth sampler) is seeded from the frame's
identity and the detection's index, and every stage reads the same representation wherever it runs:
depth as 16-bit millimetres, positions as float32, crops as the exact pixels. So with lossless codecs the
map is the same whatever ``y`` was (``tests/test_pipeline.py`` checks it on generated traces).

``vehicle_stages(frame, y)`` returns an ``Intermediate`` (a header and arrays, ``to_wire()`` for ZeroMQ);
``edge_stages(intermediate)`` finishes it into ``FrameObservations`` (and proposals) for ``LiveMap.apply``.
Input from the wire is checked (``Intermediate.from_wire``); a bad message raises ``PipelineError`` with a
counter key, never crashes the edge.
"""

from __future__ import annotations

import time
import zlib
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from livemap.classes import CLASS_FOOTPRINT_M, CLASS_NAMES, CONFUSABLE_CLASS_GROUPS, class_group_ids
from livemap.codec import DEFAULT_LIMITS, CodecError, Limits, decode_arrays, encode_arrays
from livemap.detection import Detections
from livemap.features import crop_boxes
from livemap.geometry import (Intrinsics, camera_to_world, centre_offset_m, pixel_to_camera, robust_depth,
                              robust_depth_window, surface_angle_rad)
from livemap.map import (FEATURE_LATENT, FEATURE_NONE, FEATURE_ORB, FrameObservations, LocalMapReplica,
                         unique_by_footprint)
from livemap.trace import Frame, depth_m_to_mm, depth_mm_to_m

PARTITIONS = (0, 1, 2, 3, 4)
MAX_DETECTIONS = 1000
MAX_IMAGE_SIDE_PX = 8192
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
    flat = [depth_mm[r0:r1, c0:c1].ravel() for c0, r0, c1, r1 in rects]
    return (np.concatenate(flat) if flat else np.zeros(0, np.uint16)).astype(np.uint16), rects


def project(frame_id: str, boxes_px: np.ndarray, patches: np.ndarray, rects: np.ndarray,
            intrinsics: Intrinsics, cam_to_world: np.ndarray,
            class_ids: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World positions (float32) of the box centres at their robust depth (paper eqs. 3-4); ``valid`` False
    where the depth was invalid (such a detection makes no object). With ``class_ids`` each point is moved
    from the surface seen to the object's estimated centre (``centre_offset_m``), so that views of one
    object from different sides agree."""
    n = len(boxes_px)
    positions = np.zeros((n, 3), np.float32)
    valid = np.zeros(n, bool)
    offset = 0
    size = (intrinsics.width, intrinsics.height)
    for i, (box, (c0, r0, c1, r1)) in enumerate(zip(boxes_px, rects)):
        count = int(max(c1 - c0, 0) * max(r1 - r0, 0))
        window = depth_mm_to_m(patches[offset:offset + count].reshape(max(r1 - r0, 0), max(c1 - c0, 0)))
        offset += count
        d = robust_depth(window, box, seed=detection_seed(frame_id, i), origin_px=(int(c0), int(r0)),
                         image_size=size)
        if not np.isfinite(d):
            continue
        u, v = (box[0] + box[2]) / 2.0, (box[1] + box[3]) / 2.0
        surface = camera_to_world(pixel_to_camera(u, v, d, intrinsics), cam_to_world)
        if class_ids is not None:
            # From the surface the camera sees to the object's centre, along the horizontal viewing ray.
            length_m, width_m = CLASS_FOOTPRINT_M[CLASS_NAMES[int(class_ids[i])]]
            ray = surface[:2] - cam_to_world[:2, 3]
            norm = float(np.linalg.norm(ray))
            if norm > 1e-6:
                apparent_m = (box[2] - box[0] + 1.0) * d / intrinsics.fx
                angle = surface_angle_rad(window, (int(c0), int(r0)), intrinsics, cam_to_world)
                surface[:2] += ray / norm * centre_offset_m(length_m, width_m, apparent_m, angle)
        positions[i] = surface.astype(np.float32)
        valid[i] = np.all(np.isfinite(positions[i]))
    return positions, valid


def pack_crops(crops: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    shapes = np.array([c.shape[:2] for c in crops], np.int32).reshape(-1, 2)
    flat = np.concatenate([c.ravel() for c in crops]) if crops else np.zeros(0, np.uint8)
    return flat.astype(np.uint8), shapes


def unpack_crops(flat: np.ndarray, shapes: np.ndarray) -> list[np.ndarray]:
    crops, offset = [], 0
    for h, w in shapes:
        count = int(h) * int(w) * 3
        crops.append(flat[offset:offset + count].reshape(int(h), int(w), 3))
        offset += count
    return crops


def onnx_detect(detector) -> Callable[[Acquired], Detections]:
    """Detection with an ``OnnxDetector`` (or anything with ``detect(color_rgb)``)."""
    return lambda acq: detector.detect(acq.color)


def oracle_detect(oracle, trace=None) -> Callable[[Acquired], Detections]:
    """Detection from ground truth with an ``OracleDetector``. On the edge (y = 0) the frame's ground truth is
    not shipped, so it is looked up in ``trace`` by vehicle and frame index."""
    cache: dict[str, dict[int, Frame]] = {}

    def run(acq: Acquired) -> Detections:
        frame = acq.frame
        if frame is None:
            if trace is None:
                raise ValueError("the oracle detector needs the trace to detect on the edge")
            if acq.vehicle_id not in cache:
                cache[acq.vehicle_id] = {f.index: f for f in trace.frames(acq.vehicle_id, load_images=False)}
            frame = cache[acq.vehicle_id][acq.index]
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


@dataclass
class Intermediate:
    """What a vehicle ships for partition point ``y``: a small header and named arrays."""

    header: dict
    arrays: dict[str, np.ndarray]

    @property
    def y(self) -> int:
        return int(self.header["y"])

    def to_wire(self, compress: bool = True) -> list[bytes]:
        return encode_arrays(self.header, self.arrays, compress=compress)

    def nbytes_raw(self) -> int:
        return sum(a.nbytes for a in self.arrays.values())

    @classmethod
    def from_wire(cls, frames: list[bytes], limits: Limits = DEFAULT_LIMITS) -> "Intermediate":
        try:
            header, arrays = decode_arrays(frames, limits)
        except CodecError as exc:
            raise PipelineError(exc.reason, str(exc)) from None
        inter = cls(header, arrays)
        validate_intermediate(inter)
        return inter


_REQUIRED = {
    0: {"color": "uint8", "depth_mm": "uint16", "cam_to_world": "float64", "intrinsics": "float64"},
    1: {"boxes": "float32", "class_ids": "int32", "confidences": "float32", "depth_patches": "uint16",
        "patch_rects": "int32", "cam_to_world": "float64", "intrinsics": "float64"},
    2: {"boxes": "float32", "class_ids": "int32", "confidences": "float32", "positions": "float32"},
    3: {"boxes": "float32", "class_ids": "int32", "confidences": "float32", "positions": "float32"},
    4: {"boxes": "float32", "class_ids": "int32", "confidences": "float32", "positions": "float32",
        "proposals": "int64"},
}
_OPTIONAL = {"crops": "uint8", "crop_shapes": "int32", "features": "float32", "orb": "uint8", "orb_counts": "int32"}


def _fail(reason: str, detail: str):
    raise PipelineError(reason, detail)


def validate_intermediate(inter: Intermediate) -> None:
    """Every check the edge needs before trusting a vehicle's intermediate (network input is untrusted)."""
    h, a = inter.header, inter.arrays
    for key, kind in (("frame_id", str), ("vehicle_id", str), ("index", int), ("t_s", (int, float)), ("y", int)):
        if not isinstance(h.get(key), kind) or isinstance(h.get(key), bool):
            _fail("bad_header", f"header field {key!r} missing or of the wrong type")
    y = h["y"]
    if y not in PARTITIONS:
        _fail("bad_partition", f"y={y!r}")
    if not np.isfinite(h["t_s"]) or len(h["frame_id"]) > 256 or len(h["vehicle_id"]) > 128:
        _fail("bad_header", "t_s not finite or ids too long")
    allowed = {**_REQUIRED[y], **_OPTIONAL}
    for name, dtype in _REQUIRED[y].items():
        if name not in a:
            _fail("missing_array", f"y={y} needs {name!r}")
    for name, arr in a.items():
        if name not in allowed:
            _fail("unexpected_array", f"{name!r} at y={y}")
        if arr.dtype.name != allowed[name]:
            _fail("bad_dtype", f"{name!r} is {arr.dtype}, expected {allowed[name]}")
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
    n = a["boxes"].shape[0]
    if a["boxes"].shape != (n, 4) or n > MAX_DETECTIONS or not np.all(np.isfinite(a["boxes"])):
        _fail("bad_shape", "boxes must be a finite (N, 4) array")
    for name in ("class_ids", "confidences") + (("proposals",) if y == 4 else ()):
        if a[name].shape != (n,):
            _fail("bad_shape", f"{name} must have {n} entries")
    if n and (a["class_ids"].min() < 0 or a["class_ids"].max() >= len(CLASS_NAMES)):
        _fail("bad_value", "class id out of range")
    if n and not (np.all(np.isfinite(a["confidences"])) and a["confidences"].min() >= 0
                  and a["confidences"].max() <= 1):
        _fail("bad_value", "confidences must lie in [0, 1]")
    if y >= 2 and a["positions"].shape != (n, 3):
        _fail("bad_shape", f"positions must be ({n}, 3)")
    if y == 1:
        rects = a["patch_rects"]
        if rects.shape != (n, 4) or (n and (rects.min() < 0 or np.any(rects[:, 2] < rects[:, 0])
                                            or np.any(rects[:, 3] < rects[:, 1]))):
            _fail("bad_shape", "patch_rects must be (N, 4) c0, r0, c1, r1")
        if int(np.sum((rects[:, 2] - rects[:, 0]).astype(np.int64) * (rects[:, 3] - rects[:, 1]))) \
                != a["depth_patches"].size:
            _fail("bad_shape", "depth patches do not add up to their rects")
    if "crops" in a or "crop_shapes" in a:
        shapes = a.get("crop_shapes")
        if shapes is None or "crops" not in a or shapes.shape != (n, 2) or (n and shapes.min() < 1):
            _fail("bad_shape", "crops need crop_shapes (N, 2) of positive sizes")
        if int(np.sum(shapes[:, 0].astype(np.int64) * shapes[:, 1] * 3)) != a["crops"].size:
            _fail("bad_shape", "crops do not add up to their shapes")
    if "features" in a and (a["features"].ndim != 2 or a["features"].shape[0] != n):
        _fail("bad_shape", f"features must be ({n}, D)")
    if "orb" in a or "orb_counts" in a:
        counts = a.get("orb_counts")
        if counts is None or "orb" not in a or counts.shape != (n,) or (n and counts.min() < 0) \
                or a["orb"].ndim != 2 or a["orb"].shape[1] != 32 or int(counts.sum()) != a["orb"].shape[0]:
            _fail("bad_shape", "orb descriptors need orb_counts (N,) adding up to (K, 32)")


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

    def __post_init__(self) -> None:
        self._duplicate_group_of_class = class_group_ids(self.duplicate_class_groups)  # once, not per frame

    # -- vehicle side ------------------------------------------------------------------------------

    def vehicle_stages(self, frame: Frame, y: int, replica: LocalMapReplica | None = None) -> Intermediate:
        if y not in PARTITIONS:
            raise ValueError(f"partition point y must be one of {PARTITIONS}, got {y!r}")
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        acq = acquire(frame)
        timings["acquire_ms"] = (time.perf_counter() - t0) * 1e3
        header = {"frame_id": acq.frame_id, "vehicle_id": acq.vehicle_id, "index": int(acq.index),
                  "t_s": acq.t_s, "y": int(y)}
        state = {"acq": acq, "frame_id": acq.frame_id, "vehicle_id": acq.vehicle_id, "t_s": acq.t_s}
        for stage in range(1, y + 1):
            t0 = time.perf_counter()
            self._run_stage(stage, state, replica)
            timings[_STAGE_NAMES[stage] + "_ms"] = (time.perf_counter() - t0) * 1e3
        header["stage_ms"] = timings
        return Intermediate(header, self._ship(state, y, header))

    def _run_stage(self, stage: int, state: dict, replica: LocalMapReplica | None = None) -> None:
        acq: Acquired | None = state.get("acq")
        if stage == 1:
            det = self.detect(acq)
            state["boxes"] = np.asarray(det.boxes_px, np.float32).reshape(-1, 4)
            state["class_ids"] = np.asarray(det.class_ids, np.int32)
            state["confidences"] = np.asarray(det.confidences, np.float32)
            state["patches"], state["rects"] = depth_patches(acq.depth_mm, state["boxes"])
            if self.extraction.kind != FEATURE_NONE:
                state["crops"] = crop_boxes(acq.color, state["boxes"])
            state["intrinsics"], state["cam_to_world"] = acq.intrinsics, acq.cam_to_world
        elif stage == 2:
            positions, valid = project(state["frame_id"], state["boxes"], state["patches"], state["rects"],
                                       state["intrinsics"], state["cam_to_world"],
                                       state["class_ids"] if self.centre_from_class else None)
            self.counters["invalid_depth"] += int((~valid).sum())
            state["invalid_depth"] = int((~valid).sum())
            keep = valid.copy()
            if self.duplicate_width_fraction > 0.0:
                unique = unique_by_footprint(positions[valid], state["class_ids"][valid], state["confidences"][valid],
                                             self.duplicate_width_fraction, self._duplicate_group_of_class)
                keep[np.flatnonzero(valid)[~unique]] = False
                self.counters["duplicate_detections"] += int((~unique).sum())
            for key in ("boxes", "class_ids", "confidences"):
                state[key] = state[key][keep]
            state["positions"] = positions[keep]
            if "crops" in state:
                state["crops"] = [c for c, ok in zip(state["crops"], keep) if ok]
        elif stage == 3:
            if self.extraction.kind == FEATURE_NONE:
                state["features"] = None
            else:
                state["features"] = self.extraction.extract(state.pop("crops"))
        elif stage == 4:
            if replica is None:
                raise ValueError("partition point 4 matches against a local map replica: pass one")
            obs = self._observations(state)
            state["proposals"] = np.array([-1 if p is None else p for p in replica.match(obs).object_ids],
                                          np.int64)
            state["proposals_version"] = replica.version

    def _observations(self, state: dict) -> FrameObservations:
        features = state.get("features")
        return FrameObservations(state["frame_id"], state["vehicle_id"], state["t_s"], state["class_ids"],
                                 state["positions"], state["confidences"], features)

    def _ship(self, state: dict, y: int, header: dict) -> dict[str, np.ndarray]:
        acq: Acquired = state["acq"]
        intr = acq.intrinsics
        intr_arr = np.array([intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height], np.float64)
        if y == 0:
            return {"color": acq.color, "depth_mm": acq.depth_mm, "cam_to_world": acq.cam_to_world,
                    "intrinsics": intr_arr}
        arrays = {"boxes": state["boxes"], "class_ids": state["class_ids"], "confidences": state["confidences"]}
        if y == 1:
            arrays.update(depth_patches=state["patches"], patch_rects=state["rects"],
                          cam_to_world=acq.cam_to_world, intrinsics=intr_arr)
        else:
            arrays["positions"] = state["positions"]
            header["invalid_depth"] = state["invalid_depth"]
        if y in (1, 2) and "crops" in state:
            arrays["crops"], arrays["crop_shapes"] = pack_crops(state["crops"])
        if y >= 3:
            arrays.update(_pack_features(self.extraction, state["features"], len(state["boxes"])))
        if y == 4:
            arrays["proposals"] = state["proposals"]
            header["proposals_version"] = int(state["proposals_version"])
        return arrays

    # -- edge side ---------------------------------------------------------------------------------

    def edge_stages(self, inter: Intermediate) -> tuple[FrameObservations, list[int | None] | None, int | None]:
        """The stages after ``y``; returns the observations for the map, and y=4's proposals and version."""
        h, a = inter.header, inter.arrays
        y = int(h["y"])
        state: dict = {"frame_id": h["frame_id"], "vehicle_id": h["vehicle_id"], "t_s": float(h["t_s"])}
        if y == 0:
            intr = Intrinsics(*[float(x) for x in a["intrinsics"][:4]], int(a["intrinsics"][4]),
                              int(a["intrinsics"][5]))
            state["acq"] = Acquired(h["frame_id"], h["vehicle_id"], int(h["index"]), float(h["t_s"]), a["color"],
                                    a["depth_mm"], intr, a["cam_to_world"], None)
        else:
            for key in ("boxes", "class_ids", "confidences"):
                state[key] = a[key]
        if y == 1:
            state["patches"], state["rects"] = a["depth_patches"], a["patch_rects"]
            state["cam_to_world"] = a["cam_to_world"]
            state["intrinsics"] = Intrinsics(*[float(x) for x in a["intrinsics"][:4]], int(a["intrinsics"][4]),
                                             int(a["intrinsics"][5]))
        if y in (1, 2) and "crops" in a:
            state["crops"] = unpack_crops(a["crops"], a["crop_shapes"])
        if y >= 2:
            state["positions"] = a["positions"]
        if y >= 3:
            state["features"] = _unpack_features(self.extraction.kind, a)
        if y == 1 and self.extraction.kind != FEATURE_NONE and "crops" not in state:
            raise PipelineError("missing_array", f"features {self.extraction.kind} need crops at y=1")
        for stage in range(max(y, 0) + 1, 4):
            if stage == 1 and state.get("acq") is not None:
                self._run_stage(1, state)
            elif stage in (2, 3):
                if stage == 3 and self.extraction.kind != FEATURE_NONE and "crops" not in state:
                    raise PipelineError("missing_array", f"features {self.extraction.kind} need crops")
                self._run_stage(stage, state)
        obs = self._clean(self._observations(state))
        proposals = None
        version = None
        if y == 4:
            proposals = [None if p < 0 else int(p) for p in a["proposals"]]
            version = h.get("proposals_version") if isinstance(h.get("proposals_version"), int) else None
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


_STAGE_NAMES = {1: "detect", 2: "project", 3: "extract", 4: "match"}


def _pack_features(extraction: Extraction, features, n: int) -> dict[str, np.ndarray]:
    kind = extraction.kind
    if kind == FEATURE_LATENT:
        return {"features": np.asarray(features, np.float32).reshape(n, extraction.latent_dim)}
    if kind == FEATURE_ORB:
        counts = np.array([len(f) for f in features], np.int32)
        flat = np.concatenate([np.asarray(f, np.uint8).reshape(-1, 32) for f in features]) if n else \
            np.zeros((0, 32), np.uint8)
        return {"orb": flat.reshape(-1, 32), "orb_counts": counts}
    return {}


def _unpack_features(kind: str, arrays: dict[str, np.ndarray]):
    if kind == FEATURE_LATENT:
        if "features" not in arrays:
            raise PipelineError("missing_array", "latent features expected")
        return arrays["features"]
    if kind == FEATURE_ORB:
        if "orb" not in arrays:
            raise PipelineError("missing_array", "orb descriptors expected")
        out, offset = [], 0
        for c in arrays["orb_counts"]:
            out.append(arrays["orb"][offset:offset + int(c)])
            offset += int(c)
        return out
    return None


def data_plane_from_config(config, trace=None) -> DataPlane:
    """A ``DataPlane`` from a ``livemap.config.DataPlaneConfig``. The oracle detector reads ground truth:
    from the frames themselves on a vehicle, from ``trace`` (or ``config.oracle_trace``) on an edge."""
    from livemap.detection import OnnxDetector, OracleDetector
    from livemap.features import OrbExtractor, VaeEncoder
    from livemap.onnx_model import session_options
    from livemap.trace import open_trace

    if config.detector == "oracle":
        if trace is None and config.oracle_trace is not None:
            trace = open_trace(config.oracle_trace)
        detect = oracle_detect(OracleDetector(), trace)
    else:
        detect = onnx_detect(OnnxDetector(config.detector, conf_threshold=config.detection.conf_threshold,
                                          iou_threshold=config.detection.iou_threshold,
                                          nms_class_groups=config.detection.nms_class_groups,
                                          session_options=session_options(config.onnx_threads)))
    if config.features == "vae":
        if config.vae is None:
            raise ValueError("features: vae needs data_plane.vae, the encoder's .onnx path")
        extraction = Extraction.vae(VaeEncoder(config.vae, session_options=session_options(config.onnx_threads)))
    elif config.features == "orb":
        extraction = Extraction.orb(OrbExtractor())
    else:
        extraction = Extraction.none()
    return DataPlane(detect, extraction, centre_from_class=config.centre_from_class,
                     duplicate_width_fraction=config.detection.duplicate_width_fraction,
                     duplicate_class_groups=tuple(tuple(g) for g in config.detection.nms_class_groups))
