"""Frame sources: everything a vehicle can read frames from yields ``livemap.trace.Frame``.

* ``TraceSource``: one vehicle of a trace folder (``docs/trace-format.md``).
* ``livemap.realsense.RealSenseRecordingSource``: a RealSense recording (``.db3``, or an older ``.bag``),
  with poses from a sidecar file.
* ``livemap.realsense.RealSenseLiveSource``: a connected RealSense camera, depth aligned to colour.

``open_frame_source(spec)`` picks one from a string, as a daemon's configuration would give it: a trace
folder, a recording file, or ``realsense`` / ``realsense:SERIAL``. pyrealsense2 is imported only for
the RealSense sources, so trace replay works without it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator, Protocol

import numpy as np

from livemap.trace import Frame, TraceError, open_trace

RECORDING_SUFFIXES = (".db3", ".bag")


class FrameSource(Protocol):
    vehicle_id: str

    def __iter__(self) -> Iterator[Frame]: ...


class TraceSource:
    """The frames of one vehicle of a trace, in order, images checked as they are read."""

    def __init__(self, trace_dir, vehicle_id: str | None = None):
        self.trace = open_trace(trace_dir)
        if not self.trace.vehicles:
            raise TraceError(f"{self.trace.path}: the trace has no vehicles")
        self.vehicle_id = vehicle_id if vehicle_id is not None else self.trace.vehicles[0]
        self.intrinsics = self.trace.intrinsics(self.vehicle_id)  # checks the vehicle exists
        self.fps = self.trace.fps

    def __iter__(self) -> Iterator[Frame]:
        return self.trace.frames(self.vehicle_id)


def open_frame_source(spec: str, vehicle_id: str | None = None, poses=None) -> FrameSource:
    """A frame source from a string: a trace folder, a ``.db3``/``.bag`` recording (``poses``: the sidecar
    path, default beside the recording), or ``realsense[:SERIAL]`` (``poses``: a 4x4 matrix or a callable
    ``t_s -> 4x4``; default identity)."""
    if spec == "realsense" or spec.startswith("realsense:"):
        from livemap.realsense import RealSenseLiveSource

        serial = spec.partition(":")[2] or None
        return RealSenseLiveSource(poses=np.eye(4) if poses is None else poses, serial=serial,
                                   vehicle_id=vehicle_id or (f"rs_{serial}" if serial else "rs0"))
    path = Path(spec)
    if path.suffix.lower() in RECORDING_SUFFIXES:
        from livemap.realsense import RealSenseRecordingSource

        return RealSenseRecordingSource(path, poses_path=poses, vehicle_id=vehicle_id or path.stem)
    if path.is_dir():
        return TraceSource(path, vehicle_id)
    if not path.exists():
        raise TraceError(f"{path}: frame source does not exist (expected a trace folder, a .db3/.bag recording "
                         "or 'realsense[:SERIAL]')")
    raise TraceError(f"{path}: not a frame source (expected a trace folder, a .db3/.bag recording or "
                     "'realsense[:SERIAL]')")
