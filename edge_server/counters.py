"""The counters a data plane and its models keep, gathered by section for ``GET /stats``.

Sections: ``data_plane`` (``DataPlane.counters``: invalid_depth, duplicate_detections, nonfinite_features,
nonfinite_positions), ``detector`` (an ``OnnxDetector``'s: frames, detections, nonfinite_predictions,
bad_images; absent with the oracle) and ``features`` (a ``VaeEncoder``'s: crops, batches, nonfinite_features;
absent without one). A worker sends its increments with each result, flat as ``section.name`` keys
(``wire.WorkerResult.counters``); the owner adds them up (``CounterTotals``), so a restarted worker loses
nothing it had reported.
"""

from __future__ import annotations

from collections import Counter

from livemap.pipeline import DataPlane


def plane_counters(plane: DataPlane) -> dict[str, dict[str, int]]:
    """This process's counters by section (copies)."""
    out = {"data_plane": dict(plane.counters)}
    detector = getattr(plane.detect, "counters", None)  # set by pipeline.onnx_detect
    if isinstance(detector, dict):
        out["detector"] = dict(detector)
    extractor = getattr(plane.extraction.extract, "__self__", None)  # Extraction holds the bound ``extract``
    if isinstance(getattr(extractor, "counters", None), dict):
        out["features"] = dict(extractor.counters)
    return out


def flat(sections: dict[str, dict[str, int]]) -> dict[str, int]:
    return {f"{section}.{name}": int(value) for section, values in sections.items() for name, value in values.items()}


class Increments:
    """A worker's side: what its counters gained since the last call (only the keys that changed)."""

    def __init__(self, plane: DataPlane):
        self.plane = plane
        self.last: dict[str, int] = {}

    def take(self) -> dict[str, int]:
        now = flat(plane_counters(self.plane))
        gained = {key: value - self.last.get(key, 0) for key, value in now.items() if value != self.last.get(key, 0)}
        self.last = now
        return gained


class CounterTotals:
    """The owner's side: every worker's increments added up, by section."""

    def __init__(self):
        self.total: Counter[str] = Counter()

    def add(self, increments: dict[str, int] | None) -> None:
        if increments:
            self.total.update(increments)

    def sections(self) -> dict[str, dict[str, int]]:
        out: dict[str, dict[str, int]] = {}
        for key, value in sorted(self.total.items()):
            section, _, name = key.partition(".")
            out.setdefault(section, {})[name] = value
        return out
