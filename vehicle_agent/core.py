"""The vehicle's logic without sockets: the link, the replica sync, the frame ledger and the control client,
wired together.

``VehicleCore`` takes decoded records with their arrival time (``on_message``) and the passing of time (``tick``)
and returns what to do: ``Send`` (a record for the upload or the snapshots connection) and ``Notify`` (a systemd
status). Whoever sends a ``Send`` reports whether it went (``sent``): a heartbeat, control or snapshot request
that found no connection is retried sooner. The frame loop asks ``local_reason`` where a frame goes and tells
the core what became of it (``uploaded``, ``local``, ``skipped``). Times are ``time.monotonic_ns()`` values.
"""

from __future__ import annotations

import collections
import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from livemap import wire
from livemap.config import VehicleConfig
from livemap.control import ChannelQuality, Chooser, EdgeChooser, Hardware, VehicleReport
from livemap.logs import fields
from livemap.map import LocalMapReplica
from vehicle_agent.control import ControlClient
from vehicle_agent.ledger import FrameLedger, FrameRecord
from vehicle_agent.link import DOWN, SYNCING, Link
from vehicle_agent.sync import ReplicaSync

log = logging.getLogger("livemap.vehicle")

UPLOAD, DELTAS, SNAPSHOTS = "upload", "deltas", "snapshots"  # the connections; a Send goes out on the 1st or 3rd

# Every counter the core keeps (the summary line prints the non-zero ones; send_failed_*, rejected_* by kind).
COUNTERS = (
    "frames", "mode_edge", "mode_local", "applied", "dropped", "lost", "local", "skipped",  # per frame
    "uploaded_bytes", "send_failed", "results_late", "delta_missing",
    "deltas", "deltas_applied", "deltas_buffered", "deltas_dropped", "gaps", "epoch_changes",
    "snapshot_requests", "snapshots_loaded", "snapshots_unrequested",
    "heartbeats_sent", "control_requests", "control_responses", "control_stale", "control_changes",
    "edge_down", "edge_up", "rejected",
)

# The records each connection takes (anything else there is an ``unexpected_type`` rejection).
EXPECTED = {UPLOAD: (wire.Result, wire.Heartbeat, wire.ControlResponse), DELTAS: (wire.DeltaMessage,),
            SNAPSHOTS: (wire.SnapshotMessage,)}


@dataclass(frozen=True)
class Send:
    channel: str  # UPLOAD or SNAPSHOTS
    record: object
    what: str  # the counter suffix when it cannot be sent (send_failed_<what>)


@dataclass(frozen=True)
class Notify:
    state: str  # e.g. "STATUS=edge up ..."


def _s(ns: int) -> float:
    return ns / 1e9


class VehicleCore:
    def __init__(self, config: VehicleConfig, replica: LocalMapReplica, now_ns: int,
                 sink: Callable[[dict], None] | None = None, chooser: Chooser | None = None,
                 hardware: Hardware | None = None, channel: Callable[[], ChannelQuality] = ChannelQuality,
                 counters: collections.Counter | None = None):
        self.config = config
        vid = config.vehicle_id
        self.counters = counters if counters is not None else collections.Counter({name: 0 for name in COUNTERS})
        self.link = Link(vid, config.heartbeat_s, config.edge_timeout_s, self.counters, _s(now_ns))
        self.sync = ReplicaSync(replica, vid, config.edge_timeout_s, self.counters)
        self.ledger = FrameLedger(vid, self.counters, sink)
        control = config.control
        self.control = ControlClient(vid, config.partition, control.interval_s, control.coverage_radius_m,
                                     chooser or EdgeChooser(), hardware or Hardware(), channel, self.counters,
                                     _s(now_ns))
        self._upload_seq = 0

    @property
    def replica(self) -> LocalMapReplica:
        return self.sync.replica

    # -- the edge's messages ---------------------------------------------------------------------------

    def on_message(self, msg, arrival_ns: int, now_ns: int, nbytes: int | None = None) -> list:
        """One decoded record from the edge. ``arrival_ns``: when it arrived (a delta's is stamped by the receiver
        thread); ``now_ns``: when it is handled (liveness counts from here); ``nbytes``: its size as it arrived."""
        if isinstance(msg, wire.DeltaMessage):
            return self._on_delta(msg, arrival_ns, now_ns, nbytes)
        if isinstance(msg, wire.SnapshotMessage):
            return self._on_snapshot(msg, arrival_ns, now_ns)
        actions = self._heard_on_upload(msg.epoch, now_ns)
        if isinstance(msg, wire.Result):
            self.ledger.on_result(msg, arrival_ns, self.sync.covers, self.sync.loaded_ns)
            if self.ledger.in_flight() == 0:  # the last offloading completed: D-HEAD decides again
                self.control.offload_done(self.report)
        elif isinstance(msg, wire.Heartbeat):
            actions += self._snapshot(self.sync.on_heartbeat(msg, self.link.up))
        elif isinstance(msg, wire.ControlResponse):
            self.control.on_response(msg, self.report)
        else:
            raise TypeError(f"{type(msg).__name__} is not a message for a vehicle")
        return actions

    def _heard_on_upload(self, epoch: str | None, now_ns: int) -> list:
        """An answer on the upload connection: the edge serves us. DOWN -> SYNCING; a new epoch -> resync."""
        if self.link.heard(_s(now_ns)):
            log.info("edge heard at %s: resynchronising (snapshot requested)", self.config.endpoints.upload,
                     extra=fields(event="edge_heard"))
            self.control.reset(_s(now_ns))
            return [Notify("STATUS=edge heard: resynchronising"), *self._snapshot(self.sync.request())]
        return self._snapshot(self.sync.on_edge_epoch(epoch))

    def _on_delta(self, msg: wire.DeltaMessage, arrival_ns: int, now_ns: int, nbytes: int | None = None) -> list:
        self.link.touch(_s(now_ns))
        self.counters["deltas"] += 1
        self.ledger.on_delta(msg.delta.frames, arrival_ns, nbytes)
        if self.link.state == DOWN:
            return []
        return self._snapshot(self.sync.on_delta(msg))

    def _on_snapshot(self, msg: wire.SnapshotMessage, arrival_ns: int, now_ns: int) -> list:
        self.link.touch(_s(now_ns))
        loaded, request = self.sync.on_snapshot(msg, arrival_ns)
        actions = self._snapshot(request)
        if not loaded:
            return actions
        self.ledger.on_snapshot(arrival_ns, self.sync.covers)  # applied frames whose delta we missed
        if not self.sync.pending and self.link.synchronised():
            log.info("edge up: epoch %s, map version %d, %d objects", msg.epoch, self.replica.version,
                     len(self.replica.states), extra=fields(event="edge_up"))
            actions.append(Notify(f"STATUS=edge up (epoch {msg.epoch}); y={self.control.y}"))
        return actions

    @staticmethod
    def _snapshot(request: wire.SnapshotRequest | None) -> list:
        return [] if request is None else [Send(SNAPSHOTS, request, "snapshot_request")]

    # -- time --------------------------------------------------------------------------------------------

    def tick(self, now_ns: int) -> list:
        """Heartbeats, control requests, liveness, snapshot retries and the results whose delta never came."""
        now_s = _s(now_ns)
        actions = []
        heartbeat = self.link.heartbeat_due(now_s)
        if heartbeat is not None:
            actions.append(Send(UPLOAD, heartbeat, "heartbeat"))
        request = self.control.due(now_s, self.report)
        if request is not None:
            actions.append(Send(UPLOAD, request, "control_request"))
        oldest = self.ledger.oldest_unanswered()
        why = self.link.expired(now_s, None if oldest is None else (oldest.frame_id, _s(oldest.sent_ns)))
        if why is not None:
            actions += self.go_down(why)
        elif self.link.state != DOWN:
            actions += self._snapshot(self.sync.retry_due(now_s))
        self.ledger.expire(now_ns, self.config.edge_timeout_s)
        return actions

    def sent(self, action: Send, ok: bool, now_ns: int) -> None:
        """Whether a ``Send`` went (False: no connection to the edge, or its queue is full)."""
        if not ok:
            self.counters["send_failed"] += 1
            self.counters[f"send_failed_{action.what}"] += 1
        record = action.record
        if isinstance(record, wire.Heartbeat):
            self.link.heartbeat_sent(ok, _s(now_ns))
        elif isinstance(record, wire.ControlRequest):
            self.control.request_sent(ok, _s(now_ns))
        elif isinstance(record, wire.SnapshotRequest):
            self.sync.request_sent(ok, _s(now_ns))

    def go_down(self, why: str) -> list:
        log.warning("edge down (%s): processing locally; %d frames in flight lost", why, self.ledger.in_flight(),
                    extra=fields(event="edge_down", reason=why))
        self.link.go_down()
        self.sync.reset()
        self.ledger.abandon("edge_down")
        return [Notify("STATUS=edge down: processing locally")]

    # -- frames ------------------------------------------------------------------------------------------

    def local_reason(self) -> str | None:
        """Why the next frame runs here (None: it goes to the edge at ``control.y``)."""
        if self.link.state == DOWN:
            return "edge_down"
        if self.link.state == SYNCING:
            return "syncing"
        if self.control.x == 0:
            return "not_scheduled"
        return None

    def has_room(self) -> bool:
        return self.ledger.in_flight() < self.config.max_in_flight

    def located(self, t_s: float, cam_to_world) -> None:
        """The vehicle's pose at ``t_s`` (a frame's, processed or skipped): where its control reports place it."""
        self.control.pose = (float(t_s), np.asarray(cam_to_world, np.float64))

    def begin_frame(self, t_s: float, cam_to_world) -> int:
        """A frame is being processed (wherever it goes): counted, and its pose is the vehicle's. Returns the
        control decision's ``x`` it is taken under (its record's)."""
        self.counters["frames"] += 1
        self.located(t_s, cam_to_world)
        return self.control.x

    def upload(self, intermediate) -> wire.Upload:
        """The next upload of this vehicle (``seq`` counts every one, sent or not)."""
        self._upload_seq += 1
        pose = self.control.pose  # the frame's (begin_frame): the edge checks its objects lie within range of it
        return wire.Upload(self._upload_seq, intermediate,
                           pose_m=None if pose is None else tuple(float(v) for v in pose[1][:3, 3]))

    def uploaded(self, upload: wire.Upload, index: int, t_s: float, size: int, start_ns: int, sent_ns: int) -> None:
        inter = upload.intermediate
        self.counters["uploaded_bytes"] += size
        self.ledger.track(FrameRecord(upload.frame_id, index, float(t_s), inter.y, "edge", start_ns, upload.seq,
                                      dict(inter.header.get("stage_ms", {})), size, sent_ns, x=1))

    def report(self) -> VehicleReport:
        ledger = self.ledger
        return self.control.report(self.counters["frames"], ledger.in_flight(), ledger.latency_ms_last,
                                   ledger.y_last)
