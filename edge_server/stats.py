"""The edge daemon's counters, in one place, readable from the ``GET /stats`` thread; rate-limited logging.

The main loop writes; the HTTP thread reads ``as_dict()``. One lock guards both (the writes are a few
increments per frame). Every received frame ends applied or dropped with a reason, so
``frames_received == frames_applied + sum(frames_dropped) + frames_in_progress`` at any moment.

The stages' counters (``edge_server.counters``) appear as sections ``data_plane``, ``detector`` (an ONNX
detector's) and ``features`` (a VAE encoder's), each ``{"owner": ..., "workers": ...}``: the map owner's own
and the sum over the workers; ``workers.<i>.counters`` holds each worker slot's. The map's counters
(``LiveMap.counters``) are ``map.counters``.

Hardening (docs/design.md): ``objects_rejected`` counts the objects (and ``frames_dropped`` the frames) that
failed the plausibility checks, by reason; each vehicle's entry has its own ``rejected`` (plausibility and
malformed messages, by reason) and ``trust``. A rejected message whose sender is not known (under CURVE: a key no
longer enrolled; without it: a DEALER identity that is no vehicle id) is counted in ``messages_rejected_unattributed``,
one bucket by reason. A vehicle silent for ``forget_s`` leaves ``vehicles`` (and at most
``MAX_TRACKED_VEHICLES`` are tracked at once: the rest are counted only in the totals).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

WORKER_FIELDS = {"outstanding": 0, "processed": 0, "failed": 0, "pid": None, "ready": False}
MAX_TRACKED_VEHICLES = 10_000


@dataclass
class VehicleStats:
    frames: int = 0  # frames received (valid uploads)
    applied: int = 0
    dropped: int = 0
    last_seen_s: float = 0.0  # monotonic, of any valid message
    alive: bool = True
    rejected: Counter = field(default_factory=Counter)  # objects, frames and messages rejected, by reason
    trust: float = 1.0


class Stats:
    def __init__(self, epoch: str, now_s: float | None = None):
        self._lock = threading.Lock()
        self.epoch = epoch
        self.started_s = time.monotonic() if now_s is None else now_s
        self.frames_received = 0
        self.frames_applied = 0
        self.frames_dropped: Counter[str] = Counter()
        self.messages_rejected: Counter[str] = Counter()
        self.objects_rejected: Counter[str] = Counter()
        self.unattributed: Counter[str] = Counter()  # rejected messages of no known sender, by reason
        self.counters: Counter[str] = Counter()  # heartbeats, control_requests, snapshots_served, ...
        self.vehicles: dict[str, VehicleStats] = {}
        self.workers: dict[int, dict] = {}
        self.queue_length = 0
        self.map_version = 0
        self.map_objects = 0
        self.map_counters: dict[str, int] = {}
        self.owner_counters: dict[str, dict[str, int]] = {}  # the owner's stage counters by section
        self.sections: dict[str, dict] = {}  # published whole by the main loop (control)

    # -- writers (main loop) -----------------------------------------------------------------------

    def _vehicle(self, vehicle_id: str) -> VehicleStats | None:
        v = self.vehicles.get(vehicle_id)
        if v is None and len(self.vehicles) < MAX_TRACKED_VEHICLES:
            v = self.vehicles[vehicle_id] = VehicleStats()
        return v

    def seen(self, vehicle_id: str, now_s: float) -> None:
        with self._lock:
            v = self._vehicle(vehicle_id)
            if v is not None:
                v.last_seen_s, v.alive = now_s, True

    def received(self, vehicle_id: str) -> None:
        with self._lock:
            self.frames_received += 1
            if vehicle_id in self.vehicles:
                self.vehicles[vehicle_id].frames += 1

    def applied(self, vehicle_id: str, map_version: int, map_objects: int, map_counters: dict[str, int],
                trust: dict[str, float] | None = None) -> None:
        with self._lock:
            self.frames_applied += 1
            self.map_version, self.map_objects, self.map_counters = map_version, map_objects, dict(map_counters)
            if vehicle_id in self.vehicles:
                self.vehicles[vehicle_id].applied += 1
            for vid, value in (trust or {}).items():
                if vid in self.vehicles:
                    self.vehicles[vid].trust = value

    def implausible(self, vehicle_id: str, rows: Counter, frame_reason: str | None) -> None:
        """A frame's objects (``rows``, by reason) or the whole frame (``frame_reason``) failed plausibility."""
        with self._lock:
            self.objects_rejected.update(rows)
            v = self.vehicles.get(vehicle_id)
            if v is not None:
                v.rejected.update(rows)
                if frame_reason is not None:
                    v.rejected[frame_reason] += 1

    def dropped(self, vehicle_id: str, reason: str) -> None:
        with self._lock:
            self.frames_dropped[reason] += 1
            if vehicle_id in self.vehicles:
                self.vehicles[vehicle_id].dropped += 1

    def rejected(self, reason: str, vehicle_id: str | None = None, track: bool = False) -> None:
        """A message rejected: counted for ``vehicle_id`` (None: the sender is not known, one bucket); ``track``: the
        id is authenticated (CURVE), so it gets an entry if it has none yet (bounded by the enrolled keys)."""
        with self._lock:
            self.messages_rejected[reason] += 1
            if vehicle_id is None:
                self.unattributed[reason] += 1
                return
            v = self._vehicle(vehicle_id) if track else self.vehicles.get(vehicle_id)
            if v is not None:
                v.rejected[reason] += 1

    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.counters[name] += n

    def set_section(self, name: str, value: dict) -> None:
        """A section of ``/stats`` the main loop owns, replaced whole (the HTTP thread never sees it half-made)."""
        with self._lock:
            self.sections[name] = value

    def set_owner_counters(self, sections: dict[str, dict[str, int]]) -> None:
        with self._lock:
            self.owner_counters = {name: dict(values) for name, values in sections.items()}

    def set_queue(self, length: int) -> None:
        self.queue_length = length  # a single int store: no lock needed

    def set_worker(self, index: int, **fields) -> None:
        with self._lock:
            self.workers.setdefault(index, {}).update(fields)

    def expire_vehicles(self, now_s: float, timeout_s: float) -> list[tuple[str, VehicleStats]]:
        """Mark vehicles silent for ``timeout_s`` as gone; returns those newly gone (to log)."""
        gone = []
        with self._lock:
            for vid, v in self.vehicles.items():
                if v.alive and now_s - v.last_seen_s > timeout_s:
                    v.alive = False
                    gone.append((vid, v))
        return gone

    def forget_vehicles(self, now_s: float, forget_s: float) -> list[str]:
        """Drop the entries of vehicles silent for ``forget_s``; returns their ids."""
        with self._lock:
            old = [vid for vid, v in self.vehicles.items() if now_s - v.last_seen_s > forget_s]
            for vid in old:
                del self.vehicles[vid]
        return old

    # -- reader (any thread) -----------------------------------------------------------------------

    def as_dict(self, now_s: float | None = None) -> dict:
        now_s = time.monotonic() if now_s is None else now_s
        with self._lock:
            dropped = sum(self.frames_dropped.values())
            return {
                "frames_received": self.frames_received,
                "frames_applied": self.frames_applied,
                "frames_dropped": dict(self.frames_dropped),
                "frames_in_progress": self.frames_received - self.frames_applied - dropped,
                "messages_rejected": dict(self.messages_rejected),
                "messages_rejected_unattributed": dict(self.unattributed),
                "objects_rejected": dict(self.objects_rejected),
                "queue_length": self.queue_length,
                "vehicles": {vid: {"frames": v.frames, "applied": v.applied, "dropped": v.dropped,
                                   "last_seen_s_ago": round(now_s - v.last_seen_s, 3), "alive": v.alive,
                                   "rejected": dict(v.rejected), "trust": round(v.trust, 4)}
                             for vid, v in sorted(self.vehicles.items())},
                "map": {"version": self.map_version, "objects": self.map_objects, "epoch": self.epoch,
                        "counters": dict(self.map_counters)},
                "workers": {str(i): {**{k: w.get(k, default) for k, default in WORKER_FIELDS.items()},
                                     "restarts": max(w.get("generation", 1) - 1, 0),
                                     "counters": {name: dict(v) for name, v in w.get("counters", {}).items()}}
                            for i, w in sorted(self.workers.items())},
                "counters": dict(self.counters),
                "uptime_s": round(now_s - self.started_s, 3),
                **self._stage_sections(),
                **self.sections,
            }

    def _stage_sections(self) -> dict[str, dict]:
        """``{section: {"owner": ..., "workers": ...}}``; the workers' sums start from the owner's names at 0 (the
        workers build the same data plane), so the keys are there before the first worker result."""
        out: dict[str, dict] = {}
        for name, values in self.owner_counters.items():
            out[name] = {"owner": dict(values), "workers": dict.fromkeys(values, 0)}
        for w in self.workers.values():
            for name, values in w.get("counters", {}).items():
                section = out.setdefault(name, {"owner": {}, "workers": {}})
                for key, value in values.items():
                    section["workers"][key] = section["workers"].get(key, 0) + value
        return out

    def status_line(self) -> str:
        """A short systemd STATUS= line."""
        with self._lock:
            alive = sum(v.alive for v in self.vehicles.values())
            return (f"map v{self.map_version}, {self.map_objects} objects; frames {self.frames_received} received, "
                    f"{self.frames_applied} applied, {sum(self.frames_dropped.values())} dropped; "
                    f"queue {self.queue_length}; {alive} vehicles")


class LogLimiter:
    """One log line per key per interval; the lines in between are counted and reported with the next, so a
    flood of bad input costs a counter increment, not a log line, per message."""

    def __init__(self, logger: logging.Logger, every_s: float = 1.0):
        self.logger, self.every_s = logger, every_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def log(self, level: int, key: str, msg: str, *args, exc_info: bool = False, extra: dict | None = None) -> None:
        now = time.monotonic()
        if now - self._last.get(key, -1e9) < self.every_s:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return
        self._last[key] = now
        more = self._suppressed.pop(key, 0)
        self.logger.log(level, msg + (f" (and {more} more like it since)" if more else ""), *args, exc_info=exc_info,
                        extra=extra)

    def warning(self, key: str, msg: str, *args) -> None:
        self.log(logging.WARNING, key, msg, *args)
