from pathlib import Path
from typing import get_args

import numpy as np
import pytest
from pydantic import TypeAdapter

from livemap.config import SourceConfig, TraceSourceConfig
from livemap.sources import SOURCES, FrameSource, TraceSource, open_frame_source, source_class
from livemap.trace import Frame, TraceError, open_trace

SOURCE = TypeAdapter(SourceConfig)


def trace_config(path, **extra) -> TraceSourceConfig:
    return SOURCE.validate_python({"type": "trace", "path": str(path), **extra})


def test_trace_source_yields_frames_of_one_vehicle(small_trace):
    source = open_frame_source(trace_config(small_trace, vehicle="cav_1"), vehicle_id="veh-a")
    assert isinstance(source, TraceSource) and isinstance(source, FrameSource)
    assert source.vehicle_id == "cav_1" and source.live is False  # the section's vehicle wins over vehicle_id
    frames = list(source)
    assert frames and all(isinstance(f, Frame) and f.vehicle_id == "cav_1" for f in frames)
    expected = list(open_trace(small_trace).frames("cav_1"))
    assert [f.index for f in frames] == [f.index for f in expected]
    assert np.array_equal(frames[-1].color, expected[-1].color)
    source.close()
    assert open_frame_source(trace_config(small_trace), vehicle_id="cav_1").vehicle_id == "cav_1"
    assert open_frame_source(trace_config(small_trace)).vehicle_id == "cav_0"  # first vehicle by default


def test_trace_refs_read_images_only_when_loaded(small_trace, monkeypatch):
    """The references carry index, time and pose from frames.jsonl; the images are read by load() alone."""
    import livemap.trace as trace_module

    reads = []
    read_color = trace_module.read_color
    monkeypatch.setattr(trace_module, "read_color",
                        lambda path, intr: reads.append(path.name) or read_color(path, intr))
    source = TraceSource(small_trace, "cav_1")
    refs = list(source.refs())
    assert reads == []
    expected = list(open_trace(small_trace).frames("cav_1"))
    reads.clear()
    assert [(r.frame_id, r.index, r.t_s) for r in refs] == [(f.frame_id, f.index, f.t_s) for f in expected]
    assert all(np.array_equal(r.cam_to_world, f.cam_to_world) for r, f in zip(refs, expected))
    last = refs[-1].load()
    assert reads == [Path(refs[-1].loader.color_path).name]
    assert np.array_equal(last.color, expected[-1].color) and np.array_equal(last.depth_m, expected[-1].depth_m)
    assert last.objects == expected[-1].objects and last.intrinsics == expected[-1].intrinsics
    renamed = refs[0].as_vehicle("veh-a")
    assert (renamed.frame_id, renamed.load().vehicle_id, refs[0].load().vehicle_id) == ("veh-a:0", "veh-a", "cav_1")


def test_missing_or_wrong_trace_is_one_clear_error(small_trace, tmp_path):
    with pytest.raises(TraceError, match="no vehicle 'cav_9'"):
        open_frame_source(trace_config(small_trace), vehicle_id="cav_9")
    with pytest.raises(TraceError, match=f"{tmp_path / 'nowhere'}: trace folder does not exist"):
        open_frame_source(trace_config(tmp_path / "nowhere"))
    stray = tmp_path / "drive.db3"
    stray.write_text("x")
    with pytest.raises(TraceError, match="not a trace folder .*type 'recording'"):
        open_frame_source(trace_config(stray))


def test_every_source_type_has_exactly_one_registered_class():
    """A config variant without a class (or a class without a variant) fails here, not in the field."""
    tags = {get_args(variant.model_fields["type"].annotation)[0] for variant in get_args(get_args(SourceConfig)[0])}
    assert tags == set(SOURCES) == {"trace", "recording", "realsense"}
    assert source_class("trace") is TraceSource


def test_recording_and_live_sources_from_config(tmp_path):
    pytest.importorskip("pyrealsense2")
    from livemap.realsense import RealSenseLiveSource, RealSenseRecordingSource, record_frames_to_file
    from tests.test_realsense import assert_same_frames, synthetic_frames

    frames = synthetic_frames(32, 24, 3)
    path = tmp_path / "drive.db3"
    record_frames_to_file(path, frames, poses_path=tmp_path / "poses.jsonl")
    config = SOURCE.validate_python({"type": "recording", "path": str(path), "poses": str(tmp_path / "poses.jsonl")})
    source = open_frame_source(config, vehicle_id="car7")
    assert isinstance(source, RealSenseRecordingSource) and isinstance(source, FrameSource)
    assert source.live is False and source.poses_path == tmp_path / "poses.jsonl"
    assert_same_frames(frames, list(source), vehicle_id="car7")
    it = iter(source)
    assert next(it).index == 0
    source.close()  # ends the playback in progress: the loop stops without waiting for a stall
    assert list(it) == []
    assert [f.index for f in source] == [0, 1, 2]  # and the source plays again from the start
    with pytest.raises(TraceError, match=r"drive\.poses\.jsonl: missing \(no poses sidecar\)"):
        open_frame_source(SOURCE.validate_python({"type": "recording", "path": str(path)}))  # none beside it
    with pytest.raises(TraceError, match="a folder, not a recording .*type 'trace'"):
        open_frame_source(SOURCE.validate_python({"type": "recording", "path": str(tmp_path)}))
    with pytest.raises(TraceError, match="no such recording"):
        open_frame_source(SOURCE.validate_python({"type": "recording", "path": str(tmp_path / "none.db3")}))

    live = open_frame_source(SOURCE.validate_python({"type": "realsense", "serial": 123}))
    assert isinstance(live, RealSenseLiveSource) and isinstance(live, FrameSource)
    assert (live.live, live.serial, live.vehicle_id) == (True, "123", "rs_123")  # YAML's integer serial is text
    assert np.array_equal(live.pose_provider(0.0), np.eye(4))
    live.close()


def test_a_recording_placed_by_a_pose_source_needs_no_sidecar(tmp_path):
    pytest.importorskip("pyrealsense2")
    from livemap.realsense import record_frames_to_file
    from tests.test_realsense import synthetic_frames

    path = tmp_path / "drive.db3"
    record_frames_to_file(path, synthetic_frames(32, 24, 2), poses_path=tmp_path / "elsewhere.jsonl")
    config = SOURCE.validate_python({"type": "recording", "path": str(path)})
    with pytest.raises(TraceError, match=r"drive\.poses\.jsonl: missing \(no poses sidecar\)"):
        open_frame_source(config)
    source = open_frame_source(config, own_poses=False)  # the vehicle's pose: places the frames
    source.open()
    assert [np.array_equal(f.cam_to_world, np.eye(4)) for f in source] == [True, True]
    source.close()


def test_a_live_camera_is_started_by_open(monkeypatch):
    """The vehicle opens its source before READY: with no camera connected that is one clear error."""
    rs = pytest.importorskip("pyrealsense2")
    from livemap.realsense import RealSenseError

    class NoDevices:
        def query_devices(self):
            return []

    monkeypatch.setattr(rs, "context", NoDevices)
    live = open_frame_source(SOURCE.validate_python({"type": "realsense"}), vehicle_id="car7")
    with pytest.raises(RealSenseError, match="no RealSense camera connected"):
        live.open()


def test_a_live_cameras_refs_are_its_frames_as_they_come(monkeypatch):
    """A live camera gives its newest frame: each reference is the frame decoded already, and one is handed on
    before the camera is asked for the next."""
    pytest.importorskip("pyrealsense2")
    from livemap.realsense import RealSenseLiveSource

    taken = []

    def camera(self):
        for k in range(3):
            taken.append(k)
            yield Frame("rs0", k, 50.0 + k, np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2), np.float32), None,
                        np.eye(4))

    monkeypatch.setattr(RealSenseLiveSource, "__iter__", camera)
    refs = RealSenseLiveSource().refs()
    for k in range(3):
        ref = next(refs)
        assert (ref.index, ref.t_s, taken) == (k, 50.0 + k, list(range(k + 1)))
        frame = ref.load()
        assert frame.index == k and frame is ref.load()  # decoded once, by the camera


def test_every_pose_type_has_exactly_one_registered_class():
    from livemap.config import PoseConfig
    from livemap.pose import POSE_SOURCES, PoseSource, pose_source_class

    tags = {get_args(v.model_fields["type"].annotation)[0] for v in get_args(get_args(PoseConfig)[0])}
    assert tags == set(POSE_SOURCES) == {"nmea", "gpsd", "static", "sidecar"}
    for tag in tags:
        cls = pose_source_class(tag)
        assert all(hasattr(cls, name) for name in ("from_config", "open", "pose_at", "close")), cls
    assert isinstance(pose_source_class("static")(np.eye(4)), PoseSource)


def test_a_source_failing_part_way_is_a_setup_error_naming_it():
    """A camera that stops sending frames ends the vehicle with one line naming the source (exit 2), not a
    traceback."""
    from types import SimpleNamespace

    from vehicle_agent.daemon import SetupError, VehicleAgent

    class Stalls:
        def refs(self):
            yield "frame 0"
            raise RuntimeError("camera stopped sending frames (Frame didn't arrive within 5000)")

    agent = SimpleNamespace(source=Stalls(), config=SimpleNamespace(source=SimpleNamespace(type="realsense")))
    refs = VehicleAgent._source_refs(agent)
    assert next(refs) == "frame 0"
    with pytest.raises(SetupError) as err:
        next(refs)
    assert str(err.value) == "source (realsense): camera stopped sending frames (Frame didn't arrive within 5000)"


def test_a_frame_whose_images_cannot_be_read_is_a_setup_error_naming_it(small_trace, tmp_path):
    """A trace frame's images are read when it is loaded: a corrupt one ends the vehicle with one line."""
    import shutil
    from types import SimpleNamespace

    from vehicle_agent.daemon import SetupError, VehicleAgent

    source = TraceSource(shutil.copytree(small_trace, tmp_path / "trace"), "cav_0")  # the shared trace stays whole
    first = next(source.refs())
    color_path = first.loader.color_path
    color_path.write_bytes(b"not a png")
    agent = SimpleNamespace(source=source, config=SimpleNamespace(source=SimpleNamespace(type="trace")))
    with pytest.raises(SetupError) as err:
        VehicleAgent._load(agent, first)
    assert str(err.value) == f"source (trace): {color_path}: missing or not a readable image"
