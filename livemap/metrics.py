"""Prometheus metrics shared by both daemons (``prometheus_client``; docs/operations.md lists every name).

Counters that a daemon already keeps (``Stats`` on the edge, the vehicle's counters) are read at scrape time by
a collector, so ``/metrics`` and the daemon's own numbers (``GET /stats``, the exit summary) cannot disagree;
distributions (latency, bytes) are ``Histogram``s observed as frames finish. Each daemon has its own
``CollectorRegistry`` (no process-global state: tests run several daemons' pieces in one process).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Mapping

from prometheus_client import CollectorRegistry, Histogram, disable_created_metrics, start_http_server
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.registry import Collector

log = logging.getLogger("livemap.metrics")

# No ``*_created`` series beside every counter and histogram: they double the output and dashboards do not use
# them (the daemon's uptime is livemap_uptime_seconds).
disable_created_metrics()

NAMESPACE = "livemap"
# Seconds: a stage takes milliseconds, a frame's end-to-end latency up to a few seconds (the 1 s deadline).
LATENCY_BUCKETS_S = (0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2.0, 5.0)
# Bytes per frame: y=4 proposals are hundreds of bytes, y=0 a compressed RGB-D frame hundreds of kB.
BYTES_BUCKETS = (256, 1024, 4096, 16384, 65536, 262144, 1048576, 4194304)


def counter(name: str, doc: str, value: float | None = None, labels: Mapping[str, str] | None = None,
            samples: Iterable[tuple[tuple[str, ...], float]] = ()) -> CounterMetricFamily:
    """A counter family: one unlabelled ``value``, or ``samples`` of (label values, value) for ``labels``' keys."""
    family = CounterMetricFamily(f"{NAMESPACE}_{name}", doc, labels=list(labels or ()))
    if value is not None:
        family.add_metric([], value)
    for label_values, v in samples:
        family.add_metric(list(label_values), v)
    return family


def gauge(name: str, doc: str, value: float | None = None, labels: Iterable[str] = (),
          samples: Iterable[tuple[tuple[str, ...], float]] = ()) -> GaugeMetricFamily:
    family = GaugeMetricFamily(f"{NAMESPACE}_{name}", doc, labels=list(labels))
    if value is not None:
        family.add_metric([], value)
    for label_values, v in samples:
        family.add_metric(list(label_values), v)
    return family


class CallbackCollector(Collector):
    """Families made at scrape time by ``collect`` (a function of no arguments)."""

    def __init__(self, collect: Callable[[], Iterable]):
        self._collect = collect

    def collect(self):
        yield from self._collect()


class FrameMetrics:
    """The per-frame distributions both daemons publish, labelled by partition point ``y`` (and stage)."""

    def __init__(self, registry: CollectorRegistry, side: str):
        self.stage_seconds = Histogram(f"{NAMESPACE}_{side}_stage_seconds",
                                       "time a frame's pipeline stages took (a vehicle's)", ["stage", "y"],
                                       buckets=LATENCY_BUCKETS_S, registry=registry)
        self.frame_bytes = Histogram(f"{NAMESPACE}_{side}_frame_bytes", "bytes of one frame's upload on the wire",
                                     ["y"], buckets=BYTES_BUCKETS, registry=registry)

    def stages(self, y: int | None, stage_ms: Mapping[str, float]) -> None:
        for name, ms in stage_ms.items():
            self.stage_seconds.labels(stage=name.removesuffix("_ms"), y=_y(y)).observe(max(float(ms), 0.0) / 1e3)

    def upload(self, y: int | None, nbytes: int) -> None:
        self.frame_bytes.labels(y=_y(y)).observe(nbytes)


def _y(y: int | None) -> str:
    return "none" if y is None else str(int(y))


def serve(registry: CollectorRegistry, address: str, what: str):
    """``GET /metrics`` on ``host:port`` in a daemon thread (prometheus_client's own server): the vehicle's. Returns
    (server, thread); raises OSError when the port cannot be bound."""
    host, _, port = address.rpartition(":")
    server, thread = start_http_server(int(port), addr=host.strip("[]"), registry=registry)
    log.info("%s: /metrics on http://%s:%d", what, *server.server_address[:2])
    return server, thread
