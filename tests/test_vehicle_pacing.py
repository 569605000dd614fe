"""The realtime replay decides which frame is due from the frames' references (index and time) before any image
is decoded, and decodes only the frames it processes.

``Pacer.paced`` against a fake clock: decoding and processing advance the clock by a stated cost, and waiting
moves it to the deadline, so the frames taken for a given cost are exact. (The real daemon loop with a slow
decoder: ``test_vehicle_replay.py``.) No trace, no sockets: these tests are in the mutation runs' reach.
"""

from __future__ import annotations

import numpy as np
import pytest

from livemap.trace import Frame, FrameRef
from vehicle_agent.pacing import LATE, Pacer

PERIOD_S = 0.125  # exact in binary: due times are exact, so the comparisons below are too


class FakeClock:
    """Monotonic time that moves only when told: ``wait_until`` jumps to its deadline (never back)."""

    def __init__(self, now_s: float, wall_minus_monotonic_s: float = 0.0):
        self.now_s, self.offset_s = now_s, wall_minus_monotonic_s
        self.waits: list[float] = []

    def __call__(self) -> float:
        return self.now_s

    def wall(self) -> float:
        return self.now_s + self.offset_s

    def wait_until(self, deadline_s: float) -> None:
        self.waits.append(deadline_s)
        self.now_s = max(self.now_s, deadline_s)


def refs(n: int, clock: FakeClock, decode_s: float, decoded: list[int]) -> list[FrameRef]:
    """n frames PERIOD_S apart whose decoding costs ``decode_s`` on the fake clock and is logged in ``decoded``."""
    def loader(k: int):
        def load() -> Frame:
            decoded.append(k)
            clock.now_s += decode_s
            return Frame("cav_0", k, k * PERIOD_S, np.zeros((1, 1, 3), np.uint8), np.zeros((1, 1), np.float32),
                         None, np.eye(4))
        return load
    return [FrameRef("cav_0", k, k * PERIOD_S, np.eye(4), loader(k)) for k in range(n)]


def replay(pacer: Pacer, frames: list[FrameRef], clock: FakeClock) -> tuple[list[int], list[int]]:
    """The daemon's use: each released frame loaded (and processed) before the next is asked for."""
    taken, skipped = [], []
    for ref, reason in pacer.paced(frames, clock, clock.wall, clock.wait_until):
        if reason is None:
            assert ref.load().index == ref.index
            taken.append(ref.index)
        else:
            assert reason == LATE
            skipped.append(ref.index)
    return taken, skipped


def test_a_decoder_slower_than_the_frame_period_decodes_only_the_frames_taken():
    """Decoding costs 0.16 s a frame, 1.28 periods: frame k is taken unless k+1 is due when k's turn comes.
    By hand (now after each decode): 0 at 0 (-> 0.16), 1 (-> 0.32), 2 (-> 0.48), 3 (-> 0.64); 4 skipped (5 was due
    at 0.625); 5 (-> 0.80), 6 (-> 0.96), 7 (-> 1.12), 8 (-> 1.28); 9 skipped (10 due at 1.25); 10 (-> 1.44); 11,
    the last, is never skipped. Decoding every frame first would have fallen further behind at each frame."""
    clock, decoded = FakeClock(0.0), []
    taken, skipped = replay(Pacer(realtime=True), refs(12, clock, 0.16, decoded), clock)
    assert taken == [0, 1, 2, 3, 5, 6, 7, 8, 10, 11]
    assert skipped == [4, 9]
    assert decoded == taken  # no skipped frame decoded
    assert clock.waits == [k * PERIOD_S for k in taken]  # one wait per frame taken, none for a skipped one
    assert clock.now_s == pytest.approx(1.60)


def test_processing_slower_than_the_decoder_skips_to_the_frame_due():
    """Decoding is free, processing takes 0.3 s (2.4 periods): after each frame the replay jumps to the latest
    frame due. By hand: 0 (-> 0.3); 1 skipped (2 was due at 0.25); 2 (-> 0.6); 3 skipped (4 due at 0.5); 4 (5 is
    due at 0.625; -> 0.9); 5, 6 skipped (7 due at 0.875); 7 (-> 1.2); 8 skipped (9 due at 1.125); 9, the last."""
    clock, decoded = FakeClock(0.0), []
    frames = refs(10, clock, 0.0, decoded)
    taken, skipped = [], []
    for ref, reason in Pacer(realtime=True).paced(frames, clock, clock.wall, clock.wait_until):
        if reason is None:
            ref.load()
            clock.now_s += 0.3
            taken.append(ref.index)
        else:
            skipped.append(ref.index)
    assert taken == [0, 2, 4, 7, 9]
    assert skipped == [1, 3, 5, 6, 8]
    assert decoded == taken


def test_a_vehicle_ready_after_the_shared_start_skips_the_frames_before_without_waiting():
    """Trace t = 0 is wall clock 1000.0; the vehicle starts at wall 1000.4 (monotonic 10.0): t0 = 9.6 and frame
    k is due at 9.6 + k/8. Frames 0, 1, 2 are superseded at once (3 was due at 9.975); 3 is taken after one
    wait, then 4 (due 10.1) after its own."""
    clock, decoded = FakeClock(10.0, wall_minus_monotonic_s=990.4), []
    taken, skipped = replay(Pacer(realtime=True, start_unix_s=1000.0), refs(5, clock, 0.0, decoded), clock)
    assert (taken, skipped, decoded) == ([3, 4], [0, 1, 2], [3, 4])
    assert clock.waits == pytest.approx([9.975, 10.1])


def test_without_realtime_every_frame_goes_as_it_comes_without_looking_ahead():
    """A fast replay or a live camera: no waits, no skips, and a frame is released before the next is asked
    for (a camera's frame is its newest, not one held while the next arrives)."""
    pulled = []

    def source():
        for k in range(4):
            pulled.append(k)
            yield FrameRef("rs0", k, 100.0 + k, np.eye(4), lambda: None)

    clock = FakeClock(0.0)
    released = []
    for ref, reason in Pacer(realtime=False).paced(source(), clock, clock.wall, clock.wait_until):
        assert reason is None and pulled[-1] == ref.index
        released.append(ref.index)
    assert released == [0, 1, 2, 3] and clock.waits == []
