"""The vehicle's small state machines without sockets or clocks: the edge link, the rate keeper and the control
client. Every time is passed in, so the expectations are exact."""

from __future__ import annotations

import collections
import math

import numpy as np
import pytest

from livemap import wire
from livemap.control import ChannelQuality, Decision, EdgeChooser, Hardware, VehicleReport
from vehicle_agent.control import DEFAULT_Y, ControlClient
from vehicle_agent.link import DOWN, RETRY_S, SYNCING, UP, Link
from vehicle_agent.pacing import Pacer


def make_link(now_s: float = 100.0) -> tuple[Link, collections.Counter]:
    counters = collections.Counter()
    return Link("cav_0", heartbeat_s=0.25, edge_timeout_s=1.0, counters=counters, now_s=now_s), counters


# ------------------------------------------------------------------------------------------------- link


def test_link_goes_down_syncing_up_and_only_an_upload_answer_revives_it():
    link, counters = make_link()
    assert link.state == DOWN and link.last_heard_s == -math.inf
    link.touch(100.1)  # a delta while down: alive, but not serving this vehicle's uploads
    assert link.state == DOWN and link.last_heard_s == 100.1
    assert link.synchronised() is False and link.state == DOWN  # a snapshot cannot bring a down link up
    assert link.heard(100.2) is True and link.state == SYNCING  # the caller asks for a snapshot now
    assert link.heard(100.3) is False and link.state == SYNCING  # only the first answer is a transition
    assert link.synchronised() is True and link.state == UP and link.up
    assert link.synchronised() is False and counters["edge_up"] == 1
    assert link.heard(100.4) is False and link.state == UP and link.last_heard_s == 100.4
    link.go_down()
    assert (link.state, counters["edge_down"]) == (DOWN, 1)
    assert link.heard(100.5) is True and link.state == SYNCING


def test_link_liveness_nothing_heard_and_a_frame_unanswered():
    link, _ = make_link()
    assert link.expired(1e6, None) is None  # down already: nothing to expire
    link.heard(10.0)
    assert link.expired(11.0, None) is None  # exactly edge_timeout_s: still alive
    assert link.expired(11.001, None) == "nothing heard for 1 s"
    link.touch(11.0)  # a delta keeps it alive
    assert link.expired(11.5, ("cav_0:3", 10.6)) is None  # in flight 0.9 s
    assert link.expired(11.7, ("cav_0:3", 10.6)) == "no result for cav_0:3 within 1 s"
    assert link.state == SYNCING  # expired() only tells; go_down() acts


def test_heartbeats_every_heartbeat_s_and_sooner_after_a_failed_send():
    link, counters = make_link(now_s=100.0)
    hb = link.heartbeat_due(100.0)
    assert hb == wire.Heartbeat(1, "cav_0")
    link.heartbeat_sent(True, 100.0)
    assert link.heartbeat_due(100.249) is None
    assert link.heartbeat_due(100.25) == wire.Heartbeat(2, "cav_0")
    link.heartbeat_sent(False, 100.25)  # no connection: retried after RETRY_S, not heartbeat_s
    assert link.next_heartbeat_s == pytest.approx(100.25 + RETRY_S)
    assert link.heartbeat_due(100.25 + RETRY_S) == wire.Heartbeat(3, "cav_0")
    assert counters["heartbeats_sent"] == 1


# ------------------------------------------------------------------------------------------------ pacing


def test_pacer_releases_on_the_recording_clock_and_skips_a_frame_a_whole_frame_late():
    pacer = Pacer(realtime=True)
    # The first frame (t_s 4.0) is due at once: the replay starts with it.
    assert pacer.due_s(4.0, now_s=50.0, now_unix_s=1e9) == 50.0
    assert pacer.t0_s == 46.0
    assert pacer.due_s(4.2, now_s=50.01, now_unix_s=1e9) == pytest.approx(50.2)
    # Frame 4.2 released at 50.39 (its processing was slow): the next (4.4, due 50.4) is not due yet.
    assert pacer.late(4.4, now_s=50.39) is False
    assert pacer.late(4.4, now_s=50.4) is True  # due already: skip 4.2
    assert pacer.late(None, now_s=1e6) is False  # the last frame is never skipped


def test_pacer_with_a_shared_wall_clock_start():
    pacer = Pacer(realtime=True, start_unix_s=1000.0)
    # Trace t = 0 is wall clock 1000: at wall 998 (monotonic 20) a frame of t_s 0.4 is due 2.4 s from now.
    assert pacer.due_s(0.4, now_s=20.0, now_unix_s=998.0) == pytest.approx(22.4)
    assert pacer.due_s(0.6, now_s=99.0, now_unix_s=5.0) == pytest.approx(22.6)  # fixed by the first call


def test_fast_replay_releases_everything_and_skips_nothing():
    pacer = Pacer(realtime=False, start_unix_s=1000.0)
    assert pacer.due_s(7.0, 1.0, 2.0) == -math.inf and pacer.t0_s is None
    assert pacer.late(0.0, 1e9) is False


# ------------------------------------------------------------------------------------------------ control


class Recorder:
    """A chooser that records what it was asked, and answers ``answer`` (or the edge's with None)."""

    def __init__(self, answer: Decision | None = None, follow: bool = True):
        self.answer, self.follow, self.asked = answer, follow, []

    def choose(self, report, edge):
        self.asked.append((report, edge))
        return self.answer if self.answer is not None or not self.follow else edge


def make_client(partition=None, chooser=None, now_s=0.0):
    counters = collections.Counter()
    hardware = Hardware("cpu", 2, 2400.0, None, None)
    client = ControlClient("cav_0", partition, 0.5, 50.0, chooser or EdgeChooser(), hardware,
                           lambda: ChannelQuality(-61.0), counters, now_s)
    return client, counters


def test_control_requests_on_the_interval_and_the_report_they_carry():
    client, counters = make_client()
    assert (client.x, client.y) == (1, DEFAULT_Y)
    report = lambda: client.report(0, 0, None, None)  # noqa: E731
    first = client.due(0.0, report)
    assert first == wire.ControlRequest(1, VehicleReport("cav_0", 50.0, None, None, None,
                                                         Hardware("cpu", 2, 2400.0, None, None),
                                                         ChannelQuality(-61.0), 0, 0, None, None))
    client.request_sent(True, 0.0)
    assert client.due(0.49, report) is None and client.due(0.5, report).seq == 2
    client.request_sent(False, 0.5)
    assert client.next_request_s == pytest.approx(0.5 + RETRY_S)
    client.reset(0.51)  # the edge heard again: ask at once
    assert client.due(0.51, report).seq == 3
    assert counters["control_requests"] == 1
    # After a frame, the report carries its pose: a camera at (3, 4) looking along world +y.
    cam_to_world = np.eye(4)
    cam_to_world[:3, :3] = [[-1, 0, 0], [0, 0, 1], [0, -1, 0]]  # x right -> -x, y down -> -z, z forward -> +y
    cam_to_world[:3, 3] = [3.0, 4.0, 1.5]
    client.pose = (12.5, cam_to_world)
    r = client.report(7, 2, 31.5, 4)
    assert (r.position_m, r.heading_rad, r.t_s) == ((3.0, 4.0), pytest.approx(math.pi / 2), 12.5)
    assert (r.frames, r.frames_in_flight, r.latency_ms_last, r.y_last) == (7, 2, 31.5, 4)


def test_control_responses_stale_ones_ignored_and_the_chooser_decides():
    chooser = Recorder()
    client, counters = make_client(chooser=chooser)
    report = lambda: client.report(1, 0, None, None)  # noqa: E731
    assert client.on_response(wire.ControlResponse(2, Decision(1, 4)), report) == Decision(1, 4)
    assert (client.x, client.y) == (1, 4)
    assert client.on_response(wire.ControlResponse(1, Decision(0, 1)), report) is None  # older than seq 2
    assert (client.x, client.y, counters["control_stale"]) == (1, 4, 1)
    assert client.on_response(wire.ControlResponse(2, Decision(1, 4)), report) is None  # the same: no change
    assert len(chooser.asked) == 2 and chooser.asked[0][1] == Decision(1, 4)  # the stale one never asked
    # The vehicle's own decision overrides the edge's (D-HEAD).
    chooser.answer = Decision(0, 2)
    assert client.on_response(wire.ControlResponse(3, Decision(1, 4)), report) == Decision(0, 2)
    assert (client.x, client.y, counters["control_responses"]) == (0, 2, 4)


def test_a_fixed_partition_asks_nobody_and_keeps_its_y():
    client, counters = make_client(partition=1)
    assert client.due(100.0, lambda: pytest.fail("no report for a fixed partition")) is None
    assert client.on_response(wire.ControlResponse(1, Decision(0, 4)), lambda: client.report(0, 0, None, None)) \
        is None
    assert (client.x, client.y) == (1, 1)
