"""The frame ledger: one record per frame the vehicle took, written when the frame's fate is known.

Latency (docs/design.md, "The map"): from ``time.monotonic_ns()`` when the vehicle starts processing a frame until
the delta naming the frame arrives, on this vehicle's clock (or until the snapshot that covers it, when its delta
was missed). A local frame's latency runs until the local map includes it. An edge frame's record is written
once both its ``Result`` and its latency are known, or when the ledger gives up on either:

* ``Result`` dropped (or rejected): ``dropped`` at once, without a latency;
* ``Result`` applied, its delta already arrived: ``applied`` with that latency;
* ``Result`` applied, the replica already covers it (a snapshot loaded since it was sent): the latency runs to
  that snapshot's arrival, or to the result's when the snapshot came first;
* ``Result`` applied, no delta within ``edge_timeout_s``: ``applied`` without a latency (``delta_missing``);
* the edge went down, or the daemon stopped, before the ``Result``: ``lost``.

Records (JSON lines, one per frame)::

    vehicle_id, frame_id, index, t_s, x, y, mode ("edge" | "local" | null), status, reason, stage_ms, bytes,
    latency_ms[, edge_ms, queue_ms, result_ms, delta_bytes]

``status``: ``applied`` / ``dropped`` (the edge's RESULT; ``reason`` says why it dropped the frame),
``lost`` (the edge went down, or the daemon stopped, before the RESULT: ``reason`` edge_down, shutdown,
no_result), ``local`` (every stage ran here; ``reason`` edge_down, syncing, not_scheduled or send_failed),
``skipped`` (never processed: realtime replay was a whole frame late, ``reason`` late, or the daemon stopped
while the frame waited for room, ``reason`` shutdown). ``x``: the control plane's decision in force when the
frame was taken (1 scheduled: it offloads at ``y``; 0 not: ``reason`` not_scheduled; null when skipped). A
local frame's ``y`` is 3: its vehicle stages ran to y=3, then the edge stages and combination ran here too.

The record of a frame whose ``Result`` told the edge's times (an ``LMAP/5`` edge's do) also has them (``edge_ms``:
its compute time per stage, ``queue_ms``: the rest of its time there; null where the Result had none),
``result_ms`` (from the upload's sending to its ``Result``'s arrival) and ``delta_bytes`` (the size of the delta
message that named it, as it arrived; null when none did).

The ledger holds no clock and no file of its own: every method takes the time, and records go to ``sink``.
"""

from __future__ import annotations

import collections
import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from livemap import wire


@dataclass
class FrameRecord:
    """One frame the daemon took, until its record is written."""

    frame_id: str
    index: int
    t_s: float
    y: int | None = None
    mode: str | None = None
    start_ns: int = 0
    seq: int = -1
    stage_ms: dict = field(default_factory=dict)
    bytes: int = 0
    sent_ns: int = 0
    result: str | None = None  # the edge's RESULT status, once it came
    result_ns: int = 0
    result_version: int | None = None
    result_epoch: object = None
    latency_ms: float | None = None
    x: int | None = None  # the control decision in force when the frame was taken
    edge_ms: dict | None = None  # the Result's: the edge's time per stage
    queue_ms: float | None = None  # the Result's: the rest of the frame's time at the edge
    delta_bytes: int | None = None  # the delta that named it, as it arrived

    def to_json(self, vehicle_id: str, status: str, reason: str | None) -> dict:
        out = {"vehicle_id": vehicle_id, "frame_id": self.frame_id, "index": self.index, "t_s": self.t_s,
               "x": self.x, "y": self.y, "mode": self.mode, "status": status, "reason": reason,
               "stage_ms": {k: round(float(v), 3) for k, v in self.stage_ms.items()}, "bytes": self.bytes,
               "latency_ms": None if self.latency_ms is None else round(self.latency_ms, 3)}
        if self.edge_ms is not None or self.queue_ms is not None:
            out.update(edge_ms=None if self.edge_ms is None else {k: round(float(v), 3) for k, v in self.edge_ms.items()},
                       queue_ms=None if self.queue_ms is None else round(self.queue_ms, 3),
                       result_ms=round(ms_between(self.sent_ns, self.result_ns), 3), delta_bytes=self.delta_bytes)
        return out


def ms_between(start_ns: int, end_ns: int) -> float:
    return (end_ns - start_ns) / 1e6


class RecordsFile:
    """The JSON-lines file records are appended to (flushed per record: a killed daemon loses none)."""

    def __init__(self, path: Path):
        path.parent.mkdir(parents=True, exist_ok=True)
        self.file = open(path, "a", encoding="utf-8")  # noqa: SIM115 (closed in close())

    def __call__(self, record: dict) -> None:
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()

    def close(self) -> None:
        self.file.close()


class FrameLedger:
    """Pending edge frames, the records, the latencies and the per-frame counters.

    ``covers(version, epoch)``: whether the replica includes the map at that version of that epoch (the replica
    sync's answer), for frames whose delta was missed.
    """

    def __init__(self, vehicle_id: str, counters: collections.Counter,
                 sink: Callable[[dict], None] | None = None):
        self.vehicle_id, self.counters, self.sink = vehicle_id, counters, sink
        self.pending: dict[str, FrameRecord] = {}  # uploaded frames whose record is not written yet
        self.latencies_ms: dict[str, list[float]] = {"edge": [], "local": []}
        self.latency_ms_last: float | None = None  # the last edge frame's (the control report's)
        self.y_last: int | None = None

    # -- frames in --------------------------------------------------------------------------------------

    def track(self, record: FrameRecord) -> None:
        """An uploaded frame, awaiting its ``Result`` and its delta."""
        self.pending[record.frame_id] = record

    def skipped(self, frame_id: str, index: int, t_s: float, reason: str) -> None:
        self.finish(FrameRecord(frame_id, index, float(t_s)), "skipped", reason)

    def local(self, frame_id: str, index: int, t_s: float, y: int, stage_ms: dict, start_ns: int, done_ns: int,
              reason: str, x: int | None = None) -> None:
        """A frame every stage of which ran here (``x``: the decision in force); its latency runs until the local
        map included it."""
        record = FrameRecord(frame_id, index, float(t_s), y, "local", start_ns, stage_ms=stage_ms, x=x)
        record.latency_ms = ms_between(start_ns, done_ns)
        self.finish(record, "local", reason)

    # -- what the edge says --------------------------------------------------------------------------

    def on_delta(self, frame_ids: Iterable[str], arrival_ns: int, nbytes: int | None = None) -> None:
        """The paper's L ends here for each of our frames the delta names (``nbytes``: the message's size)."""
        for frame_id in frame_ids:
            record = self.pending.get(frame_id)
            if record is not None and record.latency_ms is None:
                record.latency_ms = ms_between(record.start_ns, arrival_ns)
                record.delta_bytes = nbytes
                if record.result == "applied":
                    self.finish(record, "applied")

    def on_result(self, msg: wire.Result, arrival_ns: int, covers: Callable[[int | None, object], bool],
                  loaded_ns: int) -> None:
        """``loaded_ns``: when the replica's current snapshot arrived."""
        status, reason = msg.status, msg.reason
        if status == "rejected":  # the edge found the upload malformed: this frame is dropped
            status, reason = "dropped", f"rejected:{reason}"
        record = self.pending.get(msg.frame_id)
        if record is None or record.seq != msg.seq or record.result is not None:
            self.counters["results_late"] += 1  # recorded as lost already, or not ours
            return
        record.result, record.result_ns = status, arrival_ns
        record.result_version, record.result_epoch = msg.version, msg.epoch
        record.edge_ms, record.queue_ms = msg.edge_ms, msg.queue_ms
        if status == "dropped":
            self.finish(record, "dropped", reason or "dropped")
        elif record.latency_ms is not None:
            self.finish(record, "applied")
        elif covers(record.result_version, record.result_epoch):
            covered_ns = loaded_ns if loaded_ns > record.start_ns else arrival_ns
            record.latency_ms = ms_between(record.start_ns, covered_ns)
            self.finish(record, "applied")

    def on_snapshot(self, arrival_ns: int, covers: Callable[[int | None, object], bool]) -> None:
        """A snapshot loaded: applied frames whose delta was missed end here."""
        for record in list(self.pending.values()):
            if record.result == "applied" and record.latency_ms is None and covers(record.result_version,
                                                                                   record.result_epoch):
                record.latency_ms = ms_between(record.start_ns, arrival_ns)
                self.finish(record, "applied")

    def expire(self, now_ns: int, timeout_s: float) -> None:
        """Applied frames no delta named within ``timeout_s`` of their result: applied, latency unknown."""
        limit_ns = now_ns - int(timeout_s * 1e9)
        for record in [r for r in self.pending.values() if r.result == "applied" and r.result_ns < limit_ns]:
            self.counters["delta_missing"] += 1
            self.finish(record, "applied")

    def abandon(self, reason: str) -> None:
        """Every outstanding frame gets its record: unanswered ones are lost, applied ones keep no latency."""
        for record in list(self.pending.values()):
            if record.result is None:
                self.finish(record, "lost", reason)
            else:
                self.finish(record, "applied")

    # -- state ----------------------------------------------------------------------------------------------

    def in_flight(self) -> int:
        """Uploaded frames whose ``Result`` has not come."""
        return sum(1 for r in self.pending.values() if r.result is None)

    def oldest_unanswered(self) -> FrameRecord | None:
        return next((r for r in self.pending.values() if r.result is None), None)

    def finish(self, record: FrameRecord, status: str, reason: str | None = None) -> None:
        """The frame's fate is known: write its one record."""
        self.pending.pop(record.frame_id, None)
        self.counters[status] += 1
        if record.y is not None:
            self.y_last = record.y
        if record.mode is not None:
            self.counters[f"mode_{record.mode}"] += 1
        if record.latency_ms is not None and record.mode is not None:
            self.latencies_ms[record.mode].append(record.latency_ms)
            if record.mode == "edge":
                self.latency_ms_last = record.latency_ms
        if self.sink is not None:
            self.sink(record.to_json(self.vehicle_id, status, reason))


SHOWN = ("frames", "mode_edge", "mode_local", "applied", "dropped", "lost", "local", "skipped", "uploaded_bytes")


def summary(prog: str, vehicle_id: str, counters: dict, latencies_ms: dict[str, list[float]]) -> str:
    """The one line the daemon prints at exit: frames by fate, latency percentiles, then every other non-zero
    counter (the link's, the sync's, the data plane's and the local map's)."""
    c = collections.Counter(counters)

    def pct(values: list[float]) -> str:
        if not values:
            return "n=0"
        p50, p95 = np.percentile(values, [50, 95])
        return f"p50 {p50:.1f} ms p95 {p95:.1f} ms (n={len(values)})"

    taken = c["mode_edge"] + c["mode_local"] + c["skipped"]
    extra = ", ".join(f"{k}={v}" for k, v in sorted(c.items()) if v and k not in SHOWN)
    return (f"{prog} {vehicle_id}: {taken} frames (edge {c['mode_edge']}, local {c['mode_local']}, "
            f"skipped {c['skipped']}); applied {c['applied']}, dropped {c['dropped']}, lost {c['lost']}; "
            f"latency edge {pct(latencies_ms['edge'])}, local {pct(latencies_ms['local'])}; "
            f"uploaded {c['uploaded_bytes'] / 1e3:.1f} kB" + (f"; {extra}" if extra else ""))
