"""Hardening of what reaches the map (issue 21, docs/design.md "Hardening"), without sockets: the map owner with
its own stages (y = 3 and 4 uploads need no worker), the plausibility checks, trust, the map's bounds, y = 4
proposals within the gate, chunked snapshots and the snapshot server's cache and rate limit.

Each test names the defect it guards against; each failed on the code before the fix."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge_server.owner import MapOwner, Reply
from edge_server.snapshots import SnapshotServer
from edge_server.stats import Stats
from livemap import wire
from livemap.config import EdgeConfig, EdgeLimitsConfig, MapConfig
from livemap.map import FrameObservations, LiveMap, LocalMapReplica
from livemap.pipeline import DataPlane, Intermediate
from livemap.trust import AGREED, DISPUTED, OUTVOTED, judge
from vehicle_agent.sync import ReplicaSync

CAR, PERSON = 2, 0
EPOCH = "e" * 16


class NoWorkers:
    def least_loaded(self):
        return None

    def submit(self, *args) -> bool:
        raise AssertionError("y >= 3 needs no worker")


def y3(vehicle: str, index: int, t_s: float, positions, cls: int = CAR, proposals=None, version=None) -> wire.Upload:
    """A vehicle's upload at y = 3 (or 4 with ``proposals``): its detections already in world metres."""
    pos = np.asarray(positions, np.float32).reshape(-1, 3)
    n = len(pos)
    header = {"frame_id": f"{vehicle}:{index}", "vehicle_id": vehicle, "index": index, "t_s": t_s,
              "y": 3 if proposals is None else 4, "invalid_depth": 0}
    arrays = {"boxes": np.tile(np.array([[1, 1, 5, 5]], np.float32), (n, 1)), "class_ids": np.full(n, cls, np.int32),
              "confidences": np.full(n, 0.9, np.float32), "positions": pos}
    if proposals is not None:
        header["proposals_version"] = version
        arrays["proposals"] = np.array([-1 if p is None else p for p in proposals], np.int64)
    # through the wire, as the edge gets it
    return wire.decode(wire.encode(wire.Upload(index, Intermediate(header, arrays), pose_m=(0.0, 0.0, 0.0))))


def owner(**config) -> MapOwner:
    return MapOwner(EdgeConfig(**config), DataPlane(lambda acq: None), EPOCH, Stats(EPOCH, now_s=0.0))


def feed(o: MapOwner, msg: wire.Upload, now: float = 0.0) -> list:
    out = o.upload(msg.vehicle_id.encode(), msg.vehicle_id, msg, now)
    return out + o.step(now, NoWorkers())


def results(out) -> list[tuple[str, str, str | None]]:
    return [(r.record.frame_id, r.record.status, r.record.reason) for r in out if isinstance(r, Reply)]


# --------------------------------------------------------------------------------------- poisoning


def test_a_position_outside_the_map_area_is_rejected_counted_and_never_published():
    o = owner()
    out = feed(o, y3("v0", 1, 0.1, [[10.0, 0.0, 0.0], [3.4e38, 0.0, 0.0]]))
    assert results(out) == [("v0:1", "applied", None)]
    delta = next(r for r in out if isinstance(r, wire.DeltaMessage)).delta
    assert [s.position_m for s in delta.changed] == [(10.0, 0.0, 0.0)]  # the row at 3.4e38 m left out
    s = o.stats.as_dict(now_s=0.0)
    assert s["objects_rejected"] == {"outside_area": 1}
    assert s["vehicles"]["v0"]["rejected"] == {"outside_area": 1}
    assert s["vehicles"]["v0"]["trust"] == pytest.approx(1.0 - 0.05)  # one rejection, trust_rate 0.05


def test_an_object_beyond_the_vehicles_range_of_its_pose_is_rejected():
    o = owner()
    out = feed(o, y3("v0", 1, 0.1, [[79.0, 0.0, 0.0], [0.0, 81.0, 0.0]]))  # max_range_m 80 from the pose (0, 0, 0)
    assert [s.position_m for s in next(r for r in out if isinstance(r, wire.DeltaMessage)).delta.changed] == \
        [(79.0, 0.0, 0.0)]
    assert o.stats.as_dict(now_s=0.0)["vehicles"]["v0"]["rejected"] == {"out_of_coverage": 1}


def test_a_frame_from_the_future_neither_moves_time_nor_wipes_the_map():
    o = owner()
    feed(o, y3("v0", 1, 10.0, [[5.0, 0.0, 0.0], [0.0, 5.0, 0.0]]))
    out = feed(o, y3("v1", 2, 1e9, [[1.0, 1.0, 0.0]]))
    assert results(out) == [("v1:2", "dropped", "future_timestamp")]
    assert (o.live.time_s, len(o.live), o.live.version) == (10.0, 2, 1)
    # 1 s later (in map time) the honest frame still finds both objects; its own is matched, nothing expired
    out = feed(o, y3("v0", 3, 10.5, [[5.0, 0.0, 0.0]]))
    delta = next(r for r in out if isinstance(r, wire.DeltaMessage)).delta
    assert delta.removed == () and [s.id for s in delta.changed] == [1] and len(o.live) == 2
    s = o.stats.as_dict(now_s=0.0)
    assert s["frames_dropped"] == {"future_timestamp": 1} and s["vehicles"]["v1"]["rejected"] == {"future_timestamp": 1}
    # the window: 10 s past the map's time (10.5 s), plus the time the edge's clock ran since it last moved
    assert results(feed(o, y3("v0", 4, 20.6, [[5.0, 0.0, 0.0]]))) == [("v0:4", "dropped", "future_timestamp")]
    assert results(feed(o, y3("v0", 5, 20.4, [[5.0, 0.0, 0.0]]))) == [("v0:5", "applied", None)]
    assert o.live.time_s == 20.4
    # a map quiet for 30 s of the edge's clock takes frames up to 40 s ahead of its time
    assert results(feed(o, y3("v0", 6, 60.3, [[5.0, 0.0, 0.0]]), now=30.0)) == [("v0:6", "applied", None)]


def feed_wall(o: MapOwner, msg: wire.Upload, now_unix: float) -> list:
    """As the daemon does: the edge's monotonic clock (here 1000 s behind its wall clock) and its wall clock."""
    now = now_unix - 1000.0
    out = o.upload(msg.vehicle_id.encode(), msg.vehicle_id, msg, now, now_unix=now_unix)
    return out + o.step(now, NoWorkers())


def test_a_future_stamped_first_frame_does_not_start_the_map_in_the_future():
    o = owner()
    # the first frame sets the map's time: stamped a day ahead of the edge's wall clock, it is refused on receipt
    out = feed_wall(o, y3("v1", 1, 2000.0 + 86400.0, [[1.0, 1.0, 0.0]]), now_unix=2000.0)
    assert results(out) == [("v1:1", "dropped", "frame_time_future")]
    assert (o.live.time_s, len(o.live), o.live.version) == (-math.inf, 0, 0)
    # the tolerance (clock_tolerance_s, 1 s): 0.9 s ahead is taken, 1.1 s is not
    assert results(feed_wall(o, y3("v1", 2, 2001.1, [[1.0, 1.0, 0.0]]), now_unix=2000.0)) == \
        [("v1:2", "dropped", "frame_time_future")]
    assert results(feed_wall(o, y3("v0", 3, 1999.5, [[5.0, 0.0, 0.0]]), now_unix=2000.0)) == [("v0:3", "applied", None)]
    assert o.live.time_s == 1999.5
    s = o.stats.as_dict(now_s=0.0)
    assert s["frames_dropped"] == {"frame_time_future": 2}
    assert s["vehicles"]["v1"]["rejected"] == {"frame_time_future": 2}
    assert s["vehicles"]["v1"]["trust"] == pytest.approx(0.95 ** 2)


def test_frames_each_a_window_ahead_cannot_step_the_map_s_time_past_the_edge_s_clock():
    o = owner()
    feed_wall(o, y3("v0", 1, 2000.0, [[5.0, 0.0, 0.0]]), now_unix=2000.0)
    # each frame 10 s (future_window_s) past the last, 0.1 s of the edge's clock apart: before, each moved the map's
    # time by the window and the first expired v0's object; now each is refused, the map's time stays
    for k in range(1, 6):
        out = feed_wall(o, y3("v1", 1 + k, 2000.0 + 10.0 * k, [[1.0, 1.0, 0.0]]), now_unix=2000.0 + 0.1 * k)
        assert results(out) == [(f"v1:{1 + k}", "dropped", "frame_time_future")]
    assert (o.live.time_s, len(o.live), o.live.version) == (2000.0, 1, 1)
    # within the tolerance (0.9 s ahead of the edge's clock at 2000.5): applied, but the map's time and expiry
    # run on the edge's clock (2000.5), so v0's object seen at 2000.0 (ttl_s 1.0) stays
    out = feed_wall(o, y3("v1", 9, 2001.4, [[1.0, 1.0, 0.0]]), now_unix=2000.5)
    delta = next(r for r in out if isinstance(r, wire.DeltaMessage)).delta
    assert results(out) == [("v1:9", "applied", None)] and delta.removed == () and len(o.live) == 2
    assert o.live.time_s == 2000.5
    assert o.stats.as_dict(now_s=0.0)["frames_dropped"] == {"frame_time_future": 5}


def test_a_proposal_outside_the_matching_gate_is_rematched_and_moves_nothing():
    o = owner()
    feed(o, y3("v0", 1, 0.1, [[10.0, 0.0, 0.0]]))
    # v1 names object 1 for a detection 40 m from it (the gate for a car: 2 m): re-matched, a new object
    out = feed(o, y3("v1", 2, 0.2, [[10.0, 40.0, 0.0]], proposals=[1], version=o.live.version))
    delta = next(r for r in out if isinstance(r, wire.DeltaMessage)).delta
    assert [(s.id, s.position_m) for s in delta.changed] == [(2, (10.0, 40.0, 0.0))]
    assert o.live.store.pos[o.live.store.slot_of[1]].tolist() == [10.0, 0.0, 0.0]
    assert (o.live.counters["proposals_outside_gate"], o.live.counters["proposals_rematched"],
            o.live.counters["proposals_accepted"]) == (1, 1, 0)
    # one within the gate is taken as it is
    out = feed(o, y3("v1", 3, 0.3, [[10.5, 0.0, 0.0]], proposals=[1], version=o.live.version))
    assert o.live.counters["proposals_accepted"] == 1
    assert [s.id for s in next(r for r in out if isinstance(r, wire.DeltaMessage)).delta.changed] == [1]


def test_a_velocity_is_clamped_to_what_its_class_can_do():
    live = LiveMap(MapConfig())
    for k in range(4):  # a "person" jumping 5 m every 0.1 s (50 m/s), each view matched by proposals
        obs = FrameObservations(f"f{k}", "v0", 0.1 * k, np.array([PERSON]), np.array([[1.5 * k, 0.0, 0.0]]),
                                np.array([0.9], np.float32))
        live.apply(obs, [None] if k == 0 else [1], live.version)
    (state,) = live.objects()
    assert state.velocity_mps == pytest.approx((12.0, 0.0, 0.0))  # person: 12 m/s (the fit: 15 m/s)
    assert live.counters["velocities_clamped"] == 2  # from the third view on: the history spans 0.15 s


def car_view(vehicle: str, k: int, x: float) -> FrameObservations:
    return FrameObservations(f"{vehicle}:{k}", vehicle, 0.01 * k, np.array([CAR]), np.array([[x, 0.0, 0.0]]),
                             np.array([0.9], np.float32))


def _b_off_by_1_5_m_among_a_and_c(**config) -> LiveMap:
    """a at 0 m, then 21 rounds of b at 1.5 m, c at 0 m and (after the first) a at 0 m, one car."""
    live = LiveMap(MapConfig(combine_window_s=1.0, trust_agree_m=1.0, **config))
    live.apply(car_view("a", 0, 0.0))
    for k in range(0, 21):
        live.apply(car_view("b", 3 * k + 1, 1.5), [1], live.version)
        live.apply(car_view("c", 3 * k + 2, 0.0), [1], live.version)
        if k:
            live.apply(car_view("a", 3 * k + 3, 0.0), [1], live.version)
    return live


def test_trust_falls_for_a_vehicle_two_agreeing_others_contradict_and_lowers_its_weight():
    # b 1.5 m off (within the gate; agreeing: within 1 m): alone with a, a 1-1 dispute; once c sides with a, b is
    # outvoted at each of its views and a and c agree at each of theirs
    live = _b_off_by_1_5_m_among_a_and_c()
    assert live.trust["b"] == pytest.approx(0.95 ** 20)
    assert live.trust_of("a") == 1.0 and live.trust_of("c") == 1.0
    assert (live.counters["views_disputed"], live.counters["views_disagreeing"], live.counters["views_agreeing"]) \
        == (1, 20, 41)
    assert len(live) == 1
    # a and c agree (within map.consensus_m, 1 m) and b's views lie 1.5 m from them: b's are not combined, the
    # object sits at a's and c's 0 m (20 views of b's named it without moving it)
    (state,) = live.objects()
    assert state.position_m[0] == pytest.approx(0.0, abs=1e-6) and live.counters["views_not_combined"] == 20
    # With a looser consensus (2 m) b's views are combined, weighed 0.9 x trust (eq. 6): near 0 m, not at their
    # 0.5 m mean
    live = _b_off_by_1_5_m_among_a_and_c(consensus_m=2.0)
    (state,) = live.objects()
    tb = 0.95 ** 20
    assert state.position_m[0] == pytest.approx(1.5 * tb / (2.0 + tb), abs=0.02)
    assert live.counters["views_not_combined"] == 0


def test_two_vehicles_that_disagree_with_no_third_leave_both_trusts_as_they_were():
    live = LiveMap(MapConfig(combine_window_s=1.0, trust_agree_m=1.0))
    live.apply(car_view("a", 0, 0.0))
    for k in range(1, 21):  # before: both lost trust alike (a to 0.95 ** 20 as well as b)
        live.apply(car_view("b", 2 * k, 1.5), [1], live.version)
        live.apply(car_view("a", 2 * k + 1, 0.0), [1], live.version)
    assert live.trust_of("a") == 1.0 and live.trust_of("b") == 1.0
    assert (live.counters["views_disputed"], live.counters["views_disagreeing"], live.counters["views_agreeing"]) \
        == (40, 0, 0)
    (state,) = live.objects()
    assert state.position_m[0] == pytest.approx(0.75, abs=0.02)  # equal weights: the midpoint


def test_the_majority_judgement_by_hand():
    far, near = (3.0, 0.0, 0.0), (0.5, 0.0, 0.0)
    me = (0.0, 0.0, 0.0)
    assert judge(me, [near], 1.0) == AGREED  # nobody contradicts it
    assert judge(me, [far], 1.0) == DISPUTED  # 1-1
    assert judge(me, [far, far], 1.0) == OUTVOTED  # two agreeing others contradict it
    assert judge(me, [near, far], 1.0) == AGREED  # 2-1 its way
    assert judge(me, [far, (-3.0, 0.0, 0.0)], 1.0) == DISPUTED  # three apart: no majority, no one to blame
    assert judge(me, [near, far, far, (3.5, 0.0, 0.0)], 1.0) == OUTVOTED  # 2 against 3


def test_trust_is_visible_in_stats():
    o = owner()
    feed(o, y3("v0", 1, 0.1, [[10.0, 0.0, 0.0]]))
    o.live.observe_trust("v0", agreed=False)
    feed(o, y3("v0", 2, 0.2, [[10.0, 0.0, 0.0]]))
    assert o.stats.as_dict(now_s=0.0)["vehicles"]["v0"]["trust"] == 0.95


# -------------------------------------------------------------------------------------- bounds


def test_the_map_sheds_the_oldest_unconfirmed_objects_first_past_its_bound():
    live = LiveMap(MapConfig(max_objects=100, report_min_observations=2))
    # object 1 confirmed (two views), then 100 single views: 101 objects > 100
    for k in range(2):
        live.apply(FrameObservations(f"c{k}", "v0", 0.0, np.array([CAR]), np.array([[0.0, 0.0, 0.0]]),
                                     np.array([0.9], np.float32)), [None] if k == 0 else [1], live.version)
    xs = np.arange(1, 101) * 10.0
    delta = None
    for i, x in enumerate(xs):
        delta = live.apply(FrameObservations(f"u{i}", "v0", 0.001 * i, np.array([CAR]), np.array([[x, 0.0, 0.0]]),
                                             np.array([0.9], np.float32)))
    # past 100: the oldest unconfirmed (object 2, then 3: a hundredth of the bound more) go; the confirmed stays
    assert delta.removed == (2, 3) and len(live) == 99 and 1 in live._prov
    assert live.counters["objects_shed"] == 2


def test_a_cell_of_the_map_is_bounded_too():
    live = LiveMap(MapConfig(max_objects_per_cell=10, cell_m=100.0))
    pos = np.array([[x, 0.0, 0.0] for x in np.arange(12) * 5.0])  # 12 objects in the cell (0, 0)
    delta = live.apply(FrameObservations("f", "v0", 0.0, np.full(12, CAR), pos, np.full(12, 0.9, np.float32)))
    # one frame's own objects are never shed: the bound holds from the next frame on
    assert len(live) == 12 and delta.removed == ()
    delta = live.apply(FrameObservations("g", "v0", 0.1, np.array([CAR]), np.array([[500.0, 0.0, 0.0]]),
                                         np.array([0.9], np.float32)))
    assert len(live) == 13 and delta.removed == ()  # another cell
    delta = live.apply(FrameObservations("h", "v0", 0.2, np.array([CAR]), np.array([[80.0, 0.0, 0.0]]),
                                         np.array([0.9], np.float32)))
    assert delta.removed == (1, 2, 3) and len(live) == 11  # 13 in the cell -> 10


def _big_map(n: int) -> LiveMap:
    live = LiveMap(MapConfig())
    side = int(math.ceil(math.sqrt(n)))
    grid = np.array([[10.0 * (i % side), 10.0 * (i // side), 0.0] for i in range(n)])
    for start in range(0, n, 1000):
        part = grid[start:start + 1000]
        live.apply(FrameObservations(f"f{start}", f"v{start % 7}", 0.0, np.full(len(part), CAR), part,
                                     np.full(len(part), 0.9, np.float32)))
    return live


def test_a_snapshot_of_50000_objects_goes_in_chunks_and_a_vehicle_loads_it():
    live = _big_map(50_000)
    server = SnapshotServer(EdgeLimitsConfig(), 0, EPOCH)
    messages = server.serve(b"v9", 4, live, 0.0)
    assert len(messages) == 25  # 2,000 objects per chunk
    sync = ReplicaSync(LocalMapReplica(MapConfig()), "v9", 3.0, __import__("collections").Counter())
    sync.request()
    loaded = []
    for frames in messages[::-1]:  # in any order
        msg = wire.decode(frames, expect=(wire.SnapshotMessage,))
        assert len(frames[2]) < 2048 and msg.seq == 4  # the header stays small whatever the map's size
        loaded.append(sync.on_snapshot(msg, 0)[0])
    assert loaded == [False] * 24 + [True]
    assert sync.replica.version == live.version and len(sync.replica.states) == 50_000
    assert sync.replica.states[live.objects()[-1].id].vehicles == live.objects()[-1].vehicles


def test_snapshots_are_encoded_once_per_version_and_rate_limited_per_requester():
    live = _big_map(3000)
    server = SnapshotServer(EdgeLimitsConfig(snapshot_min_interval_s=0.5), 0, EPOCH)
    first = server.serve(b"a", 1, live, 0.0)
    assert server.serve(b"b", 1, live, 0.1)[0][3:] == first[0][3:] and server.builds == 1
    with pytest.raises(wire.WireError, match="snapshot_rate_limited"):
        server.serve(b"a", 2, live, 0.4)
    assert len(server.serve(b"a", 3, live, 0.5)) == 2 and server.builds == 1
    live.apply(FrameObservations("x", "v0", 0.1, np.array([CAR]), np.array([[-50.0, 0.0, 0.0]]),
                                 np.array([0.9], np.float32)))
    server.serve(b"c", 1, live, 0.6)
    assert server.builds == 2  # a new version: encoded again


# -------------------------------------------------------------------------------------- receipt


def test_a_frame_older_than_the_deadline_on_arrival_is_dropped_stale():
    o = owner(deadline_s=1.0)
    msg = y3("v0", 1, 0.1, [[10.0, 0.0, 0.0]])
    late = wire.Upload(msg.seq, msg.intermediate, sent_unix_s=1000.0, pose_m=msg.pose_m)
    out = o.upload(b"v0", "v0", late, 0.0, now_unix=1001.5)
    assert results(out) == [("v0:1", "dropped", "stale")]
    # one sent 0.4 s ago has 0.6 s left: its deadline counts from its sending
    fresh = wire.Upload(2, y3("v0", 2, 0.2, [[10.0, 0.0, 0.0]]).intermediate, sent_unix_s=1000.0)
    assert o.upload(b"v0", "v0", fresh, 50.0, now_unix=1000.4) == []
    assert o.queue.fifo[0].received_s == pytest.approx(49.6)


def test_a_vehicle_over_its_rate_is_refused_rate_limited():
    o = owner(limits={"vehicle_max_fps": 10.0, "vehicle_burst_frames": 3})
    reasons = [results(feed(o, y3("v0", k, 0.01 * k, [[10.0, 0.0, 0.0]]), now=0.0))[0][2] for k in range(5)]
    assert reasons == [None, None, None, "rate_limited", "rate_limited"]
    assert results(feed(o, y3("v0", 9, 0.09, [[10.0, 0.0, 0.0]]), now=0.1))[0][2] is None  # 0.1 s: one more token


def test_an_image_stays_compressed_on_receipt_and_its_bad_lz4_is_found_by_whoever_decodes_it():
    from livemap.codec import CodecError, decode_arrays

    h, w = 1500, 2000
    header = {"frame_id": "v0:1", "vehicle_id": "v0", "index": 1, "t_s": 0.1, "y": 0}
    arrays = {"color": np.zeros((h, w, 3), np.uint8), "depth_mm": np.zeros((h, w), np.uint16),
              "cam_to_world": np.eye(4), "intrinsics": np.array([1000.0, 1000.0, w / 2, h / 2, w, h])}
    frames = wire.encode(wire.Upload(1, Intermediate(header, arrays)))
    received = wire.decode(frames, defer=wire.DEFERRED_ARRAYS).intermediate.arrays
    assert received["color"].shape == (h, w, 3) and received["color"].strides == (0, 0, 0)  # no memory behind it
    assert received["depth_mm"].strides == (0, 0) and received["cam_to_world"].tolist() == np.eye(4).tolist()
    names = [spec[0] for spec in __import__("msgpack").unpackb(frames[2])["arrays"]]
    broken = list(frames)
    broken[3 + names.index("color")] = b"\xff" * 40
    wire.decode(broken, defer=wire.DEFERRED_ARRAYS)  # the owner takes it (shape and size are right) ...
    with pytest.raises(wire.WireError, match="^bad_lz4"):  # ... the worker, decoding it, drops it: bad_lz4
        wire.WorkerJob(1, 0.0, 1.0, tuple(broken)).upload_record()
    with pytest.raises(CodecError, match="^bad_lz4"):
        decode_arrays(broken[2:], defer=frozenset({"color"}) - {"color"})


# -------------------------------------------------------------------------------------- housekeeping


def test_stats_forget_vehicles_silent_for_a_while_and_track_a_bounded_number():
    from edge_server import stats as stats_module

    s = Stats(EPOCH, now_s=0.0)
    for k in range(5):
        s.seen(f"v{k}", float(k))
    assert s.forget_vehicles(now_s=302.0, forget_s=300.0) == ["v0", "v1"]  # v2: exactly 300 s, kept
    assert sorted(s.as_dict(now_s=302.0)["vehicles"]) == ["v2", "v3", "v4"]
    s = Stats(EPOCH, now_s=0.0)
    for k in range(stats_module.MAX_TRACKED_VEHICLES + 50):  # 10,000 identities and more: the first 10,000 kept
        s.seen(f"id{k}", 0.0)
        s.rejected("bad_header", f"id{k}")
    d = s.as_dict(now_s=0.0)
    assert len(d["vehicles"]) == stats_module.MAX_TRACKED_VEHICLES
    assert d["messages_rejected"] == {"bad_header": stats_module.MAX_TRACKED_VEHICLES + 50}


def test_rejected_messages_count_against_a_known_sender_or_one_bucket():
    s = Stats(EPOCH, now_s=0.0)
    s.rejected("truncated", "v0", track=True)  # authenticated (CURVE): tracked from its first, bad, message
    s.rejected("truncated", "v1")  # claimed (no CURVE) and never heard from validly: only the totals
    s.rejected("unenrolled", None)
    s.rejected("bad_identity", None)
    d = s.as_dict(now_s=0.0)
    assert {vid: v["rejected"] for vid, v in d["vehicles"].items()} == {"v0": {"truncated": 1}}
    assert d["messages_rejected_unattributed"] == {"unenrolled": 1, "bad_identity": 1}
    assert d["messages_rejected"] == {"truncated": 2, "unenrolled": 1, "bad_identity": 1}


def test_a_forgotten_vehicle_starts_afresh_in_rate_and_trust():
    o = owner(limits={"vehicle_max_fps": 1.0, "vehicle_burst_frames": 1})
    assert o.take_token("v0", 0.0) and not o.take_token("v0", 0.1)
    o.live.observe_trust("v0", agreed=False)
    o.forget("v0")
    assert o.take_token("v0", 0.2) and o.live.trust_of("v0") == 1.0
    o.take_token("v1", 100.0)
    o.live.observe_trust("v1", agreed=False)
    assert o.forget_idle(now=300.5, forget_s=300.0) == ["v0"]  # v1 uploaded 200.5 s ago: kept
    assert sorted(o.buckets) == ["v1"] and o.live.trust_of("v1") == 0.95


def test_nan_and_inf_rows_are_counted_per_vehicle():
    o = owner()
    out = feed(o, y3("v0", 1, 0.1, [[10.0, 0.0, 0.0], [np.nan, 0.0, 0.0], [np.inf, 1.0, 0.0]]))
    assert [s.position_m for s in next(r for r in out if isinstance(r, wire.DeltaMessage)).delta.changed] == \
        [(10.0, 0.0, 0.0)]
    s = o.stats.as_dict(now_s=0.0)
    assert s["objects_rejected"] == {"nonfinite": 2} and s["vehicles"]["v0"]["rejected"] == {"nonfinite": 2}
    assert s["vehicles"]["v0"]["trust"] == pytest.approx(0.95 ** 2)
