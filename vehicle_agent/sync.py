"""The replica sync: keeps the vehicle's ``LocalMapReplica`` equal to the edge's map.

Deltas apply in version order. A gap in the versions, a delta or an answer of a new edge epoch, or a heartbeat
showing the replica still behind the version the edge reported one heartbeat earlier, asks for a snapshot;
uploading carries on meanwhile. Deltas arriving while the snapshot is awaited are buffered, and those of its
epoch newer than the snapshot are applied after it (a gap among them asks again). While the link is DOWN deltas
are not applied (the caller does not pass them), and going down forgets the request and the buffer. A snapshot
comes in chunks (``wire.snapshot_chunks``): it is loaded once every chunk of one version has come; chunks of
another version or epoch start the collection afresh, and a missing chunk is asked for again with the whole
snapshot when the retry is due.

No clock and no socket: methods take the decoded records (and ``now_s`` where a retry is timed) and return the
``SnapshotRequest`` to send, if any; ``request_sent`` says whether it went.
"""

from __future__ import annotations

import collections
import itertools
import logging

from livemap import wire
from livemap.map import LocalMapReplica
from vehicle_agent.link import RETRY_S

log = logging.getLogger("livemap.vehicle")

MAX_BUFFERED_DELTAS = 10_000  # deltas held while a snapshot is awaited (older ones fall out: another gap)


class ReplicaSync:
    def __init__(self, replica: LocalMapReplica, vehicle_id: str, edge_timeout_s: float,
                 counters: collections.Counter, max_buffered: int = MAX_BUFFERED_DELTAS):
        self.replica, self.vehicle_id, self.edge_timeout_s = replica, vehicle_id, edge_timeout_s
        self.counters = counters
        self.epoch: str | None = None  # the edge epoch the replica's snapshot came from
        self.loaded_ns = 0  # when the replica's current snapshot arrived
        self.pending = False  # a snapshot is awaited
        self.next_request_s = 0.0  # when an unanswered (or unsent) request is repeated
        self.buffered: collections.deque = collections.deque(maxlen=max_buffered)  # (epoch, delta)
        self.edge_version_heard: int | None = None  # the edge's map version in the last heartbeat, if ahead
        self.chunks: dict[int, wire.SnapshotMessage] = {}  # the awaited snapshot's chunks so far, by index
        self._seq = itertools.count(1)

    def request(self) -> wire.SnapshotRequest:
        """Ask for a snapshot (from now on deltas are buffered)."""
        self.pending = True
        return wire.SnapshotRequest(self.vehicle_id, next(self._seq))

    def request_sent(self, ok: bool, now_s: float) -> None:
        self.counters["snapshot_requests"] += int(ok)
        self.next_request_s = now_s + (self.edge_timeout_s if ok else RETRY_S)

    def retry_due(self, now_s: float) -> wire.SnapshotRequest | None:
        """The awaited snapshot did not come within ``edge_timeout_s`` (or its request was not sent): again."""
        return self.request() if self.pending and now_s >= self.next_request_s else None

    def reset(self) -> None:
        """The edge went down: nothing is awaited, nothing buffered (a new link starts with a new snapshot)."""
        self.pending = False
        self.buffered.clear()
        self.chunks.clear()

    def covers(self, version: int | None, epoch: object) -> bool:
        """Whether the replica includes the edge's map at ``version`` of ``epoch``."""
        return not self.pending and version is not None and epoch == self.epoch and self.replica.version >= version

    # -- the edge's messages --------------------------------------------------------------------------

    def on_edge_epoch(self, epoch: str | None) -> wire.SnapshotRequest | None:
        """An answer on the upload connection names the edge's epoch: a new one means a restarted edge."""
        if epoch is not None and self.epoch is not None and epoch != self.epoch and not self.pending:
            self.counters["epoch_changes"] += 1
            log.info("edge epoch %s (replica has %s): resynchronising", epoch, self.epoch)
            return self.request()
        return None

    def on_delta(self, msg: wire.DeltaMessage) -> wire.SnapshotRequest | None:
        delta, epoch = msg.delta, msg.epoch
        request = None
        if not self.pending and epoch != self.epoch:
            self.counters["epoch_changes"] += 1
            log.info("delta of edge epoch %s (replica has %s): resynchronising", epoch, self.epoch)
            request = self.request()
        if not self.pending:
            if self.replica.apply(delta):
                self.counters["deltas_applied"] += 1
                return None
            self.counters["gaps"] += 1
            log.info("gap in the deltas (replica at %d, delta %d): snapshot requested", self.replica.version,
                     delta.version)
            request = self.request()
        self.buffered.append((epoch, delta))
        self.counters["deltas_buffered"] += 1
        return request

    def on_snapshot(self, msg: wire.SnapshotMessage, arrival_ns: int) -> tuple[bool, wire.SnapshotRequest | None]:
        """(whether it was loaded, a new request if the buffered deltas after it have a gap)."""
        epoch = msg.epoch
        if not self.pending:
            self.counters["snapshots_unrequested"] += 1
            return False, None
        if msg.chunks > 1:
            self.counters["snapshot_chunks"] += 1
            first = next(iter(self.chunks.values()), None)
            if first is not None and (first.epoch, first.snapshot.version, first.chunks) != \
                    (epoch, msg.snapshot.version, msg.chunks):
                self.chunks.clear()  # a newer snapshot (another request's answer) replaces the one being collected
            self.chunks[msg.chunk] = msg
            if len(self.chunks) < msg.chunks:
                return False, None
            snapshot = wire.merge_chunks(list(self.chunks.values()))
            self.chunks.clear()
        else:
            snapshot = msg.snapshot
        self.replica.load_snapshot(snapshot)
        self.epoch, self.pending, self.loaded_ns = epoch, False, arrival_ns
        self.counters["snapshots_loaded"] += 1
        backlog = sorted((d for e, d in self.buffered if e == epoch and d.version > snapshot.version),
                         key=lambda d: d.version)
        self.buffered.clear()
        for i, delta in enumerate(backlog):
            if not self.replica.apply(delta):
                self.counters["gaps"] += 1
                request = self.request()
                self.buffered.extend((epoch, d) for d in backlog[i:])
                return True, request
            self.counters["deltas_applied"] += 1
        return True, None

    def on_heartbeat(self, msg: wire.Heartbeat, up: bool) -> wire.SnapshotRequest | None:
        """A check that no delta went missing while the edge was quiet: the replica must have reached the version
        the edge reported one heartbeat earlier."""
        epoch, version = msg.epoch, msg.version
        if not up or self.pending or version is None or epoch != self.epoch:
            self.edge_version_heard = None
            return None
        if self.edge_version_heard is not None and self.replica.version < self.edge_version_heard:
            self.counters["gaps"] += 1
            log.info("replica at %d, the edge was at %d a heartbeat ago: snapshot requested", self.replica.version,
                     self.edge_version_heard)
            self.edge_version_heard = None
            return self.request()
        self.edge_version_heard = version if version > self.replica.version else None
        return None
