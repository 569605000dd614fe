"""The vehicle's local fallback, through the real daemon loop (``VehicleAgent``, in this process, with real
sockets): while the edge is down every frame goes into the vehicle's own map, whose contents are checked; a
frame that cannot be sent runs locally with reason ``send_failed``. The data plane's and the local map's
counters reach the summary line (issue 17, item 7)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from livemap.classes import CLASS_NAMES
from livemap.config import DataPlaneConfig, VehicleConfig
from livemap.map import LiveMap
from livemap.pipeline import data_plane_from_config
from livemap.trace import open_trace
from vehicle_agent import daemon
from vehicle_agent.link import UP

FRAMES = 8  # cav_0 of the small trace


def agent_for(small_trace, tmp_path, endpoints, **values) -> daemon.VehicleAgent:
    config = VehicleConfig(vehicle_id="cav_0", source={"type": "trace", "path": str(small_trace)}, replay="fast",
                           heartbeat_s=0.1, records=tmp_path / "records.jsonl", endpoints=endpoints, **values)
    return daemon.VehicleAgent(config, daemon.open_source(config, "<test>"), data_plane_from_config(config.data_plane))


def records_of(tmp_path) -> list[dict]:
    import json

    return [json.loads(line) for line in (tmp_path / "records.jsonl").read_text().splitlines()]


def expected_local_map(small_trace) -> tuple[LiveMap, dict]:
    """The map every stage of every frame gives, built here without the daemon: the vehicle's stages to y = 3,
    the edge's stages, combination into a fresh ``LiveMap``; and the data plane's counters after it."""
    plane = data_plane_from_config(DataPlaneConfig())
    live = LiveMap()
    for frame in open_trace(small_trace).frames("cav_0"):
        obs, _, _ = plane.edge_stages(plane.vehicle_stages(frame, 3))
        live.apply(obs)
    return live, plane.counters


def assert_same_objects(local: LiveMap, expected: LiveMap) -> None:
    got, want = local.objects(), expected.objects()
    assert [(s.id, s.cls, s.position_m, s.observations) for s in got] == \
        [(s.id, s.cls, s.position_m, s.observations) for s in want]
    assert local.version == expected.version == FRAMES


def assert_near_ground_truth(local: LiveMap, small_trace) -> None:
    """Independent of the data plane: each object confirmed by several frames is within 2.5 m (a car's half
    length plus the depth noise) of a real object of its class that the vehicle's frames saw."""
    truth = [(o.cls, np.array(o.center_m[:2])) for f in open_trace(small_trace).frames("cav_0", load_images=False)
             for o in f.objects if o.bbox is not None]
    confirmed = [s for s in local.objects() if s.observations >= 3]
    assert len(confirmed) >= 3
    for s in confirmed:
        distances = [np.linalg.norm(np.array(s.position_m[:2]) - c) for cls, c in truth if cls == CLASS_NAMES[s.cls]]
        assert distances and min(distances) < 2.5, (s, min(distances, default=math.inf))


def test_while_the_edge_is_down_every_frame_goes_into_the_local_map(small_trace, tmp_path, capsys):
    """Issue 25: the vehicle's local map must be updated while the edge is down (its contents checked)."""
    from test_vehicle_agent import unused_endpoints

    with unused_endpoints() as endpoints:
        agent = agent_for(small_trace, tmp_path, endpoints, edge_timeout_s=0.3)
        assert agent.run() == 0
    err = capsys.readouterr().err
    records = records_of(tmp_path)
    assert [(r["index"], r["status"], r["reason"]) for r in records] == \
        [(i, "local", "edge_down") for i in range(FRAMES)]
    expected, plane_counters = expected_local_map(small_trace)
    assert_same_objects(agent.local_map, expected)
    assert_near_ground_truth(agent.local_map, small_trace)
    # Item 7: the data plane's and the local map's counters are the daemon's counters and in its summary line.
    counters = agent.all_counters()
    assert {k: counters[f"data_plane.{k}"] for k in plane_counters} == plane_counters
    assert {k: counters[f"local_map.{k}"] for k in expected.counters} == expected.counters
    assert counters["local_map.frames_applied"] == FRAMES
    summary = err.strip().splitlines()[-1]
    assert f"local_map.frames_applied={FRAMES}" in summary.split("; ")[-1].split(", ")
    assert f"local_map.objects_created={expected.counters['objects_created']}" in summary
    for key, value in plane_counters.items():
        assert (f"data_plane.{key}={value}" in summary) == (value > 0), (key, summary)


def test_frames_that_cannot_be_sent_run_locally_with_reason_send_failed(small_trace, tmp_path):
    """Issue 25: the link is up but no connection takes the upload (zmq IMMEDIATE: nothing is queued for an edge
    we are not connected to), so each frame's send fails and the frame runs every stage here."""
    from test_vehicle_agent import unused_endpoints

    with unused_endpoints() as endpoints:
        agent = agent_for(small_trace, tmp_path, endpoints, edge_timeout_s=30.0, partition=3)
        core = agent.core
        try:
            core.link.heard(time.monotonic())  # as if the edge had answered and its snapshot loaded
            core.link.synchronised()
            for frame in open_trace(small_trace).frames("cav_0"):
                assert core.link.state == UP and core.local_reason() is None
                agent._process(frame)
        finally:
            agent.close()
    records = records_of(tmp_path)
    assert [(r["index"], r["mode"], r["status"], r["reason"], r["y"], r["bytes"]) for r in records] == \
        [(i, "local", "local", "send_failed", 3, 0) for i in range(FRAMES)]
    assert all(r["latency_ms"] > 0 and "combine_ms" in r["stage_ms"] and "extract_ms" in r["stage_ms"]
               for r in records)
    c = agent.counters
    assert (c["send_failed_upload"], c["uploaded_bytes"], c["mode_edge"], c["lost"]) == (FRAMES, 0, 0, 0)
    assert core.ledger.pending == {}
    expected, _ = expected_local_map(small_trace)
    assert_same_objects(agent.local_map, expected)


@pytest.mark.parametrize("y", [0, 2])
def test_a_frame_that_cannot_be_sent_keeps_the_stages_it_ran(small_trace, tmp_path, y):
    """y = 2 ran detection and projection: the local path goes on from there (y = 2 in its record); y = 0
    shipped raw images: the local path runs the stages to 3 itself."""
    from test_vehicle_agent import unused_endpoints

    with unused_endpoints() as endpoints:
        agent = agent_for(small_trace, tmp_path, endpoints, edge_timeout_s=30.0, partition=y)
        try:
            agent.core.link.heard(time.monotonic())
            agent.core.link.synchronised()
            frame = next(open_trace(small_trace).frames("cav_0"))
            agent._process(frame)
        finally:
            agent.close()
    (record,) = records_of(tmp_path)
    assert (record["reason"], record["y"]) == ("send_failed", 3 if y == 0 else 2)
    assert ("project_ms" in record["stage_ms"]) and (("extract_ms" in record["stage_ms"]) == (y == 0))
    assert agent.local_map.version == 1
