"""The LiveMap wire protocol over ZeroMQ (docs/design.md, "Wire"): every message a typed record.

Every message is ``[PROTOCOL, type, header, buffer...]``: a protocol/version frame, a one-byte message type, a
msgpack header and raw (LZ4) array buffers (``livemap.codec``). Sockets and the records on them:

* vehicle DEALER -> edge ROUTER (``upload`` endpoint): ``Upload`` (an intermediate), ``ControlRequest`` (the
  vehicle's ``VehicleReport``), ``Heartbeat``; the edge answers on the same connection with ``Result`` (a
  frame's fate: applied, dropped with a reason, or rejected), ``ControlResponse`` and ``Heartbeat``.
* edge PUB -> vehicle SUB (``deltas`` endpoint): ``DeltaMessage``.
* vehicle DEALER -> edge ROUTER (``snapshots`` endpoint): ``SnapshotRequest`` -> ``SnapshotMessage``.
* the edge's map owner <-> its workers (``ipc://``, ``WORKER_PROTOCOL``): ``WorkerJob``, ``WorkerReady``,
  ``WorkerResult``.

``encode(record)`` gives the frames; ``decode(frames)`` checks the protocol, the type, the header's fields and the
arrays' dtypes, shapes and values and returns the record, or raises ``WireError`` with a short ``reason`` (the
counter key). Input from the network is untrusted: nothing is unpickled, sizes are capped (in Python integers)
before anything is decompressed, and no exception but ``WireError`` leaves ``decode``.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, fields, replace
from typing import ClassVar

import msgpack
import numpy as np

from livemap.codec import DEFAULT_LIMITS, CodecError, Limits, decode_arrays, encode_arrays, pack_ragged, \
    unpack_ragged
from livemap.control.policy import ChannelQuality, Decision, FleetRecord, Hardware, VehicleReport
from livemap.limits import (MAX_FRAME_ID_CHARS, MAX_MESSAGE_BYTES, MAX_OBJECTS_PER_MESSAGE, MAX_REASON_CHARS,
                            MAX_TEXT_CHARS, is_vehicle_id)
from livemap.map import Delta, FrameObservations, ObjectState, Snapshot
from livemap.partition import PARTITIONS, PLANE_STAGES
from livemap.pipeline import Intermediate, PipelineError, validate_intermediate

# 3: typed records; ragged arrays packed one way; control requests carry a VehicleReport. 4: an upload carries its
# send time and the vehicle's pose; object states name their vehicles in arrays (no header cap on a map's size);
# snapshots come in chunks. 5: a result carries the edge's time per stage and in its queue; a control response
# carries the connected vehicles' records (D-HEAD's fleet). 6: a y = 1 upload carries the vehicle boxes' footprint
# depth grids (``footprint_depth``: the centre's L-shape fit, livemap.geometry). 7: that grid reaches half the box's
# width past each side (``FOOTPRINT_MARGIN_FRACTION``): an LMAP/6 vehicle's grid would be read at the wrong columns.
PROTOCOL = b"LMAP/7"
# The edge's internal owner <-> worker messages. 2: a job carries the upload as it arrived (compressed); 3: a result
# carries its time per stage; 4: the jobs' uploads are LMAP/6's; 5: LMAP/7's.
WORKER_PROTOCOL = b"LMAPW/5"

UPLOAD, RESULT, CONTROL_REQUEST, CONTROL_RESPONSE, HEARTBEAT, DELTA, SNAPSHOT_REQUEST, SNAPSHOT = range(1, 9)
WORKER_JOB, WORKER_READY, WORKER_RESULT = range(1, 4)

__all__ = ["PROTOCOL", "WORKER_PROTOCOL", "MAX_MESSAGE_BYTES", "WireError", "encode", "decode", "decode_worker",
           "Upload", "Result", "Heartbeat", "ControlRequest", "ControlResponse", "DeltaMessage",
           "SnapshotRequest", "SnapshotMessage", "snapshot_chunks", "merge_chunks", "DEFERRED_ARRAYS", "peek_upload", "WorkerJob", "WorkerReady", "WorkerResult", "EDGE_TIMES"]


class WireError(ValueError):
    """A rejected message. ``reason`` is the counter key; where the header was readable, ``record`` is the type the
    message claimed and ``header`` its fields (so the edge can answer a malformed upload with a ``Result``)."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.record: type | None = None
        self.header: dict | None = None


# ------------------------------------------------------------------------------------------ field checks


def _int(h: dict, key: str, optional: bool = False, lo: int | None = 0, hi: int | None = None):
    value = h.get(key)
    if value is None and optional:
        return None
    if type(value) is not int or (lo is not None and value < lo) or (hi is not None and value > hi):
        raise WireError("bad_header", f"{key!r} must be an integer{'' if lo is None else f' >= {lo}'}"
                                      f"{'' if hi is None else f' <= {hi}'}, got {value!r:.40}")
    return value


def _float(h: dict, key: str, optional: bool = False, lo: float = -math.inf, hi: float = math.inf):
    value = h.get(key)
    if value is None and optional:
        return None
    if type(value) not in (int, float) or not math.isfinite(value) or not lo <= value <= hi:
        raise WireError("bad_header", f"{key!r} must be a finite number in [{lo:g}, {hi:g}], got {value!r:.40}")
    return float(value)


def _str(h: dict, key: str, optional: bool = False, max_chars: int = MAX_TEXT_CHARS):
    value = h.get(key)
    if value is None and optional:
        return None
    if not isinstance(value, str) or not value or len(value) > max_chars:
        raise WireError("bad_header", f"{key!r} must be a string of 1..{max_chars} characters")
    return value


def _vehicle_id(h: dict, key: str = "vehicle_id") -> str:
    value = h.get(key)
    if not is_vehicle_id(value):
        raise WireError("bad_header", f"{key!r} must be a vehicle id (letters, digits, _.:-, at most 64)")
    return value


def _map(h: dict, key: str) -> dict:
    value = h.get(key)
    if not isinstance(value, dict):
        raise WireError("bad_header", f"{key!r} must be a map")
    return value


def _no_arrays(arrays: dict) -> None:
    if arrays:
        raise WireError("unexpected_array", f"this message carries no arrays, got {sorted(arrays)[:4]}")


# ------------------------------------------------------------------------------------------ the records


def _point(h: dict, key: str, dims: int, limit: float = 1e9, optional: bool = True):
    value = h.get(key)
    if value is None and optional:
        return None
    if not isinstance(value, list) or len(value) != dims:
        raise WireError("bad_header", f"{key!r} must be a list of {dims} numbers")
    return tuple(_float({key: v}, key, lo=-limit, hi=limit) for v in value)


@dataclass(frozen=True)
class Upload:
    """vehicle -> edge: one frame's intermediate; ``seq`` is the vehicle's own, echoed in the ``Result``.

    ``sent_unix_s``: the vehicle's wall clock when it sent the frame (stamped by ``encode`` when None), so the edge
    measures a frame's deadline from its sending, time in socket buffers included. ``pose_m``: the camera's position
    (world metres) when the frame was taken, what the edge checks the frame's objects against (its coverage)."""

    TYPE: ClassVar[int] = UPLOAD
    seq: int
    intermediate: Intermediate
    sent_unix_s: float | None = None
    pose_m: tuple[float, float, float] | None = None

    @property
    def vehicle_id(self) -> str:
        return self.intermediate.header["vehicle_id"]

    @property
    def frame_id(self) -> str:
        return self.intermediate.header["frame_id"]

    def to_wire(self):
        sent = time.time() if self.sent_unix_s is None else float(self.sent_unix_s)
        pose = None if self.pose_m is None else [float(v) for v in self.pose_m]
        return {**self.intermediate.header, "seq": int(self.seq), "sent_unix_s": sent, "pose_m": pose}, \
            self.intermediate.arrays

    @classmethod
    def from_wire(cls, header: dict, arrays: dict) -> "Upload":
        header = dict(header)
        seq = _int(header, "seq")
        sent = _float(header, "sent_unix_s", lo=0.0, hi=1e11)
        pose = _point(header, "pose_m", 3)
        for key in ("seq", "sent_unix_s", "pose_m"):
            header.pop(key, None)
        inter = Intermediate(header, arrays)
        try:
            validate_intermediate(inter)
        except PipelineError as exc:
            raise WireError(exc.reason, str(exc)) from None
        if not is_vehicle_id(header["vehicle_id"]):
            raise WireError("bad_header", "vehicle_id must be a vehicle id")
        return cls(seq, inter, sent, pose)


RESULT_STATUSES = ("applied", "dropped", "rejected")
# What the edge times per frame: reading the upload (decompression, checks, the typed stage input), each stage a
# worker (or the map owner) runs, and combination (plausibility, matching or y = 4's verification, the map update).
EDGE_TIMES = ("decode", *PLANE_STAGES, "combine")
MAX_EDGE_MS = 3.6e6  # one stage's time (an hour): anything longer is not a measurement


def _edge_ms(h: dict, key: str = "edge_ms") -> dict[str, float] | None:
    value = h.get(key)
    if value is None:
        return None
    if not isinstance(value, dict) or len(value) > len(EDGE_TIMES):
        raise WireError("bad_header", f"{key!r} must be a map of at most {len(EDGE_TIMES)} stage times")
    if any(name not in EDGE_TIMES for name in value):
        raise WireError("bad_header", f"{key!r}: stage names are {EDGE_TIMES}")
    return {name: _float(value, name, lo=0.0, hi=MAX_EDGE_MS) for name in EDGE_TIMES if name in value}


@dataclass(frozen=True)
class Result:
    """edge -> vehicle: a frame's fate. ``rejected``: the upload was malformed (``reason`` says how).

    ``edge_ms``: the edge's compute time for the frame per stage (``EDGE_TIMES``; only those it ran; None when it
    ran none: a frame refused or dropped before its stages). ``queue_ms``: the rest of its time at the edge, from its
    arrival to this answer (the queue, a worker's backlog, the wait for the vehicle's earlier frames)."""

    TYPE: ClassVar[int] = RESULT
    frame_id: str
    seq: int
    status: str
    reason: str | None = None
    version: int | None = None  # the edge's map version after it (applied: includes the frame)
    epoch: str | None = None
    edge_ms: dict[str, float] | None = None
    queue_ms: float | None = None

    def to_wire(self):
        header = asdict(self)
        if self.edge_ms is not None:
            header["edge_ms"] = {str(k): float(v) for k, v in self.edge_ms.items()}
        if self.queue_ms is not None:
            header["queue_ms"] = float(self.queue_ms)
        return header, {}

    @classmethod
    def from_wire(cls, h: dict, arrays: dict) -> "Result":
        _no_arrays(arrays)
        status = h.get("status")
        if status not in RESULT_STATUSES:
            raise WireError("bad_header", f"status must be one of {RESULT_STATUSES}")
        return cls(_str(h, "frame_id", max_chars=MAX_FRAME_ID_CHARS), _int(h, "seq"), status,
                   _str(h, "reason", optional=True, max_chars=MAX_REASON_CHARS), _int(h, "version", optional=True),
                   _str(h, "epoch", optional=True), _edge_ms(h),
                   _float(h, "queue_ms", optional=True, lo=0.0, hi=MAX_EDGE_MS))


@dataclass(frozen=True)
class Heartbeat:
    """Both ways on the upload connection. A vehicle's carries its id and seq; the edge's answer echoes the seq
    with its epoch and map version."""

    TYPE: ClassVar[int] = HEARTBEAT
    seq: int | None = None
    vehicle_id: str | None = None
    epoch: str | None = None
    version: int | None = None

    def to_wire(self):
        return {k: v for k, v in asdict(self).items() if v is not None}, {}

    @classmethod
    def from_wire(cls, h: dict, arrays: dict) -> "Heartbeat":
        _no_arrays(arrays)
        vehicle_id = _vehicle_id(h) if h.get("vehicle_id") is not None else None
        return cls(_int(h, "seq", optional=True), vehicle_id, _str(h, "epoch", optional=True),
                   _int(h, "version", optional=True))


def _report_to_header(report: VehicleReport) -> dict:
    out = asdict(report)
    out["position_m"] = None if report.position_m is None else [float(v) for v in report.position_m]
    return out


def _report_from_header(h: dict) -> VehicleReport:
    hw, ch = _map(h, "hardware"), _map(h, "channel")
    for sub, allowed in ((hw, Hardware), (ch, ChannelQuality), (h, VehicleReport)):
        unknown = set(sub) - {f.name for f in fields(allowed)}
        if unknown:
            raise WireError("bad_header", f"unknown report field(s) {sorted(map(str, unknown))[:4]}")
    position = h.get("position_m")
    if position is not None:
        if not isinstance(position, list) or len(position) != 2:
            raise WireError("bad_header", "'position_m' must be [x, y]")
        position = (_float({"x": position[0]}, "x", lo=-1e7, hi=1e7), _float({"y": position[1]}, "y", lo=-1e7,
                                                                                hi=1e7))
    y_last = _int(h, "y_last", optional=True)
    if y_last is not None and y_last not in PARTITIONS:
        raise WireError("bad_header", f"'y_last' must be one of {PARTITIONS}")
    return VehicleReport(
        vehicle_id=_vehicle_id(h), coverage_radius_m=_float(h, "coverage_radius_m", lo=0.0, hi=10_000.0),
        position_m=position, heading_rad=_float(h, "heading_rad", optional=True, lo=-10.0, hi=10.0),
        t_s=_float(h, "t_s", optional=True, lo=-1e12, hi=1e12),
        hardware=Hardware(_str(hw, "cpu_model", optional=True), _int(hw, "cpu_cores", optional=True, lo=1, hi=4096),
                          _float(hw, "cpu_max_mhz", optional=True, lo=0.0, hi=1e5),
                          _str(hw, "gpu_model", optional=True), _float(hw, "gpu_max_mhz", optional=True, lo=0.0,
                                                                       hi=1e5)),
        channel=ChannelQuality(_float(ch, "rssi_dbm", optional=True, lo=-200.0, hi=50.0),
                               _float(ch, "tx_power_dbm", optional=True, lo=-100.0, hi=100.0),
                               _float(ch, "link_rate_mbps", optional=True, lo=0.0, hi=1e6)),
        frames=_int(h, "frames", hi=1 << 62), frames_in_flight=_int(h, "frames_in_flight", hi=1 << 20),
        latency_ms_last=_float(h, "latency_ms_last", optional=True, lo=0.0, hi=1e9), y_last=y_last)


@dataclass(frozen=True)
class ControlRequest:
    """vehicle -> edge: the vehicle's state; answered by a ``ControlResponse`` with the same ``seq``."""

    TYPE: ClassVar[int] = CONTROL_REQUEST
    seq: int
    report: VehicleReport

    @property
    def vehicle_id(self) -> str:
        return self.report.vehicle_id

    def to_wire(self):
        return {"seq": int(self.seq), "report": _report_to_header(self.report)}, {}

    @classmethod
    def from_wire(cls, h: dict, arrays: dict) -> "ControlRequest":
        _no_arrays(arrays)
        return cls(_int(h, "seq"), _report_from_header(_map(h, "report")))


MAX_FLEET_RECORDS = 900  # connected vehicles in one control response (64-character ids: within the header's cap)
_FLEET_ARRAYS = {"fleet_pos_m": (2,), "fleet_radius_m": (), "fleet_t_s": ()}


@dataclass(frozen=True)
class ControlResponse:
    """edge -> vehicle: the policy's decision for it, and the fleet: the connected vehicles' last reported
    positions, radii and times (what D-HEAD schedules over; ``ControlPlane.fleet``)."""

    TYPE: ClassVar[int] = CONTROL_RESPONSE
    seq: int
    decision: Decision
    epoch: str | None = None
    fleet: tuple[FleetRecord, ...] = ()

    def to_wire(self):
        header = {"seq": int(self.seq), "x": self.decision.x, "y": self.decision.y, "epoch": self.epoch}
        if not self.fleet:
            return header, {}
        header["fleet_ids"] = [r.vehicle_id for r in self.fleet]
        n = len(self.fleet)
        return header, {"fleet_pos_m": np.array([r.position_m for r in self.fleet], np.float64).reshape(n, 2),
                        "fleet_radius_m": np.array([r.radius_m for r in self.fleet], np.float64),
                        "fleet_t_s": np.array([r.t_s for r in self.fleet], np.float64)}

    @classmethod
    def from_wire(cls, h: dict, arrays: dict) -> "ControlResponse":
        x, y = _int(h, "x", hi=1), _int(h, "y", hi=max(PARTITIONS))
        return cls(_int(h, "seq"), Decision(x, y), _str(h, "epoch", optional=True), _fleet_from_wire(h, arrays))


def _fleet_from_wire(h: dict, arrays: dict) -> tuple[FleetRecord, ...]:
    ids = h.get("fleet_ids")
    if ids is None:
        _no_arrays(arrays)
        return ()
    if not isinstance(ids, list) or len(ids) > MAX_FLEET_RECORDS or not all(is_vehicle_id(v) for v in ids) \
            or len(set(ids)) != len(ids):
        raise WireError("bad_header", f"fleet_ids must list at most {MAX_FLEET_RECORDS} distinct vehicle ids")
    if set(arrays) != set(_FLEET_ARRAYS):
        raise WireError("unexpected_array" if set(arrays) - set(_FLEET_ARRAYS) else "bad_shape",
                        f"a fleet is the arrays {sorted(_FLEET_ARRAYS)}, got {sorted(arrays)[:4]}")
    n = len(ids)
    for name, width in _FLEET_ARRAYS.items():
        a = arrays[name]
        if a.dtype.name != "float64" or a.shape != (n, *width):
            raise WireError("bad_shape", f"{name} must be float64 {(n, *width)}")
        if not np.all(np.isfinite(a)):
            raise WireError("bad_value", f"{name} not finite")
    pos, radius, t_s = arrays["fleet_pos_m"], arrays["fleet_radius_m"], arrays["fleet_t_s"]
    if n and (np.abs(pos).max() > 1e7 or radius.min() <= 0.0 or radius.max() > 10_000.0 or np.abs(t_s).max() > 1e12):
        raise WireError("bad_value", "fleet: positions within 1e7 m, radii in (0, 10000] m, times within 1e12 s")
    return tuple(FleetRecord(v, (float(p[0]), float(p[1])), float(r), float(t))
                 for v, p, r, t in zip(ids, pos.tolist(), radius.tolist(), t_s.tolist()))


# -------------------------------------------------------------------------------- object states (deltas)


def _states_to_arrays(states, latent_dim: int, features: dict[int, list] | None = None):
    n = len(states)
    arrays = {
        "ids": np.array([s.id for s in states], np.int64),
        "cls": np.array([s.cls for s in states], np.int32),
        "pos": np.array([s.position_m for s in states], np.float64).reshape(n, 3),
        "vel": np.array([s.velocity_mps for s in states], np.float64).reshape(n, 3),
        "conf": np.array([s.confidence for s in states], np.float32),
        "seen": np.array([(s.first_seen_s, s.last_seen_s) for s in states], np.float64).reshape(n, 2),
        "obs": np.array([s.observations for s in states], np.int32),
    }
    # A delta carries each state's newly stored feature; a snapshot every stored one, oldest first.
    pairs = [(i, s.new_feature) for i, s in enumerate(states) if s.new_feature is not None] if features is None \
        else [(i, f) for i, s in enumerate(states) for f in features.get(s.id, ())]
    latent = [(i, np.asarray(f, np.float32)) for i, f in pairs if np.asarray(f).dtype != np.uint8]
    orb = [(i, np.asarray(f, np.uint8).reshape(-1, 32)) for i, f in pairs if np.asarray(f).dtype == np.uint8]
    if latent_dim:
        arrays["feat_rows"] = np.array([i for i, _ in latent], np.int32)
        arrays["feat"] = np.array([f for _, f in latent], np.float32).reshape(len(latent), latent_dim)
    if orb:
        arrays["orb_rows"] = np.array([i for i, _ in orb], np.int32)
        arrays["orb"], arrays["orb_counts"] = pack_ragged([f for _, f in orb], 1, np.uint8)
    # Each object's vehicles as indices into one table of names: the header holds each name once, so its size
    # depends on how many vehicles there are, not on how many objects.
    names = sorted({v for s in states for v in s.vehicles})
    index = {v: i for i, v in enumerate(names)}
    arrays["veh"] = np.array([index[v] for s in states for v in s.vehicles], np.int32)
    arrays["veh_counts"] = np.array([len(s.vehicles) for s in states], np.int32).reshape(n, 1)
    return arrays, names


_STATE_ARRAYS = {"ids": ("int64", 1), "cls": ("int32", 1), "pos": ("float64", 3), "vel": ("float64", 3),
                 "conf": ("float32", 1), "seen": ("float64", 2), "obs": ("int32", 1)}
_FEATURE_ARRAYS = ("feat_rows", "feat", "orb_rows", "orb", "orb_counts")
MAX_VEHICLE_NAMES = 900  # distinct vehicles in one message's table (64 characters each: within the header's cap)


def _arrays_to_states(header: dict, a: dict[str, np.ndarray], allowed_extra: tuple[str, ...] = ()):
    unexpected = set(a) - set(_STATE_ARRAYS) - set(_FEATURE_ARRAYS) - {"veh", "veh_counts"} - set(allowed_extra)
    if unexpected:
        raise WireError("unexpected_array", f"{sorted(unexpected)[:4]}")
    n = a["ids"].shape[0] if "ids" in a and a["ids"].ndim == 1 else -1
    if n > MAX_OBJECTS_PER_MESSAGE:
        raise WireError("oversized", f"{n} objects in one message")
    for name, (dtype, width) in _STATE_ARRAYS.items():
        shape = (n,) if width == 1 else (n, width)
        if name not in a or a[name].dtype.name != dtype or a[name].shape != shape:
            raise WireError("bad_shape", f"{name} must be {dtype} {shape}")
    names = header.get("vehicle_names")
    if not isinstance(names, list) or len(names) > MAX_VEHICLE_NAMES or not all(is_vehicle_id(x) for x in names) \
            or len(set(names)) != len(names):
        raise WireError("bad_header", f"vehicle_names must list at most {MAX_VEHICLE_NAMES} distinct vehicle ids")
    veh, veh_counts = a.get("veh"), a.get("veh_counts")
    if veh is None or veh_counts is None or veh.dtype.name != "int32" or veh_counts.dtype.name != "int32" \
            or veh_counts.shape != (n, 1) or (len(veh) and (veh.min() < 0 or veh.max() >= len(names))):
        raise WireError("bad_shape", "veh (indices into vehicle_names) and veh_counts (N, 1) must pair up")
    try:
        per_object = unpack_ragged(veh, veh_counts)
    except ValueError as exc:
        raise WireError("bad_shape", f"veh: {exc}") from None
    vehicles = [tuple(names[i] for i in part.tolist()) for part in per_object]
    for name in ("pos", "vel", "seen", "conf"):
        if not np.all(np.isfinite(a[name])):
            raise WireError("bad_value", f"{name} not finite")
    if n and a["obs"].min() < 1:
        raise WireError("bad_value", "obs (observations per object) must be at least 1")
    if n and a["cls"].min() < 0:
        raise WireError("bad_value", "class ids must be non-negative")
    if len(np.unique(a["ids"])) != n:
        raise WireError("bad_value", "object ids must be unique within a message")
    rows, feats = a.get("feat_rows"), a.get("feat")
    if (rows is None) != (feats is None) or (rows is not None and (
            rows.ndim != 1 or feats.ndim != 2 or len(rows) != len(feats) or (len(rows) and (
                rows.min() < 0 or rows.max() >= n)) or rows.dtype.name != "int32" or feats.dtype.name != "float32")):
        raise WireError("bad_shape", "feat_rows and feat must pair up")
    states = [ObjectState(int(a["ids"][i]), int(a["cls"][i]), tuple(float(x) for x in a["pos"][i]),
                          tuple(float(x) for x in a["vel"][i]), float(a["conf"][i]), float(a["seen"][i, 0]),
                          float(a["seen"][i, 1]), vehicles[i], int(a["obs"][i])) for i in range(n)]
    pairs = [(int(r), f.copy()) for r, f in zip(rows, feats)] if rows is not None else []
    orb_rows, counts, orb = a.get("orb_rows"), a.get("orb_counts"), a.get("orb")
    if orb_rows is not None or counts is not None or orb is not None:
        if orb_rows is None or counts is None or orb is None or orb_rows.dtype.name != "int32" \
                or counts.dtype.name != "int32" or orb.dtype.name != "uint8" or orb_rows.ndim != 1 \
                or counts.shape != (len(orb_rows), 1) or (len(orb_rows) and (
                    counts.min() < 1 or orb_rows.min() < 0 or orb_rows.max() >= n)):
            raise WireError("bad_shape", "orb_rows, orb_counts and orb must pair up")
        try:
            parts = unpack_ragged(orb, counts, (32,))
        except ValueError as exc:
            raise WireError("bad_shape", f"orb: {exc}") from None
        pairs.extend((int(r), f.copy()) for r, f in zip(orb_rows, parts))
    return states, pairs


def _epoch_and_version(h: dict) -> tuple[int, float, str | None]:
    t_s = h.get("t_s")
    if t_s != -math.inf:  # the time of a map that has seen no frame yet
        t_s = _float(h, "t_s")
    return _int(h, "version"), float(t_s), _str(h, "epoch", optional=True)


@dataclass(frozen=True)
class DeltaMessage:
    """edge -> every vehicle: what one applied frame changed in the map (``epoch``: a restarted edge has a new one)."""

    TYPE: ClassVar[int] = DELTA
    delta: Delta
    latent_dim: int = 0  # the map's latent size (encoding only)
    epoch: str | None = None

    def to_wire(self):
        arrays, vehicles = _states_to_arrays(self.delta.changed, self.latent_dim)
        arrays["removed"] = np.array(self.delta.removed, np.int64)
        d = self.delta
        return {"epoch": self.epoch, "version": d.version, "t_s": d.t_s, "frames": list(d.frames),
                "vehicle_names": vehicles}, arrays

    @classmethod
    def from_wire(cls, h: dict, arrays: dict) -> "DeltaMessage":
        version, t_s, epoch = _epoch_and_version(h)
        frames = h.get("frames")
        if not isinstance(frames, list) or not all(isinstance(f, str) and len(f) <= MAX_FRAME_ID_CHARS
                                                    for f in frames):
            raise WireError("bad_header", "frames must be a list of frame ids")
        removed = arrays.get("removed")
        if removed is None or removed.dtype.name != "int64" or removed.ndim != 1:
            raise WireError("bad_shape", "removed must be int64 (R,)")
        states, pairs = _arrays_to_states(h, arrays, allowed_extra=("removed",))
        for r, f in pairs:
            states[r] = replace(states[r], new_feature=f)
        delta = Delta(version, t_s, tuple(frames), tuple(states), tuple(int(x) for x in removed))
        latent = arrays.get("feat")
        return cls(delta, int(latent.shape[1]) if latent is not None else 0, epoch)


@dataclass(frozen=True)
class SnapshotRequest:
    """vehicle -> edge (snapshots socket): send me the whole map."""

    TYPE: ClassVar[int] = SNAPSHOT_REQUEST
    vehicle_id: str
    seq: int | None = None

    def to_wire(self):
        return {"vehicle_id": self.vehicle_id, "seq": self.seq}, {}

    @classmethod
    def from_wire(cls, h: dict, arrays: dict) -> "SnapshotRequest":
        _no_arrays(arrays)
        return cls(_vehicle_id(h), _int(h, "seq", optional=True))


@dataclass(frozen=True)
class SnapshotMessage:
    """edge -> one vehicle: one chunk (``chunk`` of ``chunks``, from 0) of the whole map at ``snapshot.version``,
    with every stored feature of the chunk's objects. A snapshot of any size goes as several bounded messages
    (``snapshot_chunks``); the vehicle loads it once it holds every chunk of one version (``merge_chunks``)."""

    TYPE: ClassVar[int] = SNAPSHOT
    snapshot: Snapshot
    latent_dim: int = 0
    epoch: str | None = None
    seq: int | None = None  # the request's
    chunk: int = 0
    chunks: int = 1

    def to_wire(self):
        s = self.snapshot
        arrays, vehicles = _states_to_arrays(s.objects, self.latent_dim, s.features)
        return {"epoch": self.epoch, "seq": self.seq, "version": s.version, "t_s": s.t_s, "vehicle_names": vehicles,
                "chunk": int(self.chunk), "chunks": int(self.chunks)}, arrays

    @classmethod
    def from_wire(cls, h: dict, arrays: dict) -> "SnapshotMessage":
        version, t_s, epoch = _epoch_and_version(h)
        chunks = _int(h, "chunks", lo=1, hi=MAX_SNAPSHOT_CHUNKS)
        chunk = _int(h, "chunk", hi=chunks - 1)
        states, pairs = _arrays_to_states(h, arrays)
        features: dict[int, list[np.ndarray]] = {}
        for r, f in pairs:
            features.setdefault(states[r].id, []).append(f)
        latent = arrays.get("feat")
        return cls(Snapshot(version, t_s, tuple(states), features), int(latent.shape[1]) if latent is not None else 0,
                   epoch, _int(h, "seq", optional=True), chunk, chunks)


MAX_SNAPSHOT_CHUNKS = 10_000


def snapshot_chunks(snapshot: Snapshot, latent_dim: int, epoch: str | None, seq: int | None,
                    max_objects: int) -> list[SnapshotMessage]:
    """The snapshot as messages of at most ``max_objects`` objects each (at least one message, also when empty)."""
    objects = snapshot.objects
    count = max(1, -(-len(objects) // max_objects))
    out = []
    for k in range(count):
        part = objects[k * max_objects:(k + 1) * max_objects]
        features = {s.id: snapshot.features[s.id] for s in part if s.id in snapshot.features}
        out.append(SnapshotMessage(Snapshot(snapshot.version, snapshot.t_s, part, features), latent_dim, epoch, seq,
                                   k, count))
    return out


def merge_chunks(chunks: list[SnapshotMessage]) -> Snapshot:
    """One snapshot from every chunk of it (in any order); ``ValueError`` if they are not one whole snapshot."""
    if not chunks:
        raise ValueError("no chunks")
    first = chunks[0]
    key = (first.epoch, first.snapshot.version, first.chunks)
    if any((c.epoch, c.snapshot.version, c.chunks) != key for c in chunks) \
            or sorted(c.chunk for c in chunks) != list(range(first.chunks)):
        raise ValueError("chunks of different snapshots, or some missing")
    ordered = sorted(chunks, key=lambda c: c.chunk)
    features: dict[int, list[np.ndarray]] = {}
    for c in ordered:
        features.update(c.snapshot.features)
    return Snapshot(first.snapshot.version, first.snapshot.t_s, tuple(s for c in ordered for s in c.snapshot.objects),
                    features)


MESSAGES = {cls.TYPE: cls for cls in (Upload, Result, ControlRequest, ControlResponse, Heartbeat, DeltaMessage,
                                      SnapshotRequest, SnapshotMessage)}
TYPE_NAMES = {UPLOAD: "upload", RESULT: "result", CONTROL_REQUEST: "control_request",
              CONTROL_RESPONSE: "control_response", HEARTBEAT: "heartbeat", DELTA: "delta",
              SNAPSHOT_REQUEST: "snapshot_request", SNAPSHOT: "snapshot"}


# ------------------------------------------------------------------------------ the edge's worker protocol


def _observations_to_wire(obs: FrameObservations) -> tuple[dict, dict[str, np.ndarray]]:
    """``FrameObservations`` exactly (dtypes kept, so the map is the same whether a frame went through a worker)."""
    header = {"frame_id": obs.frame_id, "vehicle_id": obs.vehicle_id, "t_s": float(obs.t_s), "features": None}
    arrays = {"class_ids": np.asarray(obs.class_ids), "positions_m": np.asarray(obs.positions_m),
              "confidences": np.asarray(obs.confidences)}
    if isinstance(obs.features, np.ndarray):
        header["features"] = "latent"
        arrays["features"] = obs.features
    elif obs.features is not None:  # ORB: one (k, 32) uint8 array per detection
        header["features"] = "orb"
        arrays["orb"], arrays["orb_counts"] = pack_ragged([np.asarray(d, np.uint8).reshape(-1, 32)
                                                            for d in obs.features], 1, np.uint8)
    return header, arrays


def _observations_from_wire(header: dict, arrays: dict[str, np.ndarray]) -> FrameObservations:
    frame_id, vehicle_id, t_s = _str(header, "frame_id", max_chars=MAX_FRAME_ID_CHARS), _vehicle_id(header), \
        _float(header, "t_s")
    try:
        class_ids, positions, confidences = arrays["class_ids"], arrays["positions_m"], arrays["confidences"]
    except KeyError as exc:
        raise WireError("bad_shape", f"observations lack {exc}") from None
    n = class_ids.shape[0] if class_ids.ndim == 1 else -1
    if positions.shape != (n, 3) or confidences.shape != (n,):
        raise WireError("bad_shape", "observations' arrays disagree in length")
    kind = header.get("features")
    features: object = None
    if kind == "latent":
        features = arrays.get("features")
        if features is None or features.ndim != 2 or features.shape[0] != n:
            raise WireError("bad_shape", "latent features must be (N, D)")
    elif kind == "orb":
        counts, flat = arrays.get("orb_counts"), arrays.get("orb")
        if counts is None or flat is None or counts.shape != (n, 1):
            raise WireError("bad_shape", "ORB descriptors need (N, 1) counts")
        try:
            features = unpack_ragged(flat, counts, (32,))
        except ValueError as exc:
            raise WireError("bad_shape", f"orb: {exc}") from None
    elif kind is not None:
        raise WireError("bad_header", f"unknown feature kind {kind!r:.20}")
    return FrameObservations(frame_id, vehicle_id, t_s, class_ids, positions, confidences, features)


@dataclass(frozen=True)
class WorkerJob:
    """owner -> worker: run the edge stages on one frame (``seq``: its arrival number) unless it waited too long.

    ``upload`` is the frame's ``Upload`` message as it arrived, still compressed: the owner checked it on receipt
    and let go of what it decompressed to, so a queue of small uploads holds their wire size only; the worker
    decodes it again (``upload_record``)."""

    TYPE: ClassVar[int] = WORKER_JOB
    seq: int
    received_s: float  # monotonic: when the vehicle sent the frame, on the edge's clock (owner and workers share it)
    deadline_s: float
    upload: tuple[bytes, ...]

    def to_frames(self) -> list[bytes]:
        job = {"seq": int(self.seq), "received_s": float(self.received_s), "deadline_s": float(self.deadline_s),
               "parts": len(self.upload)}
        return [*encode_arrays(job, {}), *self.upload]

    @classmethod
    def from_frames(cls, frames: list[bytes], limits: Limits) -> "WorkerJob":
        try:
            job, _ = decode_arrays(frames[:1], limits)
        except CodecError as exc:
            raise WireError(exc.reason, str(exc)) from None
        parts = _int(job, "parts", lo=3, hi=limits.max_arrays + 3)
        if parts != len(frames) - 1:
            raise WireError("truncated", f"job announces {parts} upload frames, {len(frames) - 1} came")
        return cls(_int(job, "seq"), _float(job, "received_s"), _float(job, "deadline_s", lo=0.0), tuple(frames[1:]))

    def upload_record(self, limits: Limits = DEFAULT_LIMITS) -> Upload:
        return decode(list(self.upload), limits, expect=(Upload,))

    @property
    def intermediate(self) -> Intermediate:
        return self.upload_record().intermediate


@dataclass(frozen=True)
class WorkerReady:
    """worker -> owner, once its data plane is built."""

    TYPE: ClassVar[int] = WORKER_READY
    pid: int
    feature_kind: str
    latent_dim: int

    def to_wire(self):
        return asdict(self), {}

    @classmethod
    def from_wire(cls, h: dict, arrays: dict) -> "WorkerReady":
        return cls(_int(h, "pid"), _str(h, "feature_kind"), _int(h, "latent_dim"))


MAX_COUNTERS = 64  # entries in a WorkerResult's counters


def _counters(h: dict) -> dict[str, int] | None:
    value = h.get("counters")
    if value is None:
        return None
    if not isinstance(value, dict) or len(value) > MAX_COUNTERS:
        raise WireError("bad_header", f"'counters' must be a map of at most {MAX_COUNTERS} entries")
    for key in value:
        if not isinstance(key, str) or not 0 < len(key) <= MAX_REASON_CHARS:
            raise WireError("bad_header", f"counter names must be strings of 1..{MAX_REASON_CHARS} characters")
        _int(value, key)
    return dict(value) or None


@dataclass(frozen=True)
class WorkerResult:
    """worker -> owner: ``reason`` None: processed into ``obs``; else why the frame is dropped. ``counters``: what
    the worker's counters gained since its previous result (``section.name`` -> increment). ``edge_ms``: the time
    per stage (``EDGE_TIMES`` but combination, the owner's), ``stage_ms`` their sum."""

    TYPE: ClassVar[int] = WORKER_RESULT
    seq: int
    reason: str | None
    stage_ms: float = 0.0
    obs: FrameObservations | None = None
    proposals: list | None = None
    proposals_version: int | None = None
    counters: dict[str, int] | None = None
    edge_ms: dict[str, float] | None = None

    def to_wire(self):
        header: dict = {"seq": int(self.seq), "reason": self.reason, "stage_ms": float(self.stage_ms)}
        if self.counters:
            header["counters"] = {str(k): int(v) for k, v in self.counters.items()}
        if self.edge_ms is not None:
            header["edge_ms"] = {str(k): float(v) for k, v in self.edge_ms.items()}
        arrays: dict[str, np.ndarray] = {}
        if self.obs is not None:
            header["obs"], arrays = _observations_to_wire(self.obs)
            header["proposals"] = None if self.proposals is None else [None if p is None else int(p)
                                                                       for p in self.proposals]
            header["proposals_version"] = self.proposals_version
        return header, arrays

    @classmethod
    def from_wire(cls, h: dict, arrays: dict) -> "WorkerResult":
        seq, reason = _int(h, "seq"), _str(h, "reason", optional=True, max_chars=MAX_REASON_CHARS)
        stage_ms, counters, edge_ms = _float(h, "stage_ms", lo=0.0), _counters(h), _edge_ms(h)
        if reason is not None:
            return cls(seq, reason, stage_ms, counters=counters, edge_ms=edge_ms)
        proposals = h.get("proposals")
        if proposals is not None and not (isinstance(proposals, list)
                                          and all(p is None or type(p) is int for p in proposals)):
            raise WireError("bad_header", "proposals must be a list of ids")
        return cls(seq, None, stage_ms, _observations_from_wire(_map(h, "obs"), arrays), proposals,
                   _int(h, "proposals_version", optional=True), counters, edge_ms)


WORKER_MESSAGES = {cls.TYPE: cls for cls in (WorkerJob, WorkerReady, WorkerResult)}


# ------------------------------------------------------------------------------------ encode and decode


def encode(record, compress: bool = True) -> list[bytes]:
    """The frames of one record (``[protocol, type, header, buffers...]``)."""
    protocol = WORKER_PROTOCOL if type(record) in WORKER_MESSAGES.values() else PROTOCOL
    if hasattr(record, "to_frames"):  # a record that carries another message's frames as they are
        return [protocol, bytes([record.TYPE]), *record.to_frames()]
    header, arrays = record.to_wire()
    return [protocol, bytes([record.TYPE]), *encode_arrays(header, arrays, compress=compress)]


# The bulk of an upload: images, depth, crops. The edge checks their dtypes, shapes and sizes on receipt and
# leaves them compressed (``decode(defer=DEFERRED_ARRAYS)``); the worker that runs the stages decompresses them.
DEFERRED_ARRAYS = frozenset({"color", "depth_mm", "depth_patches", "crops"})


def _decode(frames: list, limits: Limits, protocol: bytes, types: dict, expect, defer=frozenset()):
    frames = [bytes(f) for f in frames]
    if len(frames) < 3:
        raise WireError("truncated", f"{len(frames)} frames")
    if frames[0] != protocol:
        raise WireError("bad_protocol", f"protocol frame {frames[0][:16]!r}")
    if len(frames[1]) != 1 or frames[1][0] not in types:
        raise WireError("bad_type", f"message type {frames[1][:4]!r}")
    cls = types[frames[1][0]]
    if expect is not None and cls not in expect:
        raise WireError("unexpected_type", f"{cls.__name__} is not expected here")
    if hasattr(cls, "from_frames"):
        return cls.from_frames(frames[2:], limits)
    try:
        header, arrays = decode_arrays(frames[2:], limits, defer)
    except CodecError as exc:
        raise WireError(exc.reason, str(exc)) from None
    try:
        return cls.from_wire(header, arrays)
    except WireError as exc:
        exc.record, exc.header = cls, header
        raise
    except Exception as exc:  # noqa: BLE001 -- a check missed: still one counted rejection, never a crash
        error = WireError("malformed", f"{cls.__name__}: {type(exc).__name__}: {exc!s:.120}")
        error.record, error.header = cls, header
        raise error from None


def decode(frames: list, limits: Limits = DEFAULT_LIMITS, expect: tuple[type, ...] | None = None,
           defer: frozenset[str] = frozenset()):
    """One message from the network (without a ROUTER's identity frame), checked, as its record. ``expect``: the
    record types this socket takes (another is ``unexpected_type``); ``defer``: arrays left compressed (their
    values unread: ``codec.placeholder``). Only ``WireError`` is raised."""
    try:
        return _decode(frames, limits, PROTOCOL, MESSAGES, expect, defer)
    except WireError:
        raise
    except Exception as exc:  # noqa: BLE001 -- e.g. a frame that is not bytes-like
        raise WireError("malformed", f"{type(exc).__name__}: {exc!s:.120}") from None


def peek_upload(frames: list) -> tuple[str, int, int] | None:
    """An upload's (frame_id, seq, y) from its header alone, nothing decompressed or checked beyond those three
    (None when they are not there): enough to answer an upload the edge will not take (``rate_limited``)."""
    try:
        if len(frames) < 3 or bytes(frames[0]) != PROTOCOL or bytes(frames[1]) != bytes([UPLOAD]) \
                or len(frames[2]) > DEFAULT_LIMITS.max_header_bytes:
            return None
        h = msgpack.unpackb(bytes(frames[2]), raw=False, max_bin_len=0, max_ext_len=0)
    except Exception:  # noqa: BLE001 -- garbage: the full decode names what is wrong
        return None
    if not isinstance(h, dict):
        return None
    frame_id, seq, y = h.get("frame_id"), h.get("seq"), h.get("y")
    if not (isinstance(frame_id, str) and 0 < len(frame_id) <= MAX_FRAME_ID_CHARS and type(seq) is int and seq >= 0
            and y in PARTITIONS and type(y) is int):
        return None
    return frame_id, seq, y


def decode_worker(frames: list, limits: Limits, expect: tuple[type, ...] | None = None):
    """One internal owner <-> worker message."""
    try:
        return _decode(frames, limits, WORKER_PROTOCOL, WORKER_MESSAGES, expect)
    except WireError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise WireError("malformed", f"{type(exc).__name__}: {exc!s:.120}") from None
