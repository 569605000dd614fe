"""The replica sync without sockets: deltas in order, gaps, epochs, buffering while a snapshot is awaited, the
heartbeat version check; and (issue 25) after every resynchronisation the replica equals the edge's map, with a
real ``LiveMap`` as the edge and every message through the real wire encoder and decoder."""

from __future__ import annotations

import collections

import numpy as np
import pytest

from livemap import wire
from livemap.map import FEATURE_LATENT, Delta, FrameObservations, LiveMap, LocalMapReplica, ObjectState, Snapshot
from vehicle_agent.link import RETRY_S
from vehicle_agent.sync import ReplicaSync


def state(obj_id: int, x: float) -> ObjectState:
    return ObjectState(obj_id, 2, (x, 0.0, 0.0), (0.0, 0.0, 0.0), 0.9, 0.0, 1.0, ("cav_1",), 1)


def delta(version: int, *changed: ObjectState, removed: tuple[int, ...] = ()) -> Delta:
    return Delta(version, 0.1 * version, (f"cav_1:{version}",), tuple(changed), removed)


def dmsg(version: int, epoch: str, *changed: ObjectState, removed: tuple[int, ...] = ()) -> wire.DeltaMessage:
    return wire.DeltaMessage(delta(version, *changed, removed=removed), 0, epoch)


def smsg(version: int, epoch: str, *objects: ObjectState, seq: int = 1) -> wire.SnapshotMessage:
    return wire.SnapshotMessage(Snapshot(version, 0.1 * version, tuple(objects), {}), 0, epoch, seq)


def make_sync() -> tuple[ReplicaSync, collections.Counter]:
    counters = collections.Counter()
    return ReplicaSync(LocalMapReplica(), "cav_0", edge_timeout_s=1.0, counters=counters), counters


def positions(sync: ReplicaSync) -> dict[int, float]:
    return {i: s.position_m[0] for i, s in sorted(sync.replica.states.items())}


def synced(epoch: str = "e1", version: int = 4) -> tuple[ReplicaSync, collections.Counter]:
    sync, counters = make_sync()
    sync.request()
    assert sync.on_snapshot(smsg(version, epoch, state(1, 1.0)), arrival_ns=5) == (True, None)
    counters.clear()
    return sync, counters


def test_deltas_buffered_while_the_first_snapshot_is_awaited_then_the_newer_ones_applied():
    sync, counters = make_sync()
    assert sync.request() == wire.SnapshotRequest("cav_0", 1) and sync.pending
    for v in (1, 2, 3, 4):
        assert sync.on_delta(dmsg(v, "e1", state(v, float(v)))) is None
    assert (counters["deltas_buffered"], counters["deltas_applied"], sync.replica.version) == (4, 0, 0)
    loaded, again = sync.on_snapshot(smsg(2, "e1", state(1, 1.0), state(2, 2.0)), arrival_ns=123)
    assert (loaded, again, sync.pending, sync.epoch, sync.loaded_ns) == (True, None, False, "e1", 123)
    assert sync.replica.version == 4 and positions(sync) == {1: 1.0, 2: 2.0, 3: 3.0, 4: 4.0}
    assert (counters["snapshots_loaded"], counters["deltas_applied"], counters["gaps"]) == (1, 2, 0)
    assert len(sync.buffered) == 0


def test_in_order_deltas_apply_and_old_ones_are_ignored():
    sync, counters = synced(version=4)
    assert sync.on_delta(dmsg(5, "e1", state(1, 1.5))) is None
    assert sync.on_delta(dmsg(3, "e1", state(1, 9.0))) is None  # older than the replica: nothing changes
    assert sync.on_delta(dmsg(6, "e1", removed=(1,))) is None
    assert sync.replica.version == 6 and positions(sync) == {}
    assert counters["deltas_applied"] == 3 and counters["gaps"] == 0


def test_a_gap_asks_for_a_snapshot_and_the_deltas_after_it_are_applied_on_top():
    sync, counters = synced(version=4)
    request = sync.on_delta(dmsg(6, "e1", state(6, 6.0)))  # 5 never came
    assert request == wire.SnapshotRequest("cav_0", 2) and sync.pending
    assert sync.on_delta(dmsg(7, "e1", state(7, 7.0))) is None  # one request outstanding at a time
    assert (counters["gaps"], counters["deltas_buffered"], sync.replica.version) == (1, 2, 4)
    assert sync.on_snapshot(smsg(6, "e1", state(1, 1.0), state(5, 5.0), state(6, 6.0), seq=2), 9) == (True, None)
    assert sync.replica.version == 7 and positions(sync) == {1: 1.0, 5: 5.0, 6: 6.0, 7: 7.0}
    assert counters["deltas_applied"] == 1  # only 7: 6 is in the snapshot


def test_a_gap_among_the_buffered_deltas_asks_again_and_keeps_them():
    sync, counters = synced(version=4)
    sync.on_delta(dmsg(6, "e1"))
    sync.on_delta(dmsg(8, "e1", state(8, 8.0)))
    loaded, again = sync.on_snapshot(smsg(5, "e1", state(1, 1.0)), 9)  # 6 applies, 7 is missing
    assert loaded and again == wire.SnapshotRequest("cav_0", 3) and sync.pending
    assert sync.replica.version == 6 and [d.version for _, d in sync.buffered] == [8]
    assert counters["gaps"] == 2 and counters["deltas_applied"] == 1


def test_a_new_epoch_in_a_delta_resynchronises_and_old_epoch_deltas_are_discarded():
    sync, counters = synced("e1", version=4)
    assert sync.on_delta(dmsg(1, "e2", state(20, 20.0))) == wire.SnapshotRequest("cav_0", 2)
    sync.on_delta(dmsg(5, "e1", state(5, 5.0)))  # a straggler of the old edge
    sync.on_delta(dmsg(2, "e2", state(21, 21.0)))
    assert counters["epoch_changes"] == 1 and counters["gaps"] == 0
    assert sync.on_snapshot(smsg(1, "e2", state(20, 20.0), seq=2), 9) == (True, None)
    assert (sync.epoch, sync.replica.version, positions(sync)) == ("e2", 2, {20: 20.0, 21: 21.0})


def test_an_answer_naming_a_new_epoch_resynchronises_once():
    sync, counters = synced("e1")
    assert sync.on_edge_epoch(None) is None and sync.on_edge_epoch("e1") is None
    assert sync.on_edge_epoch("e2") == wire.SnapshotRequest("cav_0", 2)
    assert sync.on_edge_epoch("e2") is None  # already awaiting a snapshot
    assert counters["epoch_changes"] == 1
    fresh, _ = make_sync()
    assert fresh.on_edge_epoch("e9") is None  # no replica yet: the link's first snapshot is asked for anyway


def test_a_snapshot_nobody_asked_for_is_counted_and_ignored():
    sync, counters = synced(version=4)
    assert sync.on_snapshot(smsg(9, "e1", state(9, 9.0)), 9) == (False, None)
    assert sync.replica.version == 4 and positions(sync) == {1: 1.0}
    assert counters["snapshots_unrequested"] == 1


def test_the_heartbeat_check_catches_deltas_missed_while_the_edge_was_quiet():
    sync, counters = synced("e1", version=4)
    hb = lambda v, e="e1": wire.Heartbeat(1, epoch=e, version=v)  # noqa: E731
    assert sync.on_heartbeat(hb(6), up=True) is None and sync.edge_version_heard == 6
    sync.on_delta(dmsg(5, "e1"))
    sync.on_delta(dmsg(6, "e1"))
    assert sync.on_heartbeat(hb(6), up=True) is None and sync.edge_version_heard is None  # caught up
    assert sync.on_heartbeat(hb(8), up=True) is None and sync.edge_version_heard == 8
    assert sync.on_heartbeat(hb(8), up=True) == wire.SnapshotRequest("cav_0", 2)  # still at 6: 7, 8 missed
    assert counters["gaps"] == 1 and sync.edge_version_heard is None
    # Only while up, synchronised and on the same epoch.
    sync2, _ = synced("e1", version=4)
    assert sync2.on_heartbeat(hb(6), up=False) is None and sync2.edge_version_heard is None
    assert sync2.on_heartbeat(hb(6, "e2"), up=True) is None and sync2.edge_version_heard is None


def test_requests_are_retried_after_edge_timeout_s_or_sooner_when_unsent_and_reset_forgets():
    sync, counters = make_sync()
    sync.request()
    sync.request_sent(True, 10.0)
    assert sync.retry_due(10.99) is None
    assert sync.retry_due(11.0) == wire.SnapshotRequest("cav_0", 2)
    sync.request_sent(False, 11.0)
    assert sync.next_request_s == pytest.approx(11.0 + RETRY_S) and counters["snapshot_requests"] == 1
    sync.on_delta(dmsg(1, "e1"))
    sync.reset()
    assert not sync.pending and len(sync.buffered) == 0 and sync.retry_due(1e9) is None


def test_covers_needs_the_same_epoch_a_reached_version_and_no_pending_snapshot():
    sync, _ = synced("e1", version=4)
    assert sync.covers(4, "e1") and sync.covers(3, "e1")
    assert not sync.covers(5, "e1") and not sync.covers(4, "e2") and not sync.covers(None, "e1")
    sync.request()
    assert not sync.covers(4, "e1")


# ---------------------------------------------------- issue 25: after a resynchronisation, the edge's map


LATENT_DIM = 8
# Four objects 12 m apart (classes car, person, car, bicycle) moving at known velocities; the bicycle is last
# seen at t = 1.2 s.
OBJECTS = [(2, (0.0, 0.0), (5.0, 0.0)), (0, (12.0, 3.0), (0.0, 1.2)), (2, (24.0, -4.0), (-3.0, 2.0)),
           (1, (36.0, 6.0), (0.0, -4.0))]


class Edge:
    """The edge's map side: a real ``LiveMap`` fed observations, its deltas and snapshots through the wire."""

    def __init__(self, epoch: str, seed: int = 0):
        self.live = LiveMap(None, FEATURE_LATENT, LATENT_DIM)
        self.epoch = epoch
        rng = np.random.default_rng(seed)
        self.looks = rng.normal(size=(len(OBJECTS), LATENT_DIM)).astype(np.float32)
        self.rng = rng

    def observations(self, k: int) -> FrameObservations:
        t_s = 0.2 * k
        seen = [i for i in range(len(OBJECTS)) if i != k % 3 and not (i == 3 and t_s > 1.3)]
        cls = np.array([OBJECTS[i][0] for i in seen], np.int32)
        pos = np.array([[OBJECTS[i][1][0] + OBJECTS[i][2][0] * t_s, OBJECTS[i][1][1] + OBJECTS[i][2][1] * t_s, 0.8]
                        for i in seen], np.float32) + self.rng.normal(0, 0.05, (len(seen), 3)).astype(np.float32)
        feats = self.looks[seen] + self.rng.normal(0, 0.05, (len(seen), LATENT_DIM)).astype(np.float32)
        return FrameObservations(f"cav_1:{k}", "cav_1", t_s, cls, pos, np.full(len(seen), 0.8, np.float32), feats)

    def frame(self, k: int) -> wire.DeltaMessage:
        delta = self.live.apply(self.observations(k))
        return wire.decode(wire.encode(wire.DeltaMessage(delta, LATENT_DIM, self.epoch)))

    def snapshot(self, request: wire.SnapshotRequest) -> wire.SnapshotMessage:
        msg = wire.SnapshotMessage(self.live.snapshot(), LATENT_DIM, self.epoch, request.seq)
        return wire.decode(wire.encode(msg))


def assert_replica_is_the_edge_map(replica: LocalMapReplica, edge: Edge) -> None:
    live = edge.live
    objects = {s.id: s for s in live.objects()}
    assert replica.version == live.version
    assert sorted(replica.states) == sorted(objects) and objects
    for obj_id, s in objects.items():
        r = replica.states[obj_id]
        assert (r.cls, r.position_m, r.velocity_mps, r.vehicles, r.observations, r.last_seen_s) == \
            (s.cls, s.position_m, s.velocity_mps, s.vehicles, s.observations, s.last_seen_s), obj_id
    # And the replica matches as the edge does (what y = 4's proposals rest on): positions, classes, features.
    k = round(live.time_s / 0.2) + 1
    obs = edge.observations(k)
    assert replica.match(obs).object_ids == live.match(obs).object_ids
    assert sum(i is not None for i in live.match(obs).object_ids) >= 2  # the probe does match existing objects


def test_after_a_gap_the_replica_is_the_edge_map():
    edge = Edge("e1")
    sync, counters = make_sync()
    first = sync.request()
    for k in range(3):
        assert sync.on_delta(edge.frame(k)) is None  # buffered: the first snapshot is awaited
    assert sync.on_snapshot(edge.snapshot(first), 1)[0]
    assert_replica_is_the_edge_map(sync.replica, edge)
    for k in range(3, 6):
        sync.on_delta(edge.frame(k))
    assert_replica_is_the_edge_map(sync.replica, edge)
    edge.frame(6)  # lost on the way
    request = sync.on_delta(edge.frame(7))
    assert request == wire.SnapshotRequest("cav_0", 2) and counters["gaps"] == 1
    sync.on_delta(edge.frame(8))  # arrives before the snapshot, which is taken after 9
    edge_9 = edge.frame(9)
    snapshot = edge.snapshot(request)
    sync.on_delta(edge.frame(10))  # published after the snapshot was taken, arrives before it
    assert sync.on_snapshot(snapshot, 2) == (True, None)
    assert_replica_is_the_edge_map(sync.replica, edge)  # the snapshot at 9, then 10 from the buffer
    sync.on_delta(edge_9)  # the late copy of 9 changes nothing
    bicycle = [i for i, s in sync.replica.states.items() if s.cls == 1]
    assert len(bicycle) == 1
    removed = []
    for k in range(11, 14):  # the bicycle, last seen at 1.2 s, expires at 2.4 s (ttl 1 s): deltas with removals
        msg = edge.frame(k)
        removed += msg.delta.removed
        assert sync.on_delta(msg) is None
    assert removed == bicycle and bicycle[0] not in sync.replica.states
    assert counters["gaps"] == 1 and counters["snapshots_loaded"] == 2
    assert_replica_is_the_edge_map(sync.replica, edge)


def test_after_an_edge_restart_the_replica_is_the_new_edge_map():
    old = Edge("e1")
    sync, counters = make_sync()
    request = sync.request()
    sync.on_snapshot(old.snapshot(request), 1)
    for k in range(6):
        sync.on_delta(old.frame(k))
    assert_replica_is_the_edge_map(sync.replica, old)
    new = Edge("e2", seed=5)  # restarted: a new epoch, an empty map, versions from 1 again
    for k in range(6, 8):
        new.frame(k)  # deltas of the new edge this vehicle missed
    request = sync.on_delta(new.frame(8))
    assert request == wire.SnapshotRequest("cav_0", 2) and counters["epoch_changes"] == 1
    sync.on_delta(old.frame(6))  # a straggler of the old edge
    snapshot = new.snapshot(request)
    sync.on_delta(new.frame(9))
    assert sync.on_snapshot(snapshot, 2) == (True, None)
    assert sync.epoch == "e2"
    assert_replica_is_the_edge_map(sync.replica, new)
    assert not set(sync.replica.states) - {s.id for s in new.live.objects()}  # nothing left of the old map
