"""The rate keeper of a realtime replay.

Frame k is due at ``t0 + (t_k - t_first)`` on the monotonic clock. When the next frame is already due, this one
is skipped (recorded ``skipped``/``late``), so the replay never drifts behind its recording nor bursts to catch
up. With ``start_unix_s`` (a shared wall-clock start) vehicles on one machine replay one trace in step: the
trace's ``t_s`` is world time. A fast replay (or a live camera, which paces itself) releases every frame at once.

``Pacer.paced`` decides from the frames' references (``livemap.trace.FrameRef``: index and time, no images)
which frame is due, so that a replay running late decodes only the frames it processes: reading a skipped
frame's images would cost about a frame period under load and make the skipping cascade.
No clock of its own: the caller passes the times, or the clocks and the wait.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator

from livemap.trace import FrameRef

LATE = "late"  # the skip reason: the next frame was due before this one was taken


class Pacer:
    def __init__(self, realtime: bool, start_unix_s: float | None = None):
        self.realtime, self.start_unix_s = realtime, start_unix_s
        self.t0_s: float | None = None  # monotonic time of trace t = 0

    def due_s(self, t_s: float, now_s: float, now_unix_s: float) -> float:
        """When (monotonic) the frame of trace time ``t_s`` is due; the first call fixes the replay's start."""
        if not self.realtime:
            return -math.inf
        if self.t0_s is None:
            start = self.start_unix_s
            self.t0_s = now_s - t_s if start is None else now_s + (start - now_unix_s)
        return self.t0_s + t_s

    def late(self, upcoming_t_s: float | None, now_s: float) -> bool:
        """Whether the frame just due is skipped: the one after it (``upcoming_t_s``) is due already."""
        return self.realtime and self.t0_s is not None and upcoming_t_s is not None and \
            now_s >= self.t0_s + upcoming_t_s

    def paced(self, refs: Iterable[FrameRef], clock: Callable[[], float], wall_clock: Callable[[], float],
              wait_until: Callable[[float], None]) -> Iterator[tuple[FrameRef, str | None]]:
        """Each frame with its fate, in order, before any is decoded: ``(ref, None)`` when it is due now (the
        caller loads and processes it before asking for the next), ``(ref, "late")`` when the one after it is
        due already. ``clock``: monotonic seconds; ``wall_clock``: Unix seconds (for ``start_unix_s``);
        ``wait_until(deadline_s)``: returns at the deadline or sooner (the caller stops asking when it stops).

        It waits once per frame it releases, never for a skipped one: a replay running late skips the frames
        already superseded at once. Not realtime: every frame as it comes, without looking ahead (a live camera's
        is its newest)."""
        refs = iter(refs)
        if not self.realtime:
            for ref in refs:
                yield ref, None
            return
        upcoming = next(refs, None)
        while upcoming is not None:
            ref, upcoming = upcoming, next(refs, None)
            next_t_s = None if upcoming is None else upcoming.t_s
            due_s = self.due_s(ref.t_s, clock(), wall_clock())
            if not self.late(next_t_s, clock()):
                wait_until(due_s)
                if not self.late(next_t_s, clock()):
                    yield ref, None
                    continue
            yield ref, LATE
