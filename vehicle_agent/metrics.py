"""The vehicle's Prometheus metrics (``endpoints.metrics_http``; docs/operations.md).

The daemon's counters (frames by mode and fate, uploaded bytes, the link's, the replica sync's — gaps,
snapshots — the data plane's and the local map's) are read at scrape time from the same dictionary the exit
summary prints; each frame's record (``vehicle_agent.ledger``) is observed into histograms when it is written:
end-to-end latency by ``y`` and mode, the stages' times by stage and ``y``, and bytes on the wire by ``y``.
"""

from __future__ import annotations

from collections.abc import Callable

from prometheus_client import CollectorRegistry, Counter, Histogram

from livemap.metrics import LATENCY_BUCKETS_S, NAMESPACE, CallbackCollector, FrameMetrics, _y, counter, gauge


class VehicleMetrics:
    def __init__(self, vehicle_id: str, counters: Callable[[], dict], state: Callable[[], dict]):
        self.vehicle_id = vehicle_id
        self._counters, self._state = counters, state
        self.registry = CollectorRegistry()  # no auto_describe: collect() needs the daemon built
        self.registry.register(CallbackCollector(self._families))
        self.frame = FrameMetrics(self.registry, "vehicle")
        self.latency_seconds = Histogram(f"{NAMESPACE}_vehicle_frame_latency_seconds", "a frame's latency: start "
                                         "of processing to the delta (edge) or the local map (local) including it",
                                         ["y", "mode"], buckets=LATENCY_BUCKETS_S, registry=self.registry)
        self.frames = Counter(f"{NAMESPACE}_vehicle_frames", "frames by mode and fate (status), with the reason",
                              ["mode", "status", "reason"], registry=self.registry)

    def record(self, record: dict) -> None:
        """One frame's record (the ledger's sink)."""
        y, mode = record.get("y"), record.get("mode") or "none"
        self.frames.labels(mode=mode, status=record["status"], reason=record.get("reason") or "").inc()
        if record.get("latency_ms") is not None:
            self.latency_seconds.labels(y=_y(y), mode=mode).observe(max(float(record["latency_ms"]), 0.0) / 1e3)
        if mode == "edge" and record.get("bytes"):
            self.frame.upload(y, int(record["bytes"]))
        if record.get("stage_ms"):
            self.frame.stages(y, record["stage_ms"])

    def _families(self):
        c = self._counters()
        yield counter("vehicle_events_total", "the vehicle daemon's counters (link, sync, ledger, data plane, local "
                      "map), by name", labels={"event": ""}, samples=(((k,), v) for k, v in sorted(c.items())))
        yield counter("vehicle_uploaded_bytes_total", "bytes uploaded to the edge", c.get("uploaded_bytes", 0))
        yield counter("vehicle_replica_gaps_total", "gaps seen in the delta stream", c.get("gaps", 0))
        yield counter("vehicle_snapshots_total", "snapshots loaded into the replica", c.get("snapshots_loaded", 0))
        s = self._state()
        yield gauge("vehicle_edge_up", "1 while the edge link is up", 1 if s["edge_up"] else 0)
        yield gauge("vehicle_frames_in_flight", "frames uploaded whose result has not come", s["in_flight"])
        yield gauge("vehicle_replica_objects", "objects in the local map replica", s["replica_objects"])
        yield gauge("vehicle_replica_version", "the replica's map version", s["replica_version"])
        yield gauge("vehicle_decision", "what the control plane told this vehicle (x scheduled, y the partition)",
                    labels=("field",), samples=[(("x",), s["x"]), (("y",), s["y"])])
