import lz4.block
import msgpack
import numpy as np
import pytest

from livemap.codec import CodecError, Limits, decode_arrays, encode_arrays, pack_ragged, ragged_sizes, unpack_ragged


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
    with pytest.raises(lz4.block.LZ4BlockError) as lz4_error:
        lz4.block.decompress(bomb, uncompressed_size=16)
    assert str(err.value) == f"bad_lz4: array 'a': {lz4_error.value}"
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


# ------------------------------------------------------------------ every check, at its boundary (issue 25)


def spec_frames(specs, buffers, header=None):
    return [msgpack.packb({**(header or {}), "arrays": specs}), *buffers]


def reason_of(frames, limits=Limits()):
    with pytest.raises(CodecError) as err:
        decode_arrays(frames, limits)
    return err.value.reason


def test_each_array_gets_the_codec_that_makes_it_smaller():
    zeros16, zeros32 = np.zeros(100, np.uint16), np.zeros(100, np.int32)
    noise = np.random.default_rng(3).integers(0, 256, 100, dtype=np.uint8)  # does not compress
    arrays = {"z16": zeros16, "z32": zeros32, "noise": noise, "none": np.zeros((0, 3), np.uint16)}
    frames = encode_arrays({"k": 1}, arrays)
    assert msgpack.unpackb(frames[0]) == {"k": 1, "arrays": [["z16", "uint16", [100], "lz4s"],
                                                             ["z32", "int32", [100], "lz4"],
                                                             ["noise", "uint8", [100], "raw"],
                                                             ["none", "uint16", [0, 3], "raw"]]}
    assert frames[1] == lz4.block.compress(bytes(200), store_size=False)
    assert frames[2] == lz4.block.compress(bytes(400), store_size=False)
    assert frames[3] == noise.tobytes() and frames[4] == b""
    plain = encode_arrays({}, arrays, compress=False)
    assert [spec[3] for spec in msgpack.unpackb(plain[0])["arrays"]] == ["raw"] * 4
    assert plain[1:] == [a.tobytes() for a in arrays.values()]


def test_16_bit_arrays_travel_high_and_low_bytes_apart():
    depth = np.array([0x0102, 0x0304, 0x0506], np.uint16).repeat(50)  # repeats: it compresses
    frames = encode_arrays({}, {"d": depth})
    shuffled = lz4.block.decompress(frames[1], uncompressed_size=300)
    assert shuffled == bytes([2] * 50 + [4] * 50 + [6] * 50 + [1] * 50 + [3] * 50 + [5] * 50)  # little-endian
    _, back = decode_arrays(frames)
    assert back["d"].tolist() == depth.tolist()


def test_the_encoder_refuses_what_the_decoder_would():
    with pytest.raises(ValueError, match="^the header key 'arrays' is reserved$"):
        encode_arrays({"arrays": 1}, {})
    with pytest.raises(ValueError, match="^array 'c' has dtype complex128, not one the wire allows$"):
        encode_arrays({}, {"c": np.zeros(2, complex)})
    # a header value that is bytes travels as msgpack bin, which the decoder refuses in a header
    assert reason_of(encode_arrays({"k": b"ab"}, {})) == "bad_header"


@pytest.mark.parametrize("header", [
    b"\x82\xa6arrays\x90\x01\xa1x",  # {"arrays": [], 1: "x"}: a map key that is not a string
    b"\x82\xa6arrays\x90\xa1k\xc4\x01a",  # {"arrays": [], "k": bin of one byte}
    b"\x82\xa6arrays\x90\xa1k\xd4\x01\x00",  # {"arrays": [], "k": ext of one byte}
    msgpack.packb({"arrays": "a"}),
    msgpack.packb({"other": 1}),
])
def test_a_header_outside_plain_maps_is_bad(header):
    assert reason_of([header]) == "bad_header"


@pytest.mark.parametrize("frames, message", [
    ([], "empty: no frames"),
    ([b"\xc1"], "bad_header: not msgpack (FormatError)"),
    ([msgpack.packb({"arrays": []}) + b"\x00"], "bad_header: not msgpack (ExtraData)"),
    ([msgpack.packb([1])], "bad_header: header is not a map"),
    ([msgpack.packb({"arrays": [["a", "int8", [1], "raw"]]}), b"\0"], "bad_dtype: array 'a' has dtype 'int8'"),
])
def test_a_rejection_says_what_is_wrong(frames, message):
    with pytest.raises(CodecError) as err:
        decode_arrays(frames)
    assert str(err.value) == message


def test_an_array_that_lz4_does_not_shrink_is_sent_raw():
    # found by search: LZ4 makes these 13 bytes exactly 13 bytes long, which gains nothing
    same = np.frombuffer(bytes(5) + np.random.default_rng(0).integers(0, 256, 8, dtype=np.uint8).tobytes(), np.uint8)
    assert len(lz4.block.compress(same.tobytes(), store_size=False)) == 13
    frames = encode_arrays({}, {"a": same})
    assert msgpack.unpackb(frames[0])["arrays"] == [["a", "uint8", [13], "raw"]] and frames[1] == same.tobytes()


def test_the_header_size_limit_is_inclusive():
    frames = encode_arrays({"pad": "x" * 100}, {})
    assert decode_arrays(frames, Limits(max_header_bytes=len(frames[0])))[0] == {"pad": "x" * 100}
    with pytest.raises(CodecError, match=f"^oversized: header of {len(frames[0])} bytes$"):
        decode_arrays(frames, Limits(max_header_bytes=len(frames[0]) - 1))


def test_the_array_count_limit_is_inclusive():
    frames = encode_arrays({}, {"a": np.zeros(1, np.uint8), "b": np.zeros(1, np.uint8)})
    assert sorted(decode_arrays(frames, Limits(max_arrays=2))[1]) == ["a", "b"]
    with pytest.raises(CodecError, match="^bad_header: missing or too many array specs$"):
        decode_arrays(frames, Limits(max_arrays=1))


def test_buffers_and_specs_must_pair_up():
    frames = encode_arrays({}, {"a": np.zeros(1, np.uint8)})
    with pytest.raises(CodecError, match="^truncated: 1 arrays announced, 2 buffers received$"):
        decode_arrays([*frames, b""])
    with pytest.raises(CodecError, match="^truncated: 1 arrays announced, 0 buffers received$"):
        decode_arrays(frames[:1])


@pytest.mark.parametrize("spec", [
    "a", ["a", "uint8", [1]], ["a", "uint8", [1], "raw", 0], [1, "uint8", [1], "raw"], ["a", 8, [1], "raw"],
    ["a", "uint8", 1, "raw"], ["a", "uint8", [1], None],
])
def test_a_malformed_array_spec_is_bad(spec):
    with pytest.raises(CodecError) as err:
        decode_arrays(spec_frames([spec], [b"\0"]))
    assert err.value.reason == "bad_header" and str(err.value).startswith("bad_header: bad array spec ")


def test_an_array_named_twice_is_bad():
    with pytest.raises(CodecError, match="^bad_header: array 'a' twice$"):
        decode_arrays(spec_frames([["a", "uint8", [1], "raw"], ["a", "uint8", [1], "raw"]], [b"\0", b"\0"]))


def test_dimensions_are_checked_as_python_integers_up_to_the_limits():
    one = [b"\0"]
    assert decode_arrays(spec_frames([["a", "uint8", [1, 1, 1, 1], "raw"]], one))[1]["a"].shape == (1, 1, 1, 1)
    assert reason_of(spec_frames([["a", "uint8", [1, 1, 1, 1, 1], "raw"]], one)) == "bad_shape"  # max_ndim 4
    assert decode_arrays(spec_frames([["a", "uint8", [1, 1], "raw"]], one), Limits(max_ndim=2))[1]["a"].shape \
        == (1, 1)
    assert reason_of(spec_frames([["a", "uint8", [1, 1, 1], "raw"]], one), Limits(max_ndim=2)) == "bad_shape"
    for dim in (True, 1.0, -1, (1 << 24) + 1):
        with pytest.raises(CodecError, match=r"^bad_shape: array 'a' has shape \["):
            decode_arrays(spec_frames([["a", "uint8", [dim], "raw"]], one))
    # the longest axis allowed passes the shape check (the buffer is then too short, not the shape bad)
    assert reason_of(spec_frames([["a", "uint8", [1 << 24], "raw"]], one)) == "bad_size"
    assert decode_arrays(spec_frames([["a", "uint8", [0], "raw"]], [b""]))[1]["a"].shape == (0,)


def test_the_array_and_total_byte_limits_are_inclusive():
    arrays = {"a": np.zeros(10, np.int32), "b": np.zeros(5, np.float64)}  # 40 and 40 bytes
    frames = encode_arrays({}, arrays)
    assert sorted(decode_arrays(frames, Limits(max_array_bytes=40, max_total_bytes=80))[1]) == ["a", "b"]
    with pytest.raises(CodecError, match=r"^oversized: array 'a' of 40 bytes \(total 40\)$"):
        decode_arrays(frames, Limits(max_array_bytes=39))
    with pytest.raises(CodecError, match=r"^oversized: array 'b' of 40 bytes \(total 80\)$"):
        decode_arrays(frames, Limits(max_total_bytes=79))
    # the sizes are announced ones: checked before anything is decompressed
    assert reason_of(spec_frames([["a", "float64", [(1 << 21) + 1], "lz4"]], [b"\0"])) == "oversized"  # 16 MiB + 8
    assert reason_of(spec_frames([["a", "float64", [1 << 21], "lz4"]], [b"\0"])) == "bad_size"  # 16 MiB: allowed


def test_compressed_buffers_are_checked():
    with pytest.raises(CodecError, match="^bad_lz4: array 'a': compressed but empty$"):
        decode_arrays(spec_frames([["a", "uint8", [0], "lz4"]], [b""]))
    with pytest.raises(CodecError, match="^bad_header: array 'a': shuffle needs a 16-bit dtype$"):
        decode_arrays(spec_frames([["a", "uint8", [2], "lz4s"]], [b"\0\0"]))
    ok = lz4.block.compress(bytes(8), store_size=False)
    assert decode_arrays(spec_frames([["a", "float16", [4], "lz4s"]], [ok]))[1]["a"].tolist() == [0.0] * 4
    # LZ4 stops at the end of its data: 8 bytes inside, 9 announced
    with pytest.raises(CodecError, match=r"^bad_size: array 'a': 8 bytes for shape \[9\] uint8$"):
        decode_arrays(spec_frames([["a", "uint8", [9], "lz4"]], [ok]))
    with pytest.raises(CodecError, match=r"^bad_size: array 'a': 3 bytes for shape \[2\] uint16$"):
        decode_arrays(spec_frames([["a", "uint16", [2], "raw"]], [b"abc"]))


# ------------------------------------------------------------------------------------------ ragged arrays


def test_ragged_parts_pack_into_one_buffer_and_a_shape_table():
    parts = [np.arange(6).reshape(2, 3), np.arange(3).reshape(1, 3) + 10, np.zeros((0, 3))]
    flat, shapes = pack_ragged(parts, 1, np.uint8)
    assert flat.dtype == np.uint8 and flat.tolist() == [0, 1, 2, 3, 4, 5, 10, 11, 12]
    assert shapes.dtype == np.int32 and shapes.tolist() == [[2], [1], [0]]
    assert ragged_sizes(shapes, (3,)) == [6, 3, 0]
    back = unpack_ragged(flat, shapes, (3,))
    assert [p.shape for p in back] == [(2, 3), (1, 3), (0, 3)]
    assert [p.tolist() for p in back] == [[[0, 1, 2], [3, 4, 5]], [[10, 11, 12]], []]
    flat2, shapes2 = pack_ragged([np.ones((2, 2)), np.ones((1, 3))], 2, np.float32)
    assert flat2.dtype == np.float32 and flat2.tolist() == [1.0] * 7 and shapes2.tolist() == [[2, 2], [1, 3]]
    assert [p.shape for p in unpack_ragged(flat2, shapes2)] == [(2, 2), (1, 3)]
    three = unpack_ragged(np.arange(6, dtype=np.int32), np.array([[1], [2], [3]], np.int32))
    assert [p.tolist() for p in three] == [[0], [1, 2], [3, 4, 5]]
    # each part is converted on its own: an int64 beyond float64's precision next to a float part keeps its value
    big, _ = pack_ragged([np.array([2**53 + 1], np.int64), np.array([0.5])], 1, np.int64)
    assert big.dtype == np.int64 and big.tolist() == [2**53 + 1, 0]
    empty, no_shapes = pack_ragged([], 2, np.uint8)
    assert empty.dtype == np.uint8 and empty.shape == (0,) and no_shapes.shape == (0, 2)
    assert no_shapes.dtype == np.int32 and unpack_ragged(empty, no_shapes) == []


def test_ragged_sizes_do_not_wrap():
    assert ragged_sizes(np.array([[1 << 31 - 1, 1 << 31 - 1]], np.int64), (32,)) == [(1 << 30) ** 2 * 32]
    assert ragged_sizes(np.array([[2, 3], [0, 5]], np.int32)) == [6, 0]


@pytest.mark.parametrize("flat, shapes, message", [
    (np.zeros(4), np.array([4]), r"\(N, k\) non-negative with a flat buffer, got \(1,\) and \(4,\)"),
    (np.zeros((2, 2)), np.array([[4]]), r"got \(1, 1\) and \(2, 2\)"),
    (np.zeros(4), np.array([[5], [-1]]), r"got \(2, 1\) and \(4,\)"),
    (np.zeros(4), np.array([[3]]), r"^ragged parts add up to 3 elements, the buffer has 4$"),
    (np.zeros(4), np.array([[5]]), r"^ragged parts add up to 5 elements, the buffer has 4$"),
])
def test_a_ragged_table_that_does_not_fit_its_buffer_is_refused(flat, shapes, message):
    with pytest.raises(ValueError, match=message):
        unpack_ragged(flat, shapes)
