"""The vehicle's ``/metrics`` and JSON logs (issue 24): each frame record into the histograms exactly, and the
real daemon serving them while it runs against the real edge."""

from __future__ import annotations

import json
import urllib.request

from prometheus_client.parser import text_string_to_metric_families

from tools.processes import EDGE, VEHICLE, LoopbackPorts, Supervisor, free_ports, trace_source, wait_until
from vehicle_agent.metrics import VehicleMetrics

WAIT_S = 60.0


def samples(registry_text: str) -> dict[tuple[str, tuple], float]:
    return {(s.name, tuple(sorted(s.labels.items()))): s.value
            for family in text_string_to_metric_families(registry_text) for s in family.samples}


def test_each_record_lands_in_the_histograms_and_counters_by_y_and_mode():
    from prometheus_client import generate_latest

    counters = {"frames": 3, "uploaded_bytes": 1500, "gaps": 2, "snapshots_loaded": 1}
    state = {"edge_up": True, "in_flight": 1, "replica_objects": 7, "replica_version": 12, "x": 1, "y": 2}
    m = VehicleMetrics("cav_0", lambda: counters, lambda: state)
    m.record({"y": 2, "mode": "edge", "status": "applied", "reason": None, "latency_ms": 120.0, "bytes": 1000,
              "stage_ms": {"acquire_ms": 1.0, "detect_ms": 30.0}})
    m.record({"y": 2, "mode": "edge", "status": "dropped", "reason": "deadline", "latency_ms": None, "bytes": 500,
              "stage_ms": {"acquire_ms": 1.0, "detect_ms": 40.0}})
    m.record({"y": 3, "mode": "local", "status": "local", "reason": "edge_down", "latency_ms": 700.0, "bytes": 0,
              "stage_ms": {}})
    s = samples(generate_latest(m.registry).decode())
    assert s[("livemap_vehicle_frames_total", (("mode", "edge"), ("reason", ""), ("status", "applied")))] == 1
    assert s[("livemap_vehicle_frames_total", (("mode", "edge"), ("reason", "deadline"), ("status", "dropped")))] == 1
    assert s[("livemap_vehicle_frames_total", (("mode", "local"), ("reason", "edge_down"), ("status", "local")))] == 1
    # latency: one edge frame at 0.12 s (in the 0.2 s bucket, not the 0.1 s one), one local at 0.7 s
    edge = (("mode", "edge"), ("y", "2"))
    assert s[("livemap_vehicle_frame_latency_seconds_count", edge)] == 1
    assert s[("livemap_vehicle_frame_latency_seconds_sum", edge)] == 0.12
    assert s[("livemap_vehicle_frame_latency_seconds_bucket", (("le", "0.1"), *edge))] == 0
    assert s[("livemap_vehicle_frame_latency_seconds_bucket", (("le", "0.2"), *edge))] == 1
    assert s[("livemap_vehicle_frame_latency_seconds_count", (("mode", "local"), ("y", "3")))] == 1
    # bytes only for edge frames: 1000 and 500 at y=2
    assert s[("livemap_vehicle_frame_bytes_count", (("y", "2"),))] == 2
    assert s[("livemap_vehicle_frame_bytes_sum", (("y", "2"),))] == 1500
    assert ("livemap_vehicle_frame_bytes_count", (("y", "3"),)) not in s
    assert s[("livemap_vehicle_stage_seconds_sum", (("stage", "detect"), ("y", "2")))] == 0.07
    # the daemon's own counters, read at scrape time
    assert s[("livemap_vehicle_uploaded_bytes_total", ())] == 1500
    assert s[("livemap_vehicle_replica_gaps_total", ())] == 2
    assert s[("livemap_vehicle_events_total", (("event", "frames"),))] == 3
    assert s[("livemap_vehicle_replica_objects", ())] == 7
    assert s[("livemap_vehicle_decision", (("field", "y"),))] == 2
    counters["gaps"] = 5  # read again at the next scrape
    assert samples(generate_latest(m.registry).decode())[("livemap_vehicle_replica_gaps_total", ())] == 5


def test_the_vehicle_daemon_serves_metrics_and_logs_json_lines(small_trace, tmp_path):
    ports = LoopbackPorts.allocate()
    metrics_port = free_ports(1)[0]
    data_plane = {"detector": "oracle", "features": "none"}
    with Supervisor(tmp_path) as supervisor:
        edge = supervisor.start(EDGE, {"endpoints": ports.edge_endpoints(), "workers": 1,
                                       "data_plane": {**data_plane, "oracle_trace": str(small_trace)}})
        edge.wait_ready(WAIT_S)
        vehicle = supervisor.start(VEHICLE, {"vehicle_id": "cav_0", **trace_source(small_trace, replay="realtime"),
                                             "partition": 3, "endpoints": {**ports.vehicle_endpoints(),
                                                                           "metrics_http": f"127.0.0.1:{metrics_port}"},
                                             "data_plane": data_plane},
                                   name="cav_0", extra_args=["--log-format", "json"])

        def scraped():
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=5) as resp:
                    s = samples(resp.read().decode())
            except OSError:
                return None
            applied = s.get(("livemap_vehicle_frames_total", (("mode", "edge"), ("reason", ""), ("status", "applied"))))
            return s if applied else None

        s = wait_until(scraped, WAIT_S, "an applied frame in the vehicle's /metrics", context=lambda: vehicle.log(2000))
        assert s[("livemap_vehicle_frame_bytes_count", (("y", "3"),))] >= 1
        assert s[("livemap_vehicle_edge_up", ())] == 1
        assert vehicle.wait(WAIT_S) == 0, vehicle.log(3000)
    lines = [json.loads(line) for line in vehicle.log().splitlines() if line.startswith("{")]
    assert lines and all(line["daemon"] == "livemap-vehicle" and line["vehicle_id"] == "cav_0" for line in lines)
    assert any(line["event"] == "edge_up" for line in lines), lines
