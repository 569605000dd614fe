"""Exact expectations for the vehicle's state machines (vehicle_agent.link, pacing, control, sync, ledger) that
their own tests leave open (mutation testing, issue 25): boundaries in time, counters that count every event,
not only the first."""

from __future__ import annotations

import collections

from vehicle_agent.link import DOWN, SYNCING, UP, Link


def make_link(now_s: float = 100.0) -> tuple[Link, collections.Counter]:
    counters = collections.Counter()
    return Link("cav_0", heartbeat_s=0.25, edge_timeout_s=1.0, counters=counters, now_s=now_s), counters


# ------------------------------------------------------------------------------------------------- link


def test_a_frame_unanswered_for_exactly_edge_timeout_s_keeps_the_link_alive():
    link, _ = make_link()
    link.heard(12.5)
    assert link.expired(12.5, ("cav_0:3", 11.5)) is None  # 1.0 s exactly (binary-exact times)
    assert link.expired(12.5, ("cav_0:3", 11.4375)) == "no result for cav_0:3 within 1 s"


def test_the_link_counts_every_time_it_goes_up_and_down():
    link, counters = make_link()
    for k in range(3):
        assert link.heard(10.0 + k) is True and link.state == SYNCING
        assert link.synchronised() is True and link.state == UP
        link.go_down()
        assert link.state == DOWN
    assert (counters["edge_up"], counters["edge_down"]) == (3, 3)
