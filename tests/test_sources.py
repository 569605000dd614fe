import numpy as np
import pytest

from livemap.sources import TraceSource, open_frame_source
from livemap.trace import Frame, TraceError, open_trace


def test_trace_source_yields_frames_of_one_vehicle(small_trace):
    source = open_frame_source(str(small_trace), vehicle_id="cav_1")
    assert isinstance(source, TraceSource) and source.vehicle_id == "cav_1"
    frames = list(source)
    assert frames and all(isinstance(f, Frame) and f.vehicle_id == "cav_1" for f in frames)
    expected = list(open_trace(small_trace).frames("cav_1"))
    assert [f.index for f in frames] == [f.index for f in expected]
    assert np.array_equal(frames[-1].color, expected[-1].color)
    assert open_frame_source(str(small_trace)).vehicle_id == "cav_0"  # first vehicle by default


def test_unknown_vehicle_and_bad_specs(small_trace, tmp_path):
    with pytest.raises(TraceError, match="no vehicle 'cav_9'"):
        open_frame_source(str(small_trace), vehicle_id="cav_9")
    with pytest.raises(TraceError, match="does not exist"):
        open_frame_source(str(tmp_path / "nowhere"))
    stray = tmp_path / "frames.txt"
    stray.write_text("x")
    with pytest.raises(TraceError, match="not a frame source"):
        open_frame_source(str(stray))
