"""The vehicle against the real edge: ``python -m edge_server`` and ``python -m vehicle_agent`` on loopback.

Issue 25: at y = 4 the vehicle matches its frames against its replica and ships the proposals; the real edge
accepts them when they were made against its current map version (``proposals_accepted`` in its map counters).
Every wait is bounded, and ``tools.processes`` stops every daemon the test started.
"""

from __future__ import annotations

import json
import signal

from livemap.trace import open_trace
from tools.processes import EDGE, VEHICLE, LoopbackPorts, Supervisor, edge_stats, trace_source

WAIT_S = 60.0


def test_y4_proposals_are_accepted_by_the_real_edge(small_trace, tmp_path):
    ports = LoopbackPorts.allocate()
    data_plane = {"detector": "oracle", "features": "orb"}
    with Supervisor(tmp_path) as supervisor:
        edge = supervisor.start(EDGE, {"endpoints": ports.edge_endpoints(), "workers": 1,
                                       "data_plane": {**data_plane, "oracle_trace": str(small_trace)}})
        edge.wait_ready(WAIT_S)
        vehicle = supervisor.start(VEHICLE, {"vehicle_id": "cav_0", **trace_source(small_trace, replay="realtime"),
                                             "partition": 4, "max_in_flight": 1,
                                             "endpoints": ports.vehicle_endpoints(),
                                             "records": str(tmp_path / "cav_0.jsonl"), "data_plane": data_plane},
                                   name="cav_0")
        assert vehicle.wait(WAIT_S) == 0, vehicle.log(3000)
        final = edge_stats(ports.stats_url)
        edge.send_signal(signal.SIGTERM)
        assert edge.wait(WAIT_S) == 0, edge.log(3000)
    frames = len(open_trace(small_trace).frame_records("cav_0"))
    rows = [json.loads(line) for line in (tmp_path / "cav_0.jsonl").read_text().splitlines()]
    assert sorted(r["index"] for r in rows) == list(range(frames))
    # A loaded machine may start a realtime frame a whole frame late: it is skipped, never sent.
    applied = [r["index"] for r in rows if (r["y"], r["mode"], r["status"]) == (4, "edge", "applied")]
    assert all((r["status"], r["reason"]) == ("skipped", "late") for r in rows if r["index"] not in applied), rows
    assert len(applied) >= 2 and final["frames_applied"] == len(applied), final
    counters = final["map"].get("counters")
    assert counters is not None, f"the edge's GET /stats has no map counters (issue 17, item 7): {final['map']}"
    # Every frame carried proposals. One vehicle at 5 fps has its replica at the edge's version when it matches
    # (the delta of its previous frame arrives within the 200 ms between frames): all accepted (measured: 8 of 8
    # idle; 3 of 3 with two busy processes on the two cores, 5 frames skipped late); one may be re-matched where
    # a delta comes late.
    assert counters["proposals_accepted"] + counters["proposals_rematched"] == len(applied), counters
    assert counters["proposals_accepted"] >= len(applied) - 1, counters
