"""The rate keeper of a realtime replay.

Frame k is due at ``t0 + (t_k - t_first)`` on the monotonic clock. When the next frame is already due, this one
is skipped (recorded ``skipped``/``late``), so the replay never drifts behind its recording nor bursts to catch
up. With ``start_unix_s`` (a shared wall-clock start) vehicles on one machine replay one trace in step: the
trace's ``t_s`` is world time. A fast replay (or a live camera, which paces itself) releases every frame at once.
No clock of its own: the caller passes the times.
"""

from __future__ import annotations

import math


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
