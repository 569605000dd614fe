"""The LiveMap wire protocol over ZeroMQ (DESIGN.md, "Wire").

Every message is ``[PROTOCOL, type, header, buffer...]``: a protocol/version frame, a one-byte message
type, a msgpack header and raw (LZ4) array buffers (``livemap.codec``). Sockets:

* vehicle DEALER -> edge ROUTER (``upload`` endpoint): ``UPLOAD`` (an intermediate), ``CONTROL_REQUEST``,
  ``HEARTBEAT``; the edge answers on the same connection with ``RESULT`` (a frame's fate: applied or
  dropped with a reason), ``CONTROL_RESPONSE`` and ``HEARTBEAT``.
* edge PUB -> vehicle SUB (``deltas`` endpoint): ``DELTA``.
* vehicle DEALER -> edge ROUTER (``snapshots`` endpoint): ``SNAPSHOT_REQUEST`` -> ``SNAPSHOT``.

Input from the network is untrusted: ``decode`` checks the protocol, the type, the header's fields and the
arrays' dtypes and shapes, and raises ``WireError`` with a short ``reason`` (the counter key). Nothing is
unpickled; sizes are capped before anything is decompressed.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from livemap.codec import DEFAULT_LIMITS, CodecError, Limits, decode_arrays, encode_arrays
from livemap.map import Delta, ObjectState, Snapshot
from livemap.pipeline import Intermediate, PipelineError, validate_intermediate

PROTOCOL = b"LMAP/2"  # 2: object states carry their observation count
MAX_MESSAGE_BYTES = 32 * 1024 * 1024  # also set as ZMQ_MAXMSGSIZE on receiving sockets

UPLOAD, RESULT, CONTROL_REQUEST, CONTROL_RESPONSE, HEARTBEAT, DELTA, SNAPSHOT_REQUEST, SNAPSHOT = range(1, 9)
TYPE_NAMES = {UPLOAD: "upload", RESULT: "result", CONTROL_REQUEST: "control_request",
              CONTROL_RESPONSE: "control_response", HEARTBEAT: "heartbeat", DELTA: "delta",
              SNAPSHOT_REQUEST: "snapshot_request", SNAPSHOT: "snapshot"}


class WireError(ValueError):
    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass
class Message:
    type: int
    header: dict
    arrays: dict[str, np.ndarray]


def encode(msg_type: int, header: dict, arrays: dict[str, np.ndarray] | None = None,
           compress: bool = True) -> list[bytes]:
    return [PROTOCOL, bytes([msg_type]), *encode_arrays(header, arrays or {}, compress=compress)]


def decode(frames: list, limits: Limits = DEFAULT_LIMITS) -> Message:
    """Check and decode one message (without a ROUTER's identity frame)."""
    frames = [bytes(f) for f in frames]
    if len(frames) < 3:
        raise WireError("truncated", f"{len(frames)} frames")
    if frames[0] != PROTOCOL:
        raise WireError("bad_protocol", f"protocol frame {frames[0][:16]!r}")
    if len(frames[1]) != 1 or frames[1][0] not in TYPE_NAMES:
        raise WireError("bad_type", f"message type {frames[1][:4]!r}")
    try:
        header, arrays = decode_arrays(frames[2:], limits)
    except CodecError as exc:
        raise WireError(exc.reason, str(exc)) from None
    return Message(frames[1][0], header, arrays)


def _require(header: dict, key: str, kind, reason: str = "bad_header"):
    value = header.get(key)
    if not isinstance(value, kind) or isinstance(value, bool) and kind is not bool:
        raise WireError(reason, f"header field {key!r} missing or not {kind}")
    return value


# ---------------------------------------------------------------------------------------- uploads


def encode_upload(inter: Intermediate, seq: int) -> list[bytes]:
    return encode(UPLOAD, {**inter.header, "seq": int(seq)}, inter.arrays)


def decode_upload(msg: Message) -> tuple[Intermediate, int]:
    header = dict(msg.header)
    seq = _require(header, "seq", int)
    header.pop("seq")
    inter = Intermediate(header, msg.arrays)
    try:
        validate_intermediate(inter)
    except PipelineError as exc:
        raise WireError(exc.reason, str(exc)) from None
    return inter, seq


# ---------------------------------------------------------------------------------------- deltas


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
        arrays["orb_counts"] = np.array([len(f) for _, f in orb], np.int32)
        arrays["orb"] = np.concatenate([f for _, f in orb]).reshape(-1, 32)
    return arrays, [list(s.vehicles) for s in states]


def _arrays_to_states(header: dict, a: dict[str, np.ndarray]):
    n = a["ids"].shape[0] if "ids" in a else -1
    expected = {"ids": ("int64", (n,)), "cls": ("int32", (n,)), "pos": ("float64", (n, 3)),
                "vel": ("float64", (n, 3)), "conf": ("float32", (n,)), "seen": ("float64", (n, 2)),
                "obs": ("int32", (n,))}
    for name, (dtype, shape) in expected.items():
        if name not in a or a[name].dtype.name != dtype or a[name].shape != shape:
            raise WireError("bad_shape", f"{name} must be {dtype} {shape}")
    vehicles = header.get("vehicles")
    if not isinstance(vehicles, list) or len(vehicles) != n or \
            not all(isinstance(v, list) and all(isinstance(x, str) for x in v) for v in vehicles):
        raise WireError("bad_header", "vehicles must list each object's contributing vehicles")
    for name in ("pos", "vel", "seen", "conf"):
        if not np.all(np.isfinite(a[name])):
            raise WireError("bad_value", f"{name} not finite")
    if n and a["obs"].min() < 1:
        raise WireError("bad_value", "obs (observations per object) must be at least 1")
    rows = a.get("feat_rows")
    feats = a.get("feat")
    if (rows is None) != (feats is None) or (rows is not None and (
            rows.ndim != 1 or feats.ndim != 2 or len(rows) != len(feats) or (len(rows) and (
                rows.min() < 0 or rows.max() >= n)) or rows.dtype.name != "int32" or feats.dtype.name != "float32")):
        raise WireError("bad_shape", "feat_rows and feat must pair up")
    states = [ObjectState(int(a["ids"][i]), int(a["cls"][i]), tuple(float(x) for x in a["pos"][i]),
                          tuple(float(x) for x in a["vel"][i]), float(a["conf"][i]), float(a["seen"][i, 0]),
                          float(a["seen"][i, 1]), tuple(vehicles[i]), int(a["obs"][i])) for i in range(n)]
    pairs = [(int(r), f.copy()) for r, f in zip(rows, feats)] if rows is not None else []
    orb_rows, counts, orb = a.get("orb_rows"), a.get("orb_counts"), a.get("orb")
    if orb_rows is not None or counts is not None or orb is not None:
        if orb_rows is None or counts is None or orb is None or orb_rows.dtype.name != "int32" \
                or counts.dtype.name != "int32" or orb.dtype.name != "uint8" or orb.ndim != 2 or orb.shape[1] != 32 \
                or orb_rows.shape != counts.shape or orb_rows.ndim != 1 or (len(counts) and (
                    counts.min() < 1 or orb_rows.min() < 0 or orb_rows.max() >= n)) \
                or int(counts.sum()) != orb.shape[0]:
            raise WireError("bad_shape", "orb_rows, orb_counts and orb must pair up")
        offset = 0
        for r, c in zip(orb_rows, counts):
            pairs.append((int(r), orb[offset:offset + int(c)].copy()))
            offset += int(c)
    return states, pairs


def encode_delta(delta: Delta, latent_dim: int, extra: dict | None = None) -> list[bytes]:
    """``extra`` header fields ride along (the edge's ``epoch``: a restarted edge starts a new one)."""
    arrays, vehicles = _states_to_arrays(delta.changed, latent_dim)
    arrays["removed"] = np.array(delta.removed, np.int64)
    header = {**(extra or {}), "version": delta.version, "t_s": delta.t_s, "frames": list(delta.frames),
              "vehicles": vehicles}
    return encode(DELTA, header, arrays)


def decode_delta(msg: Message) -> Delta:
    h = msg.header
    version = _require(h, "version", int)
    t_s = _require(h, "t_s", (int, float))
    frames = h.get("frames")
    if not isinstance(frames, list) or not all(isinstance(f, str) for f in frames):
        raise WireError("bad_header", "frames must be a list of frame ids")
    removed = msg.arrays.get("removed")
    if removed is None or removed.dtype.name != "int64" or removed.ndim != 1:
        raise WireError("bad_shape", "removed must be int64 (R,)")
    states, pairs = _arrays_to_states(h, msg.arrays)
    for r, f in pairs:
        s = states[r]
        states[r] = replace(s, new_feature=f)
    return Delta(version, float(t_s), tuple(frames), tuple(states), tuple(int(x) for x in removed))


def encode_snapshot(snapshot: Snapshot, latent_dim: int, extra: dict | None = None) -> list[bytes]:
    arrays, vehicles = _states_to_arrays(snapshot.objects, latent_dim, snapshot.features)
    header = {**(extra or {}), "version": snapshot.version, "t_s": snapshot.t_s, "vehicles": vehicles}
    return encode(SNAPSHOT, header, arrays)


def decode_snapshot(msg: Message) -> Snapshot:
    h = msg.header
    version = _require(h, "version", int)
    t_s = _require(h, "t_s", (int, float))
    states, pairs = _arrays_to_states(h, msg.arrays)
    features: dict[int, list[np.ndarray]] = {}
    for r, f in pairs:
        features.setdefault(states[r].id, []).append(f)
    return Snapshot(version, float(t_s), tuple(states), features)
