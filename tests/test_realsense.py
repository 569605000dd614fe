"""RealSense recording round trips and error paths; no camera needed (pyrealsense2's software device)."""

from __future__ import annotations

import dataclasses
import itertools
import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

rs = pytest.importorskip("pyrealsense2")

from livemap.geometry import Intrinsics, camera_pose  # noqa: E402
from livemap.realsense import (  # noqa: E402
    PoseNotFoundError,
    PoseTable,
    RealSenseError,
    RealSenseLiveSource,
    RealSenseRecordingSource,
    default_poses_path,
    record_frames_to_file,
)
from livemap.trace import Frame, TraceError, depth_m_to_mm, depth_mm_to_m  # noqa: E402


def synthetic_frames(width: int, height: int, n: int, seed: int = 0, hfov_deg: float = 70.0) -> list[Frame]:
    """Random colour, random uint16 depth with ~10% zeros, moving poses, 10 Hz."""
    rng = np.random.default_rng(seed)
    intr = Intrinsics.from_horizontal_fov(width, height, hfov_deg)
    frames = []
    for k in range(n):
        mm = rng.integers(0, 65536, (height, width), dtype=np.uint16)
        mm[rng.random((height, width)) < 0.1] = 0
        color = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
        pose = camera_pose((1.0 + k, 2.0 - 0.5 * k, 1.5), 0.3 * k, 0.01 * k)
        frames.append(Frame("synthetic", k, 12.5 + 0.1 * k, color, depth_mm_to_m(mm), intr, pose))
    return frames


def float32_intrinsics(intr: Intrinsics) -> Intrinsics:
    """What survives a RealSense file: the intrinsics are stored as float32."""
    f32 = lambda x: float(np.float32(x))  # noqa: E731
    return Intrinsics(f32(intr.fx), f32(intr.fy), f32(intr.cx), f32(intr.cy), intr.width, intr.height)


def assert_same_frames(expected: list[Frame], got: list[Frame], vehicle_id: str = "rs0") -> None:
    assert len(got) == len(expected)
    for k, (a, b) in enumerate(zip(expected, got)):
        assert (b.vehicle_id, b.index, b.objects) == (vehicle_id, k, ())
        assert b.color.dtype == np.uint8 and b.color.shape == a.color.shape
        assert np.array_equal(b.color, a.color)
        assert b.depth_m.dtype == np.float32 and b.depth_m.shape == a.depth_m.shape
        assert np.array_equal(depth_m_to_mm(b.depth_m), depth_m_to_mm(a.depth_m))
        assert np.array_equal((b.depth_m == 0), (a.depth_m == 0))
        assert b.intrinsics == float32_intrinsics(a.intrinsics)
        assert b.t_s == pytest.approx(a.t_s, abs=1e-9)
        assert np.array_equal(b.cam_to_world, a.cam_to_world)


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> tuple[Path, list[Frame]]:
    path = tmp_path_factory.mktemp("rs") / "small.db3"
    frames = synthetic_frames(64, 48, 5)
    assert record_frames_to_file(path, frames) == 5
    return path, frames


# ---------------------------------------------------------------------------------------------- round trips


def test_small_recording_plays_back_bit_identical(small):
    path, frames = small
    assert default_poses_path(path).is_file()
    source = RealSenseRecordingSource(path, default_poses_path(path))
    assert not source.aligned  # registered depth: passed through unaligned, losslessly
    assert source.intrinsics == float32_intrinsics(frames[0].intrinsics)
    assert source.depth_units_m == pytest.approx(0.001)
    assert_same_frames(frames, list(source))


def test_741x540_recording_plays_back_bit_identical(tmp_path):
    frames = synthetic_frames(741, 540, 3, seed=1)
    path = tmp_path / "wide.db3"
    record_frames_to_file(path, frames, poses_path=tmp_path / "wide_poses.jsonl")
    got = list(RealSenseRecordingSource(path, tmp_path / "wide_poses.jsonl", vehicle_id="car7"))
    assert_same_frames(frames, got, vehicle_id="car7")


def test_replays_from_the_start_and_stops_early_cleanly(small):
    path, frames = small
    source = RealSenseRecordingSource(path)
    it = iter(source)
    first_two = [next(it), next(it)]
    it.close()  # stops the sensors mid-playback
    assert [f.index for f in first_two] == [0, 1]
    assert len(list(itertools.islice(source, 3))) == 3
    assert_same_frames(frames, list(source))


def test_refs_convert_only_the_frames_loaded(small, monkeypatch):
    """A replay that skips frames converts only those it loads: time and pose come before the conversion."""
    import livemap.realsense as realsense

    path, frames = small
    converted = []
    convert = realsense.frameset_to_frame
    monkeypatch.setattr(realsense, "frameset_to_frame", lambda fs, vid, index, *a: converted.append(index) or
                        convert(fs, vid, index, *a))
    refs = list(RealSenseRecordingSource(path).refs())  # plays the file to its end, converting nothing
    assert converted == []
    assert [r.index for r in refs] == [0, 1, 2, 3, 4]
    assert [r.t_s for r in refs] == pytest.approx([f.t_s for f in frames], abs=1e-9)
    assert all(np.array_equal(r.cam_to_world, f.cam_to_world) for r, f in zip(refs, frames))
    # The daemon loads the last frame after the playback has ended (it looked for a next one): still whole.
    assert_same_frames(frames[-1:], [dataclasses.replace(refs[-1].load(), index=0)])
    converted.clear()
    source = RealSenseRecordingSource(path)
    loaded = [ref.load() for ref in source.refs() if ref.index % 2 == 0]  # each loaded before the next is taken
    assert converted == [0, 2, 4]
    assert_same_frames([frames[k] for k in (0, 2, 4)], [dataclasses.replace(f, index=k) for k, f in enumerate(loaded)])
    assert [f.index for f in loaded] == [0, 2, 4]


@pytest.mark.parametrize("how", ["it.close()", "pass  # left open until exit"])
def test_stopping_early_exits_cleanly(small, how):
    """An unfinished playback once aborted the interpreter at exit ("FATAL: exception not rethrown")."""
    code = (f"from livemap.realsense import RealSenseRecordingSource\n"
            f"it = iter(RealSenseRecordingSource({str(small[0])!r}))\nnext(it)\n{how}\nprint('ok')\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                          cwd=Path(__file__).resolve().parents[1])
    assert (done.returncode, done.stdout.strip()) == (0, "ok"), done.stderr


def test_align_true_reprojects_into_the_colour_image(small):
    path, frames = small
    source = RealSenseRecordingSource(path, align=True)
    assert source.aligned
    got = list(source)
    assert len(got) == len(frames)
    assert got[0].depth_m.shape == frames[0].depth_m.shape
    assert np.array_equal(got[0].color, frames[0].color)


# ---------------------------------------------------------------------------------------------- other layouts


def write_custom_recording(path: Path, color_fmt=None, color_size=(64, 48), depth_size=(32, 24),
                           translation_m=(0.015, 0.0, 0.0), n: int = 3) -> list[np.ndarray]:
    """A recording ``record_frames_to_file`` cannot make; returns the colour pixels as recorded."""
    device = rs.software_device()
    rng = np.random.default_rng(5)
    streams = []
    if depth_size is not None:
        streams.append((device.add_sensor("Depth"), rs.stream.depth, rs.format.z16, 2, depth_size, 0))
    if color_fmt is not None:
        bpp = 4 if color_fmt in (rs.format.rgba8, rs.format.bgra8) else 3
        streams.append((device.add_sensor("Color"), rs.stream.color, color_fmt, bpp, color_size, 1))
    profiles = []
    for sensor, kind, fmt, bpp, (w, h), uid in streams:
        intr = rs.intrinsics()
        intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = w, h, 0.8 * w, 0.8 * w, w / 2, h / 2
        intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = kind, 0, uid, w, h, 30, bpp, fmt
        vs.intrinsics = intr
        profiles.append(sensor.add_video_stream(vs).as_video_stream_profile())
        if kind == rs.stream.depth:
            sensor.add_read_only_option(rs.option.depth_units, 0.001)
    if len(profiles) == 2:
        ext = rs.extrinsics()
        ext.rotation, ext.translation = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], list(translation_m)
        profiles[0].register_extrinsics_to(profiles[1], ext)
    recorder = rs.recorder(str(path), device)
    for (sensor, *_), profile in zip(streams, profiles):
        sensor.open(profile)
        sensor.start(rs.frame_queue(1))
    colors = []
    for k in range(n):
        for (sensor, kind, _, bpp, (w, h), _), profile in zip(streams, profiles):
            if kind == rs.stream.depth:
                pixels = np.full((h, w), 5000 + 100 * k, np.uint16)  # a wall 5 m away
            else:
                pixels = rng.integers(0, 256, (h, w, bpp), dtype=np.uint8)
                colors.append(pixels)
            frame = rs.software_video_frame()
            frame.pixels, frame.bpp, frame.stride, frame.profile = pixels, bpp, w * bpp, profile
            frame.timestamp, frame.frame_number = 1000.0 + 100.0 * k, k
            frame.domain = rs.timestamp_domain.hardware_clock
            if kind == rs.stream.depth:
                frame.depth_units = 0.001
            sensor.on_video_frame(frame)
    for sensor, *_ in streams:
        sensor.stop()
        sensor.close()
    recorder.pause()
    del recorder
    poses = [{"t_s": 1.0 + 0.1 * k, "cam_to_world": np.eye(4).tolist()} for k in range(n)]
    default_poses_path(path).write_text("".join(json.dumps(p) + "\n" for p in poses))
    return colors


@pytest.mark.parametrize("fmt, to_rgb", [
    (rs.format.bgr8, lambda c: c[..., ::-1]),
    (rs.format.bgra8, lambda c: c[..., 2::-1]),
    (rs.format.rgba8, lambda c: c[..., :3]),
])
def test_unregistered_depth_is_aligned_and_colour_converted_to_rgb(tmp_path, fmt, to_rgb):
    path = tmp_path / "d435.db3"
    colors = write_custom_recording(path, color_fmt=fmt)
    source = RealSenseRecordingSource(path)
    assert source.aligned
    got = list(source)
    assert len(got) == len(colors)
    for k, (frame, raw) in enumerate(zip(got, colors)):
        assert np.array_equal(frame.color, to_rgb(raw))
        assert frame.depth_m.shape == (48, 64)
        valid = frame.depth_m[frame.depth_m > 0]
        assert valid.size > 0.5 * frame.depth_m.size
        assert np.allclose(valid, 5.0 + 0.1 * k, atol=1e-6)
    with pytest.raises(TraceError, match="align=True"):
        RealSenseRecordingSource(path, align=False)


def test_recording_without_depth_or_colour_names_the_missing_stream(tmp_path):
    write_custom_recording(tmp_path / "color_only.db3", color_fmt=rs.format.rgb8, depth_size=None)
    with pytest.raises(TraceError, match=r"color_only\.db3.*no depth stream"):
        RealSenseRecordingSource(tmp_path / "color_only.db3")
    write_custom_recording(tmp_path / "depth_only.db3", color_fmt=None)
    with pytest.raises(TraceError, match=r"depth_only\.db3.*no colour stream"):
        RealSenseRecordingSource(tmp_path / "depth_only.db3")


def test_pairs_each_colour_frame_with_the_nearest_depth_frame(small):
    source = RealSenseRecordingSource(small[0])

    def fake(kind, t_ms):
        profile = SimpleNamespace(stream_type=lambda: kind)
        return SimpleNamespace(get_timestamp=lambda: t_ms, get_profile=lambda: profile, name=f"{kind.name}{t_ms}")

    d, c = rs.stream.depth, rs.stream.color
    # depth at 60 Hz, colour at 30 Hz, either may come first; colour 99 ms is 32 ms from any depth frame
    arrivals = [fake(d, 1.0), fake(c, 0.0), fake(d, 17.0), fake(c, 33.0), fake(d, 34.0), fake(d, 50.0),
                fake(c, 66.0), fake(c, 99.0), fake(d, 67.0), fake(c, 400.0)]
    pairs = [(dep.name, col.name) for dep, col in source._pairs(arrivals)]
    assert source.max_pair_gap_s == pytest.approx(0.5 / 30)
    assert pairs == [("depth1.0", "color0.0"), ("depth34.0", "color33.0"), ("depth67.0", "color66.0")]
    source.max_pair_gap_s = 0.05
    pairs = [(dep.name, col.name) for dep, col in source._pairs(arrivals)]
    assert pairs[-1] == ("depth67.0", "color99.0") and len(pairs) == 4
    with pytest.raises(TraceError, match="no colour frame has a depth frame"):
        list(source._pairs([fake(c, 0.0), fake(d, 900.0)]))


# ---------------------------------------------------------------------------------------------- poses


def test_missing_pose_raises_or_skips(small, tmp_path):
    path, frames = small
    lines = default_poses_path(path).read_text().splitlines()
    sparse = tmp_path / "sparse.jsonl"
    sparse.write_text("\n".join(lines[::2]) + "\n")  # poses of frames 0, 2, 4
    with pytest.raises(PoseNotFoundError, match=r"sparse\.jsonl: no pose within 0\.01 s"):
        list(RealSenseRecordingSource(path, sparse, pose_tolerance_s=0.01))
    got = list(RealSenseRecordingSource(path, sparse, pose_tolerance_s=0.01, on_missing_pose="skip"))
    assert [f.t_s for f in got] == pytest.approx([frames[k].t_s for k in (0, 2, 4)])
    assert [f.index for f in got] == [0, 1, 2]
    nearest = list(RealSenseRecordingSource(path, sparse, pose_tolerance_s=0.1))  # frame 1 gets frame 0's pose
    assert np.array_equal(nearest[1].cam_to_world, frames[0].cam_to_world)


def test_pose_table_nearest():
    table = PoseTable([2.0, 0.0, 1.0], [np.eye(4) * 3, np.eye(4) * 1, np.eye(4) * 2])
    assert table.at(0.04)[0, 0] == 1 and table.at(1.04)[0, 0] == 2 and table.at(2.5, 0.6)[0, 0] == 3
    with pytest.raises(PoseNotFoundError):
        table.at(-0.2)


# ---------------------------------------------------------------------------------------------- errors


def test_missing_recording(tmp_path):
    with pytest.raises(TraceError, match=r"nowhere\.db3: missing"):
        RealSenseRecordingSource(tmp_path / "nowhere.db3")


@pytest.mark.parametrize("name", ["garbage.db3", "garbage.bag"])
def test_garbage_is_not_a_recording(tmp_path, name):
    path = tmp_path / name
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(TraceError, match=rf"{name}: not a RealSense recording"):
        RealSenseRecordingSource(path)


def test_db3_under_another_name_gets_a_hint(small, tmp_path):
    renamed = tmp_path / "renamed.bag"
    renamed.write_bytes(small[0].read_bytes())
    with pytest.raises(TraceError, match=r"renamed\.bag: not a RealSense recording.*name it \*\.db3"):
        RealSenseRecordingSource(renamed, default_poses_path(small[0]))


def test_missing_sidecar(small, tmp_path):
    with pytest.raises(TraceError, match=r"none\.jsonl: missing"):
        RealSenseRecordingSource(small[0], tmp_path / "none.jsonl")


@pytest.mark.parametrize("bad_line, message", [
    ('{"t_s": 0.3, "cam_to_world": [[1, 0, 0, 0]', "not valid JSON"),
    ('{"t_s": "soon", "cam_to_world": []}', "numeric t_s"),
    ('{"t_s": 0.3, "cam_to_world": [[1, 0], [0, 1]]}', "4x4"),
    ('{"t_s": 0.3}', "needs cam_to_world"),
    ('[0.3]', "expected a JSON object"),
])
def test_corrupt_sidecar_line_is_named(small, tmp_path, bad_line, message):
    lines = default_poses_path(small[0]).read_text().splitlines()
    lines.insert(2, "")  # blank lines are skipped but still counted
    lines.insert(3, bad_line)
    sidecar = tmp_path / "poses.jsonl"
    sidecar.write_text("\n".join(lines) + "\n")
    with pytest.raises(TraceError, match=rf"poses\.jsonl:4: .*{message}"):
        RealSenseRecordingSource(small[0], sidecar)


def test_empty_sidecar(small, tmp_path):
    (tmp_path / "empty.jsonl").write_text("\n")
    with pytest.raises(TraceError, match=r"empty\.jsonl: no poses"):
        RealSenseRecordingSource(small[0], tmp_path / "empty.jsonl")


def test_record_refuses_bad_requests(small, tmp_path):
    frames = small[1]
    with pytest.raises(ValueError, match=r"\.db3"):
        record_frames_to_file(tmp_path / "out.bag", frames)
    with pytest.raises(FileExistsError):
        record_frames_to_file(small[0], frames)
    with pytest.raises(ValueError, match="no frames"):
        record_frames_to_file(tmp_path / "none.db3", [])
    mixed = [frames[0], synthetic_frames(32, 24, 1)[0]]
    with pytest.raises(ValueError, match="intrinsics"):
        record_frames_to_file(tmp_path / "mixed.db3", mixed)
    assert not (tmp_path / "mixed.db3").exists()  # nothing half-written is left behind
    assert [p.name for p in tmp_path.iterdir()] == []


def test_live_source_without_a_camera():
    if len(rs.context().query_devices()):
        pytest.skip("a RealSense camera is connected")
    with pytest.raises(RealSenseError, match="no RealSense camera connected"):
        next(iter(RealSenseLiveSource(poses=np.eye(4), width=640, height=480, fps=30)))
    with pytest.raises(RealSenseError, match="no RealSense camera connected"):
        with RealSenseLiveSource(poses=lambda t_s: np.eye(4), serial="123"):
            pass
    with pytest.raises(TraceError, match="4x4"):
        RealSenseLiveSource(poses=np.eye(3))
