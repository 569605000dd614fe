"""Frame sources: everything a vehicle can read frames from yields ``livemap.trace.Frame``.

Each source is a class with ``vehicle_id``, ``live`` (a live camera paces itself: the vehicle does not
replay it in real time), ``open()`` (a camera starts: the vehicle reports READY after it), iteration (frames in
order), ``refs()`` (the same frames as ``livemap.trace.FrameRef``: index, time and pose first, the images decoded
by ``load()``, so that a realtime replay decodes only the frames it processes; a live camera's come decoded,
the newest it has) and ``close()``, built by its ``from_config(config, vehicle_id, own_poses)`` from its typed
section of the vehicle's configuration (``livemap.config.SourceConfig``, chosen by ``type``). ``own_poses``
False: the vehicle's ``pose:`` source (``livemap.pose``) places the frames, so a recording needs no sidecar.

* ``trace`` -> ``TraceSource``: one vehicle of a trace folder (``docs/trace-format.md``).
* ``recording`` -> ``livemap.realsense.RealSenseRecordingSource``: a RealSense recording (``.db3``, or an
  older ``.bag``), with poses from a sidecar file.
* ``realsense`` -> ``livemap.realsense.RealSenseLiveSource``: a connected RealSense camera, depth aligned to
  colour.

``SOURCES`` maps each ``type`` to its class by name, so pyrealsense2 is imported only for the RealSense
sources and trace replay works without it. A new source is a class here or in its own module, a config
variant in ``livemap.config.SourceConfig``, and one line in ``SOURCES``.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Iterator, Protocol, runtime_checkable

from livemap.config import SourceConfig, TraceSourceConfig
from livemap.trace import Frame, FrameRef, TraceError, open_trace


@runtime_checkable
class FrameSource(Protocol):
    vehicle_id: str
    live: bool  # True: frames come at the camera's pace (no replay pacing)

    def open(self) -> None: ...

    def __iter__(self) -> Iterator[Frame]: ...

    def refs(self) -> Iterator[FrameRef]: ...

    def close(self) -> None: ...


class TraceSource:
    """The frames of one vehicle of a trace, in order, images checked as they are read."""

    live = False

    def __init__(self, trace_dir, vehicle_id: str | None = None):
        path = Path(trace_dir)
        if not path.exists():
            raise TraceError(f"{path}: trace folder does not exist")
        if not path.is_dir():
            raise TraceError(f"{path}: not a trace folder (a RealSense recording is source type 'recording')")
        self.trace = open_trace(path)
        if not self.trace.vehicles:
            raise TraceError(f"{self.trace.path}: the trace has no vehicles")
        self.vehicle_id = vehicle_id if vehicle_id is not None else self.trace.vehicles[0]
        self.intrinsics = self.trace.intrinsics(self.vehicle_id)  # checks the vehicle exists
        self.fps = self.trace.fps

    @classmethod
    def from_config(cls, config: TraceSourceConfig, vehicle_id: str | None = None,
                    own_poses: bool = True) -> "TraceSource":
        """A trace always has its poses (ground truth); a ``pose:`` source replaces them frame by frame."""
        return cls(config.path, config.vehicle if config.vehicle is not None else vehicle_id)

    def open(self) -> None:
        """Nothing more to open: the trace was checked when the source was made."""

    def __iter__(self) -> Iterator[Frame]:
        return self.trace.frames(self.vehicle_id)

    def refs(self) -> Iterator[FrameRef]:
        """Index, time and pose from ``frames.jsonl``; a frame's images are read when it is loaded."""
        return self.trace.frame_refs(self.vehicle_id)

    def close(self) -> None:
        """Nothing to release: each frame's files are opened and closed as it is read."""


# type -> "module:class"; the class has ``from_config(config, vehicle_id)``.
SOURCES: dict[str, str] = {
    "trace": "livemap.sources:TraceSource",
    "recording": "livemap.realsense:RealSenseRecordingSource",
    "realsense": "livemap.realsense:RealSenseLiveSource",
}


def source_class(kind: str) -> type:
    """The class registered for a source ``type`` (imports its module)."""
    module, _, name = SOURCES[kind].partition(":")
    return getattr(importlib.import_module(module), name)


def open_frame_source(config: SourceConfig, vehicle_id: str | None = None, own_poses: bool = True) -> FrameSource:
    """The frame source a typed ``source:`` section names. ``vehicle_id``: the vehicle the frames are for
    (a trace's vehicle when the section names none; a recording's or camera's frames carry it); ``own_poses``
    False when a ``pose:`` source places the frames. Raises ``TraceError`` for a missing or unreadable trace
    or recording, ``ImportError`` without pyrealsense2. A camera starts at its ``open()``."""
    return source_class(config.type).from_config(config, vehicle_id, own_poses)
