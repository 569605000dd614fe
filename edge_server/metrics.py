"""The edge's Prometheus metrics (``GET /metrics`` on the management endpoint; docs/operations.md).

Everything ``GET /stats`` counts is read from the same ``Stats.as_dict()`` at scrape time (``EdgeMetrics``'s
collector), so the two agree by construction; the distributions are histograms observed by the daemon: the bytes
and the vehicle-side stage times of every valid upload (as its header reports them), and for every applied frame
the edge's stage time and its time in the edge (receipt to applied).
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Histogram, generate_latest

from edge_server.stats import Stats
from livemap.metrics import LATENCY_BUCKETS_S, NAMESPACE, CallbackCollector, FrameMetrics, _y, counter, gauge

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


class EdgeMetrics:
    def __init__(self, stats: Stats, policy: str):
        self.stats, self.policy = stats, policy
        self.registry = CollectorRegistry()  # no auto_describe: collect() needs the daemon built
        self.registry.register(CallbackCollector(self._families))
        # the vehicles' stage times and the wire bytes as each upload reports them (a vehicle's own /metrics has
        # the same by frame record, livemap_vehicle_*)
        self.vehicle = FrameMetrics(self.registry, "edge_upload")
        self.edge_stage_seconds = Histogram(f"{NAMESPACE}_edge_stage_seconds", "time the edge's stages took on an "
                                            "applied frame (a worker's or the map owner's)", ["y"],
                                            buckets=LATENCY_BUCKETS_S, registry=self.registry)
        self.edge_residence_seconds = Histogram(f"{NAMESPACE}_edge_residence_seconds", "receipt to applied: queue, "
                                                "stages and reordering", ["y"], buckets=LATENCY_BUCKETS_S,
                                                registry=self.registry)

    def upload(self, y: int, nbytes: int, stage_ms: dict) -> None:
        self.vehicle.upload(y, nbytes)
        if isinstance(stage_ms, dict):
            self.vehicle.stages(y, {k: v for k, v in stage_ms.items() if isinstance(v, (int, float))})

    def applied(self, y: int, stage_ms: float, residence_s: float) -> None:
        self.edge_stage_seconds.labels(y=_y(y)).observe(max(stage_ms, 0.0) / 1e3)
        self.edge_residence_seconds.labels(y=_y(y)).observe(max(residence_s, 0.0))

    def exposition(self) -> bytes:
        return generate_latest(self.registry)

    def _families(self):
        s = self.stats.as_dict()
        yield counter("frames_received_total", "valid uploads received", s["frames_received"])
        yield counter("frames_applied_total", "frames applied to the map", s["frames_applied"])
        yield counter("frames_dropped_total", "frames dropped, by reason", labels={"reason": ""},
                      samples=(((r,), n) for r, n in sorted(s["frames_dropped"].items())))
        yield gauge("frames_in_progress", "frames received and not yet applied or dropped", s["frames_in_progress"])
        yield counter("messages_rejected_total", "invalid messages rejected, by reason", labels={"reason": ""},
                      samples=(((r,), n) for r, n in sorted(s["messages_rejected"].items())))
        yield counter("events_total", "the edge's other counters (heartbeats, control requests, snapshots served, "
                      "connections ...), by name", labels={"event": ""},
                      samples=(((k,), n) for k, n in sorted(s["counters"].items())))
        yield gauge("queue_length", "frames waiting in the FIFO", s["queue_length"])
        yield gauge("map_objects", "objects in the map", s["map"]["objects"])
        yield gauge("map_version", "the map's version (deltas applied since start)", s["map"]["version"])
        yield counter("map_events_total", "the map's own counters, by name", labels={"event": ""},
                      samples=(((k,), n) for k, n in sorted(s["map"]["counters"].items())))
        vehicles = s["vehicles"]
        yield gauge("vehicles_alive", "vehicles heard from within vehicle_timeout_s",
                    sum(1 for v in vehicles.values() if v["alive"]))
        for field, doc in (("frames", "valid uploads"), ("applied", "frames applied"), ("dropped", "frames dropped")):
            yield counter(f"edge_vehicle_{field}_total", f"{doc} per vehicle", labels={"vehicle_id": ""},
                          samples=(((vid,), v[field]) for vid, v in vehicles.items()))
        workers = s["workers"]
        yield counter("worker_restarts_total", "worker restarts, per worker slot", labels={"worker": ""},
                      samples=(((i,), w["restarts"]) for i, w in workers.items()))
        yield counter("worker_frames_total", "frames a worker slot processed", labels={"worker": ""},
                      samples=(((i,), w["processed"]) for i, w in workers.items()))
        stage_samples = [((section, side, name), value) for section in ("data_plane", "detector", "features")
                         for side in ("owner", "workers") for name, value in s.get(section, {}).get(side, {}).items()]
        yield counter("stage_events_total", "the stages' counters (invalid depth, non-finite values ...), by "
                      "section, where they ran and name", labels=dict.fromkeys(("section", "side", "event"), ""),
                      samples=stage_samples)
        control = s.get("control", {})
        decisions = [d["decision"] for d in control.values() if d.get("decision")]
        yield gauge("control_vehicles", "vehicles the control plane decides for, by decision", labels=("x", "y"),
                    samples=(((str(x), str(y)), sum(1 for d in decisions if (d["x"], d["y"]) == (x, y)))
                             for x, y in sorted({(d["x"], d["y"]) for d in decisions})))
        yield counter("control_decisions_total", "rounds of fleet decisions, by policy", labels={"policy": ""},
                      samples=[((self.policy,), s["counters"].get("control_decisions", 0))])
        yield gauge("uptime_seconds", "seconds since the daemon started", s["uptime_s"])
