"""Arrays on the wire: a small msgpack header plus raw LZ4 buffers (docs/design.md, "Wire").

``encode_arrays(header, arrays)`` returns ZeroMQ-ready frames: ``[header, buffer, buffer, ...]``; the header
lists each array's name, dtype, shape and codec. 16-bit arrays are byte-shuffled before LZ4 (the high and
low bytes of noisy depth compress very differently; interleaved they barely compress at all).

``decode_arrays(frames, limits)`` trusts nothing: it checks the header's types, the dtypes against a
whitelist, shapes and sizes against limits before decompressing (LZ4 is told the exact output size, so a
decompression bomb cannot grow past it), and raises ``CodecError`` with the reason. Nothing is unpickled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import lz4.block
import msgpack
import numpy as np

MAX_DIM = 1 << 24  # no axis longer than this, whatever the byte limits allow
ALLOWED_DTYPES = frozenset({"uint8", "int32", "int64", "uint16", "float16", "float32", "float64", "bool"})
CODEC_RAW, CODEC_LZ4, CODEC_LZ4_SHUFFLE = "raw", "lz4", "lz4s"


class CodecError(ValueError):
    """A malformed or oversized message; ``reason`` is a short counter key."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass(frozen=True)
class Limits:
    max_header_bytes: int = 64 * 1024
    max_arrays: int = 32
    max_array_bytes: int = 16 * 1024 * 1024
    max_total_bytes: int = 48 * 1024 * 1024
    max_ndim: int = 4


DEFAULT_LIMITS = Limits()


def _shuffle(raw: bytes, itemsize: int) -> bytes:
    return np.frombuffer(raw, np.uint8).reshape(-1, itemsize).T.tobytes()


def _unshuffle(raw: bytes, itemsize: int) -> bytes:
    return np.frombuffer(raw, np.uint8).reshape(itemsize, -1).T.tobytes()


def encode_arrays(header: dict, arrays: dict[str, np.ndarray], compress: bool = True) -> list[bytes]:
    """``header`` must be msgpack-able (no key ``arrays``); arrays keep their dtype and shape exactly."""
    if "arrays" in header:
        raise ValueError("the header key 'arrays' is reserved")
    specs, buffers = [], []
    for name, array in arrays.items():
        a = np.ascontiguousarray(array)
        if a.dtype.name not in ALLOWED_DTYPES:
            raise ValueError(f"array {name!r} has dtype {a.dtype}, not one the wire allows")
        raw = a.tobytes()
        codec = CODEC_RAW
        if compress and a.nbytes:
            if a.dtype.itemsize == 2:
                packed, packed_codec = lz4.block.compress(_shuffle(raw, 2), store_size=False), CODEC_LZ4_SHUFFLE
            else:
                packed, packed_codec = lz4.block.compress(raw, store_size=False), CODEC_LZ4
            if len(packed) < len(raw):  # random bits (ORB descriptors) do not compress: send them as they are
                raw, codec = packed, packed_codec
        specs.append([name, a.dtype.name, list(a.shape), codec])
        buffers.append(raw)
    return [msgpack.packb({**header, "arrays": specs}, use_bin_type=True), *buffers]


def placeholder(dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    """An array of ``dtype`` and ``shape`` that holds no memory (every element is one zero): what a deferred array
    looks like to checks of shapes and sizes."""
    return np.lib.stride_tricks.as_strided(np.zeros(1, dtype), shape=shape, strides=(0,) * len(shape), writeable=False)


def decode_arrays(frames: list[bytes], limits: Limits = DEFAULT_LIMITS,
                  defer: frozenset[str] = frozenset()) -> tuple[dict, dict[str, np.ndarray]]:
    """``defer``: compressed arrays of these names are checked (dtype, shape, sizes) but not decompressed; each is
    a ``placeholder`` (whoever needs the values decodes the frames again)."""
    if not frames:
        raise CodecError("empty", "no frames")
    head = frames[0]
    if len(head) > limits.max_header_bytes:
        raise CodecError("oversized", f"header of {len(head)} bytes")
    try:
        header = msgpack.unpackb(head, raw=False, strict_map_key=True, max_bin_len=0, max_ext_len=0)
    except Exception as exc:  # msgpack raises several unrelated types for garbage
        raise CodecError("bad_header", f"not msgpack ({type(exc).__name__})") from None
    if not isinstance(header, dict):
        raise CodecError("bad_header", "header is not a map")
    specs = header.pop("arrays", None)
    if not isinstance(specs, list) or len(specs) > limits.max_arrays:
        raise CodecError("bad_header", "missing or too many array specs")
    if len(specs) != len(frames) - 1:
        raise CodecError("truncated", f"{len(specs)} arrays announced, {len(frames) - 1} buffers received")
    arrays: dict[str, np.ndarray] = {}
    total = 0
    for spec, buf in zip(specs, frames[1:]):
        if not (isinstance(spec, list) and len(spec) == 4 and isinstance(spec[0], str) and isinstance(spec[1], str)
                and isinstance(spec[2], list) and spec[3] in (CODEC_RAW, CODEC_LZ4, CODEC_LZ4_SHUFFLE)):
            raise CodecError("bad_header", f"bad array spec {spec!r:.80}")
        name, dtype_name, shape, codec = spec
        if dtype_name not in ALLOWED_DTYPES:
            raise CodecError("bad_dtype", f"array {name!r} has dtype {dtype_name!r}")
        if name in arrays:
            raise CodecError("bad_header", f"array {name!r} twice")
        # Python integers, and a bool is not a dimension: numpy's int64 product of [2**24, 2**24, 2**16] wraps
        # to 0 and would pass every size check below, then fail in reshape.
        if len(shape) > limits.max_ndim or not all(type(d) is int and 0 <= d <= MAX_DIM for d in shape):
            raise CodecError("bad_shape", f"array {name!r} has shape {shape!r:.80}")
        dtype = np.dtype(dtype_name)
        nbytes = math.prod(shape) * dtype.itemsize
        total += nbytes
        if nbytes > limits.max_array_bytes or total > limits.max_total_bytes:
            raise CodecError("oversized", f"array {name!r} of {nbytes} bytes (total {total})")
        if codec == CODEC_LZ4_SHUFFLE and dtype.itemsize != 2:
            raise CodecError("bad_header", f"array {name!r}: shuffle needs a 16-bit dtype")
        if name in defer and codec != CODEC_RAW:
            if nbytes == 0 or not len(buf):
                raise CodecError("bad_lz4", f"array {name!r}: compressed but empty")
            arrays[name] = placeholder(dtype, tuple(shape))
            continue
        buf = bytes(buf)
        if codec == CODEC_RAW:
            raw = buf
        else:
            if nbytes == 0:
                raise CodecError("bad_lz4", f"array {name!r}: compressed but empty")
            try:
                raw = lz4.block.decompress(buf, uncompressed_size=nbytes)
            except Exception as exc:  # lz4 raises LZ4BlockError, ValueError
                raise CodecError("bad_lz4", f"array {name!r}: {exc}") from None
            if codec == CODEC_LZ4_SHUFFLE:
                raw = _unshuffle(raw, 2)
        if len(raw) != nbytes:
            raise CodecError("bad_size", f"array {name!r}: {len(raw)} bytes for shape {shape} {dtype_name}")
        arrays[name] = np.frombuffer(raw, dtype).reshape(shape)
    return header, arrays


# ------------------------------------------------------------------------------------------ ragged arrays


def pack_ragged(parts: list[np.ndarray], lead_ndim: int, dtype) -> tuple[np.ndarray, np.ndarray]:
    """Arrays of different leading shapes as one flat buffer and an ``(N, lead_ndim)`` int32 shape table.

    The one packer for every list of unequal arrays on the wire (crops, ORB descriptors, depth patches, a
    snapshot's features): part ``i`` has shape ``shapes[i] + tail`` where ``tail`` is the same for all parts and
    given back to ``unpack_ragged``."""
    shapes = np.array([p.shape[:lead_ndim] for p in parts], np.int32).reshape(len(parts), lead_ndim)
    flat = np.concatenate([np.asarray(p, dtype).ravel() for p in parts]) if parts else np.zeros(0, dtype)
    return flat.astype(dtype, copy=False), shapes


def ragged_sizes(shapes: np.ndarray, tail: tuple[int, ...] = ()) -> list[int]:
    """Elements of each part, in Python integers (a shape table from the network must not wrap int64)."""
    per_tail = math.prod(tail)
    return [math.prod(int(d) for d in row) * per_tail for row in shapes.tolist()]


def unpack_ragged(flat: np.ndarray, shapes: np.ndarray, tail: tuple[int, ...] = ()) -> list[np.ndarray]:
    """The parts ``pack_ragged`` packed; ``ValueError`` when ``shapes`` is not an (N, k) table of non-negative
    sizes adding up to ``flat``'s length (callers turn it into their own rejection)."""
    if shapes.ndim != 2 or flat.ndim != 1 or (shapes.size and shapes.min() < 0):
        raise ValueError(f"a ragged table must be (N, k) non-negative with a flat buffer, got {shapes.shape} "
                         f"and {flat.shape}")
    sizes = ragged_sizes(shapes, tail)
    if sum(sizes) != flat.size:
        raise ValueError(f"ragged parts add up to {sum(sizes)} elements, the buffer has {flat.size}")
    parts, offset = [], 0
    for row, size in zip(shapes.tolist(), sizes):
        parts.append(flat[offset:offset + size].reshape(*row, *tail))
        offset += size
    return parts
