"""docs/operations.md and the Grafana dashboard name only metrics the daemons publish, and every metric the
daemons publish is documented (issue 24)."""

from __future__ import annotations

import json
import re
from pathlib import Path

from prometheus_client import generate_latest
from prometheus_client.parser import text_string_to_metric_families

from edge_server.metrics import EdgeMetrics
from edge_server.stats import Stats
from vehicle_agent.metrics import VehicleMetrics

DOCS = Path(__file__).resolve().parents[1] / "docs"
HISTOGRAM_SUFFIXES = ("_bucket", "_sum", "_count")


def published() -> set[str]:
    """Family names of an edge's and a vehicle's /metrics, with one sample of every labelled family."""
    stats = Stats("e0", now_s=0.0)
    stats.seen("v0", 0.0)
    stats.received("v0")
    stats.dropped("v0", "deadline")
    stats.rejected("bad_header")
    stats.count("heartbeats")
    stats.set_worker(0, processed=1, generation=1)
    stats.set_owner_counters({"data_plane": {"invalid_depth": 0}})
    stats.set_section("control", {"v0": {"decision": {"x": 1, "y": 3}, "report": {}, "received_s": 0.0}})
    edge = EdgeMetrics(stats, "static")
    edge.upload(3, 100, {"detect_ms": 1.0})
    edge.applied(3, 1.0, 0.01)
    vehicle = VehicleMetrics("v0", lambda: {"frames": 1}, lambda: {"edge_up": True, "in_flight": 0,
                                                                  "replica_objects": 0, "replica_version": 0,
                                                                  "x": 1, "y": 3})
    vehicle.record({"y": 3, "mode": "edge", "status": "applied", "reason": None, "latency_ms": 1.0, "bytes": 10,
                    "stage_ms": {"detect_ms": 1.0}})
    names = set()
    for registry in (edge.registry, vehicle.registry):
        for family in text_string_to_metric_families(generate_latest(registry).decode()):
            names.add(family.name + ("_total" if family.type == "counter" else ""))
    return names


def base(name: str) -> str:
    for suffix in HISTOGRAM_SUFFIXES:
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return name


def test_docs_and_dashboard_name_exactly_what_is_published():
    names = published()
    documented = set(re.findall(r"`(livemap_[a-z_]+)`", (DOCS / "operations.md").read_text()))
    assert documented == names, f"undocumented: {sorted(names - documented)}; not published: " \
                                f"{sorted(documented - names)}"
    dashboard = json.loads((DOCS / "grafana-livemap.json").read_text())
    used = {base(n) for p in dashboard["panels"] for t in p["targets"] for n in re.findall(r"livemap_[a-z_]+", t["expr"])}
    assert used and used <= names, sorted(used - names)
