import lz4.block
import msgpack
import numpy as np
import pytest

from livemap.codec import CodecError, Limits, decode_arrays, encode_arrays


def sample_arrays():
    rng = np.random.default_rng(0)
    return {"depth": rng.integers(0, 65535, (48, 64), dtype=np.uint16),
            "color": rng.integers(0, 256, (48, 64, 3), dtype=np.uint8),
            "pose": rng.normal(size=(4, 4)), "ids": np.arange(5, dtype=np.int64),
            "conf": rng.random(5).astype(np.float32), "flags": np.array([True, False]),
            "empty": np.zeros((0, 4), np.float32), "half": np.ones(3, np.float16), "i32": np.arange(3, dtype=np.int32)}


@pytest.mark.parametrize("compress", [True, False])
def test_round_trip_is_exact(compress):
    arrays = sample_arrays()
    header, back = decode_arrays(encode_arrays({"y": 3, "frame_id": "v:1"}, arrays, compress=compress))
    assert header == {"y": 3, "frame_id": "v:1"}
    for name, a in arrays.items():
        assert back[name].dtype == a.dtype and back[name].shape == a.shape and np.array_equal(back[name], a)


def test_shuffled_depth_compresses_better():
    rng = np.random.default_rng(1)
    smooth = np.linspace(500, 30000, 741 * 540).reshape(540, 741)
    depth = (smooth + rng.normal(0, 40, smooth.shape)).astype(np.uint16)  # noisy, like a RealSense
    shuffled = len(encode_arrays({}, {"d": depth})[1])
    plain = len(lz4.block.compress(depth.tobytes(), store_size=False))
    assert shuffled < 0.85 * plain


def frames_with(header=None, buffers=None, specs=None):
    good = encode_arrays({"y": 1}, {"a": np.arange(10, dtype=np.int32)})
    head = msgpack.unpackb(good[0])
    if specs is not None:
        head["arrays"] = specs
    if header is not None:
        head.update(header)
    return [msgpack.packb(head), *(good[1:] if buffers is None else buffers)]


@pytest.mark.parametrize("frames, reason", [
    ([], "empty"),
    ([b"\xc1garbage"], "bad_header"),
    ([msgpack.packb([1, 2, 3])], "bad_header"),
    (frames_with(buffers=[]), "truncated"),
    (frames_with(specs=[["a", "object", [10], "raw"]], buffers=[b"x" * 80]), "bad_dtype"),
    (frames_with(specs=[["a", "int32", [10, -1], "raw"]], buffers=[b""]), "bad_shape"),
    (frames_with(specs=[["a", "int32", [1 << 24, 1 << 24], "lz4"]], buffers=[b"x"]), "oversized"),
    (frames_with(specs=[["a", "int32", [10], "lz4"]], buffers=[b"\xff" * 20]), "bad_lz4"),
    (frames_with(specs=[["a", "int32", [10], "raw"]], buffers=[b"x" * 39]), "bad_size"),
    (frames_with(specs=[["a", "int32", [10], "zip"]]), "bad_header"),
    (frames_with(specs=[["a", "int32", [10], "lz4s"]]), "bad_header"),
    ([b"x" * 100_000], "oversized"),
])
def test_malformed_messages_are_rejected_with_a_reason(frames, reason):
    with pytest.raises(CodecError) as err:
        decode_arrays(frames)
    assert err.value.reason == reason


def test_decompression_bomb_is_bounded():
    bomb = lz4.block.compress(b"\0" * (8 << 20), store_size=False)
    frames = [msgpack.packb({"arrays": [["a", "uint8", [16], "lz4"]]}), bomb]
    with pytest.raises(CodecError) as err:
        decode_arrays(frames)
    assert err.value.reason == "bad_lz4"
    with pytest.raises(CodecError, match="oversized"):
        decode_arrays(encode_arrays({}, {"a": np.zeros(1000, np.uint8)}), Limits(max_array_bytes=100))


def test_random_bytes_never_crash():
    rng = np.random.default_rng(2)
    for _ in range(300):
        frames = [rng.bytes(int(rng.integers(0, 64))) for _ in range(int(rng.integers(1, 4)))]
        try:
            decode_arrays(frames)
        except CodecError:
            pass
