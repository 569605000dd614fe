"""Where appearance decides in the map (livemap.map): contested candidates inside the gate, and the
re-identification of an object that expired unseen. Hand-computed costs; 2-value latents."""

import numpy as np
import pytest

from livemap.classes import CLASS_INDEX
from livemap.config import MapConfig, MatchingConfig
from livemap.map import FEATURE_LATENT, FEATURE_NONE, FEATURE_ORB, FrameObservations, LiveMap, LocalMapReplica

PERSON, CAR = CLASS_INDEX["person"], CLASS_INDEX["car"]


def obs(t, positions, latents=None, classes=None, vehicle="v0"):
    positions = np.asarray(positions, np.float32).reshape(-1, 3)
    n = len(positions)
    classes = np.full(n, PERSON, np.int32) if classes is None else np.asarray(classes, np.int32)
    orb = latents is not None and isinstance(latents[0], np.ndarray) and latents[0].dtype == np.uint8
    features = latents if latents is None or orb else np.asarray(latents, np.float32)
    return FrameObservations(f"{vehicle}:{t}", vehicle, t, classes, positions, np.full(n, 0.9, np.float32), features)


def two_objects(decides: float, kind=FEATURE_LATENT) -> tuple[LiveMap, int, int]:
    """Objects A at x = 0 (latent (0, 0)) and B at x = 1 (latent (3, 0)), one frame, standing still."""
    config = MapConfig(matching=MatchingConfig(feature_decides_weight=decides))
    live = LiveMap(config, kind, latent_dim=2)
    d = live.apply(obs(0.0, [[0, 0, 1], [1, 0, 1]], [[0, 0], [3, 0]]))
    return live, d.changed[0].id, d.changed[1].id


def test_two_candidates_inside_the_gate_the_feature_decides():
    # A detection at x = 0.6 that looks like A: location favours B (geo 0.16 + 0.01 x 9 = 0.25 against
    # 0.36 + 0 for A), the contested term 10 x (0.09 - 0) = 0.9 turns it to A (0.36 against 1.15).
    live, a, b = two_objects(decides=10.0)
    assert live.match(obs(0.1, [[0.6, 0, 1]], [[0, 0]])).object_ids == [a]
    live_off, a, b = two_objects(decides=0.0)  # off: location decides
    assert live_off.match(obs(0.1, [[0.6, 0, 1]], [[0, 0]])).object_ids == [b]
    # Just below the turning point: 0.36 against 0.25 + w x 0.09 ties at w = 11/9.
    live, a, b = two_objects(decides=1.2)
    assert live.match(obs(0.1, [[0.6, 0, 1]], [[0, 0]])).object_ids == [b]
    live, a, b = two_objects(decides=1.25)
    assert live.match(obs(0.1, [[0.6, 0, 1]], [[0, 0]])).object_ids == [a]


def test_two_detections_two_objects_swap_by_look():
    # Detections at x = 0.4 (looks like B) and 0.6 (looks like A). Location: 0.4 -> A, 0.6 -> B,
    # 0.16 + 0.01 x 9 + 0.16 + 0.01 x 9 = 0.5 against the swap's 0.36 + 0 + 0.36 + 0 = 0.72; the contested
    # term adds 10 x 0.09 to each unlike pair: 2.3 against 0.72, so each detection goes to its look.
    live, a, b = two_objects(decides=10.0)
    assert live.match(obs(0.1, [[0.4, 0, 1], [0.6, 0, 1]], [[3, 0], [0, 0]])).object_ids == [b, a]
    live, a, b = two_objects(decides=0.0)
    assert live.match(obs(0.1, [[0.4, 0, 1], [0.6, 0, 1]], [[3, 0], [0, 0]])).object_ids == [a, b]


def test_a_lone_candidate_is_matched_however_it_looks_and_the_threshold_ignores_the_term():
    config = MapConfig(matching=MatchingConfig(feature_decides_weight=100.0))
    live = LiveMap(config, FEATURE_LATENT, latent_dim=2)
    a = live.apply(obs(0.0, [[0, 0, 1]], [[0, 0]])).changed[0].id
    # 0.25 + 0.01 x 225 = 2.5 <= 4: matched, the contested term does not apply to one candidate.
    assert live.match(obs(0.1, [[0.5, 0, 1]], [[15, 0]])).object_ids == [a]
    # Two candidates, one detection at x = 0.9 that looks like neither alike: A 0.81 + 0.01 x 400 = 4.81
    # (over 4), B at x = 1.5 (latent (18, 0)): 0.36 + 0.01 x 4 = 0.4 -> B, and A's term changes nothing.
    b = live.apply(obs(0.1, [[0, 0, 1], [1.5, 0, 1]], [[0, 0], [18, 0]])).changed[1].id
    assert b != a
    assert live.match(obs(0.2, [[0.9, 0, 1]], [[20, 0]])).object_ids == [b]


def test_no_features_or_features_off_location_alone():
    live, a, b = two_objects(decides=10.0, kind=FEATURE_NONE)
    assert live.match(obs(0.1, [[0.6, 0, 1]])).object_ids == [b]
    live, a, b = two_objects(decides=10.0)
    assert live.match(obs(0.1, [[0.6, 0, 1]])).object_ids == [b]  # a frame without features
    nan = np.full((1, 2), np.nan, np.float32)
    assert live.match(obs(0.1, [[0.6, 0, 1]], nan)).object_ids == [b]


def confirmed(live: LiveMap, xs, latents) -> list[int]:
    """Objects seen three times (confirmed) at ``xs``, at t = 0, 0.1, 0.2."""
    for k in range(3):
        d = live.apply(obs(0.1 * k, [[x, 0, 1] for x in xs], latents))
    assert live.counters["objects_created"] == len(xs)
    return [s.id for s in d.changed]


def test_an_object_hidden_longer_than_the_ttl_gets_its_identity_back_by_its_look():
    live = LiveMap(MapConfig(), FEATURE_LATENT, latent_dim=2)
    (a,) = confirmed(live, [0.0], [[0, 0]])
    # At t = 2.0 it has expired (last seen 0.2, ttl 1 s); 3 m away (reach 2 + 3 x 1.8 = 7.4 m), latent
    # distance 1 (<= 12): it is A again, to be confirmed anew (observations 1).
    d = live.apply(obs(2.0, [[3.0, 0, 1]], [[1, 0]]))
    assert d.removed == (a,) and [s.id for s in d.changed] == [a] and d.changed[0].observations == 1
    assert live.counters["objects_reidentified"] == 1 and live.counters["objects_created"] == 1
    assert d.changed[0].first_seen_s == 0.0


def test_two_hidden_pedestrians_who_swapped_sides_are_told_apart_by_look():
    live = LiveMap(MapConfig(), FEATURE_LATENT, latent_dim=2)
    a, b = confirmed(live, [0.0, 1.0], [[0, 0], [6, 0]])
    # They come out on each other's side: each goes to its look (latent distances 0.25 and 0.25).
    d = live.apply(obs(2.0, [[1.2, 0, 1], [-0.2, 0, 1]], [[0.5, 0], [6, 0.5]]))
    assert [s.id for s in d.changed] == [a, b]
    assert live.counters["objects_reidentified"] == 2


@pytest.mark.parametrize("latent, x, t, reidentified", [
    ([3.5, 0], 0.0, 2.0, False),  # latent distance 12.25 > 12: another person
    ([3.4, 0], 0.0, 2.0, True),  # 11.56
    ([0, 0], 7.5, 2.0, False),  # beyond 2 + 3 x 1.8 = 7.4 m
    ([0, 0], 7.3, 2.0, True),
    ([0, 0], 0.0, 6.3, False),  # kept ttl 1 + window 5 s after it was last seen (0.2): 6.2
])
def test_reidentification_limits(latent, x, t, reidentified):
    live = LiveMap(MapConfig(), FEATURE_LATENT, latent_dim=2)
    (a,) = confirmed(live, [0.0], [[0, 0]])
    d = live.apply(obs(t, [[x, 0, 1]], [latent]))
    assert (d.changed[0].id == a) is reidentified


def test_what_is_not_reidentified():
    # Another class group, an unconfirmed object, features off, and re-identification off.
    live = LiveMap(MapConfig(), FEATURE_LATENT, latent_dim=2)
    (a,) = confirmed(live, [0.0], [[0, 0]])
    assert live.apply(obs(2.0, [[0, 0, 1]], [[0, 0]], classes=[CAR])).changed[0].id != a
    live = LiveMap(MapConfig(), FEATURE_LATENT, latent_dim=2)
    b = live.apply(obs(0.0, [[0, 0, 1]], [[0, 0]])).changed[0].id
    assert live.apply(obs(2.0, [[0, 0, 1]], [[0, 0]])).changed[0].id != b
    live = LiveMap(MapConfig(), FEATURE_NONE)
    c = {live.apply(obs(0.1 * k, [[0, 0, 1]])).changed[0].id for k in range(3)}.pop()
    assert live.apply(obs(2.0, [[0, 0, 1]])).changed[0].id != c
    live = LiveMap(MapConfig(reid_window_s=0.0), FEATURE_LATENT, latent_dim=2)
    (a,) = confirmed(live, [0.0], [[0, 0]])
    assert live.apply(obs(2.0, [[0, 0, 1]], [[0, 0]])).changed[0].id != a


def test_orb_reidentification():
    rng = np.random.default_rng(0)
    desc = rng.integers(0, 256, (20, 32), dtype=np.uint8)
    other = rng.integers(0, 256, (20, 32), dtype=np.uint8)  # random bits: ORB distance about 0.4 > 0.2
    live = LiveMap(MapConfig(), FEATURE_ORB)
    a = {live.apply(obs(0.1 * k, [[0, 0, 1]], [desc])).changed[0].id for k in range(3)}.pop()
    assert live.apply(obs(2.0, [[1, 0, 1]], [other])).changed[0].id != a
    live = LiveMap(MapConfig(), FEATURE_ORB)
    a = {live.apply(obs(0.1 * k, [[0, 0, 1]], [desc])).changed[0].id for k in range(3)}.pop()
    assert live.apply(obs(2.0, [[1, 0, 1]], [desc])).changed[0].id == a


def test_a_replica_follows_a_reidentification_exactly():
    config = MapConfig(matching=MatchingConfig(feature_decides_weight=10.0))
    live = LiveMap(config, FEATURE_LATENT, latent_dim=2)
    replica = LocalMapReplica(config, FEATURE_LATENT, latent_dim=2)
    frames = [obs(0.1 * k, [[0, 0, 1], [1, 0, 1]], [[0, 0], [3, 0]]) for k in range(3)]
    frames += [obs(2.0, [[1.2, 0, 1], [-0.1, 0, 1]], [[0.2, 0], [3, 0.1]]),
               obs(2.1, [[1.25, 0, 1], [-0.15, 0, 1]], [[0.1, 0], [3, 0.2]]),
               obs(2.2, [[0.6, 0, 1], [0.5, 0, 1]], [[0, 0], [3, 0]])]
    for f in frames:
        assert replica.match(f).object_ids == live.match(f).object_ids
        assert replica.apply(live.apply(f))
    assert live.counters["objects_reidentified"] == 2
    assert sorted(replica.states) == sorted(s.id for s in live.objects())


def test_a_young_object_that_turns_out_to_be_an_expired_one_takes_its_identity():
    # A's first view after the occluder looks unlike it (latent distance 25 > 12): a new object Y; the next
    # view matches Y by location and looks like A (0.25): Y goes (removed), A is back.
    config = MapConfig()
    live = LiveMap(config, FEATURE_LATENT, latent_dim=2)
    replica = LocalMapReplica(config, FEATURE_LATENT, latent_dim=2)
    frames = [obs(0.1 * k, [[0, 0, 1]], [[0, 0]]) for k in range(3)]
    frames += [obs(2.0, [[3.0, 0, 1]], [[5, 0]]), obs(2.1, [[3.1, 0, 1]], [[0.5, 0]])]
    deltas = []
    for f in frames:
        deltas.append(live.apply(f))
        assert replica.apply(deltas[-1])
    a, y = deltas[0].changed[0].id, deltas[3].changed[0].id
    assert y != a and deltas[3].removed == (a,)
    assert deltas[4].removed == (y,) and [s.id for s in deltas[4].changed] == [a]
    assert sorted(replica.states) == [a] and [s.id for s in live.objects()] == [a]
    # Older than REID_YOUNG_S (1 s), an object keeps its identity however it looks.
    live = LiveMap(config, FEATURE_LATENT, latent_dim=2)
    for f in frames[:3]:
        live.apply(f)
    y = live.apply(obs(2.0, [[3.0, 0, 1]], [[5, 0]])).changed[0].id
    assert live.apply(obs(2.6, [[3.0, 0, 1]], [[5, 0]])).changed[0].id == y
    assert live.apply(obs(3.1, [[3.1, 0, 1]], [[0.5, 0]])).changed[0].id == y


TRUCK = CLASS_INDEX["truck"]  # geo scale 1.5 m: gate 1.5 x sqrt(4 / 1) = 3 m, beyond it up to 2 x 3 = 6 m


def truck(t, xs, latents, vehicle):
    return obs(t, [[x, 0, 1] for x in xs], latents, [TRUCK] * len(xs), vehicle)


def test_beyond_the_gate_a_look_alike_joins_what_location_alone_would_split():
    live = LiveMap(MapConfig(), FEATURE_LATENT, latent_dim=2)
    a = live.apply(truck(0.0, [0.0], [[0, 0]], "v0")).changed[0].id
    # v1 sees it 4 m away (geo 16 / 1.5^2 = 7.1 > 4: outside the gate): its look (latent distance^2 0 <= 12)
    # joins it; one that looks unlike it (16 > 12), or lies beyond 6 m, or without features, is a new object.
    assert live.match(truck(0.1, [4.0], [[0, 0]], "v1")).object_ids == [a]
    assert live.match(truck(0.1, [4.0], [[4, 0]], "v1")).object_ids == [None]
    assert live.match(truck(0.1, [6.1], [[0, 0]], "v1")).object_ids == [None]
    assert live.match(truck(0.1, [4.0], None, "v1")).object_ids == [None]
    off = LiveMap(MapConfig(matching=MatchingConfig(beyond_gate_factor=1.0)), FEATURE_LATENT, latent_dim=2)
    off.apply(truck(0.0, [0.0], [[0, 0]], "v0"))
    assert off.match(truck(0.1, [4.0], [[0, 0]], "v1")).object_ids == [None]
    none = LiveMap(MapConfig(), FEATURE_NONE)
    none.apply(truck(0.0, [0.0], None, "v0"))
    assert none.match(truck(0.1, [4.0], None, "v1")).object_ids == [None]
    d = live.apply(truck(0.1, [4.0], [[0, 0]], "v1"))
    assert [s.id for s in d.changed] == [a] and live.counters["matches_beyond_gate"] == 1


def test_the_look_overrides_a_closer_candidate_inside_the_gate():
    # A at 0 (latent (0, 0)) and B at 6 (latent (5, 0)); v1's detection at 3.5 looks like A. B is inside the
    # gate: 2.5^2 / 2.25 + 0.01 x 25 = 3.03, plus the contested term 10 x 0.25 = 5.53; A beyond it costs the
    # new-object cost, 4: A. Without matching beyond the gate, B (the only candidate).
    for factor, expected in ((2.0, 0), (1.0, 1)):
        live = LiveMap(MapConfig(matching=MatchingConfig(beyond_gate_factor=factor)), FEATURE_LATENT, latent_dim=2)
        ids = [s.id for s in live.apply(truck(0.0, [0.0, 6.0], [[0, 0], [5, 0]], "v0")).changed]
        assert live.match(truck(0.1, [3.5], [[0, 0]], "v1")).object_ids == [ids[expected]]


def test_a_replica_matches_beyond_the_gate_exactly_as_the_edge():
    live = LiveMap(MapConfig(), FEATURE_LATENT, latent_dim=2)
    replica = LocalMapReplica(MapConfig(), FEATURE_LATENT, latent_dim=2)
    for f in (truck(0.0, [0.0, 6.0], [[0, 0], [5, 0]], "v0"), truck(0.1, [3.5], [[0, 0]], "v1"),
              truck(0.2, [9.5], [[5, 0]], "v2")):
        assert replica.match(f).object_ids == live.match(f).object_ids
        assert replica.apply(live.apply(f))
    assert live.counters["matches_beyond_gate"] == 2


def three_views(live: LiveMap, t: float, x1: float) -> None:
    """v0 and v2 see a truck at 0 and 0.2 (their consensus: 0.1), v1 at ``x1``; all alike to look at."""
    for vehicle, x in (("v0", 0.0), ("v2", 0.2), ("v1", x1)):
        live.apply(truck(t, [x], [[0, 0]], vehicle))


def test_a_vehicle_off_the_consensus_of_two_others_learns_its_offset():
    live = LiveMap(MapConfig(), FEATURE_LATENT, latent_dim=2)
    three_views(live, 0.0, 3.6)
    # v1's view, 3.5 m from the others' consensus (beyond the 3 m gate, joined by its look), is not combined;
    # the object stays where v0 and v2 put it. One such view sets no offset ...
    (state,) = live.objects()
    assert state.position_m == pytest.approx((0.1, 0.0, 1.0), abs=1e-6) and state.vehicles == ("v0", "v2")
    assert live.counters["views_not_combined"] == 1 and live.counters["matches_beyond_gate"] == 1
    assert live.offsets_m == {}
    # ... the next frame's, the same shift, does: the mean of the two, -3.5 m.
    three_views(live, 0.1, 3.6)
    assert live.offsets_m == {"v1": pytest.approx((-3.5, 0.0), abs=1e-6)}
    assert live.counters["matches_beyond_gate"] == 2 and live.objects()[0].vehicles == ("v0", "v2")
    # Its next detection is moved to 0.4 before matching: inside the gate (no look needed), combined, and it
    # moves the offset 0.1 of the way from 0.4 to the centre: -3.5 - 0.03.
    three_views(live, 0.2, 3.9)
    assert live.offsets_m["v1"] == pytest.approx((-3.53, 0.0), abs=1e-6)
    assert live.counters["matches_beyond_gate"] == 2 and live.counters["views_not_combined"] == 2
    assert live.objects()[0].vehicles == ("v0", "v1", "v2")
    for k in range(3, 40):
        three_views(live, 0.1 * k, 3.9)
    # after n views at 3.9 it is -3.5 - 0.3 x (1 - 0.9^n): the others' consensus, averaged
    assert live.offsets_m["v1"] == pytest.approx((-3.5 - 0.3 * (1 - 0.9 ** 38), 0.0), abs=1e-5)
    assert set(live.offsets_m) == {"v1"} and len(live) == 1  # v0 and v2 never were off
    # Once it has an offset, a view further than the gate (3 m) from a consensus (a wrong association) teaches
    # nothing; one inside it does.
    live.offsets_m["v1"] = (-3.5, 0.0)
    live._learn_offset("v1", 3.2, 0.0, (0.1, 0.0), 3.0, 5.0, 1.5)
    assert live.offsets_m["v1"] == (-3.5, 0.0)
    live._learn_offset("v1", 3.0, 0.0, (0.1, 0.0), 3.0, 5.0, 1.5)
    assert live.offsets_m["v1"] == pytest.approx((-3.79, 0.0))
    live.forget_vehicle("v1")
    assert live.offsets_m == {}


def test_one_odd_view_sets_no_offset():
    # Two frames 3.5 m and then 5.5 m off (shifts 2 m apart, more than 1.5 m: consensus_m x truck scale): no offset.
    live = LiveMap(MapConfig(), FEATURE_LATENT, latent_dim=2)
    three_views(live, 0.0, 3.6)
    three_views(live, 0.1, 5.6)
    assert live.offsets_m == {} and live.counters["offset_updates"] == 0


def test_two_vehicles_that_disagree_learn_nothing():
    # With one other vehicle nobody can tell which is off: no offset. The view its look joined from beyond the
    # gate names the object without moving it (nor counts v1 among its vehicles), so v1's next such view is
    # joined again; one inside the gate is combined (the mean), and after it v1's views from beyond the gate are
    # not joined (a view of v1's makes the object: its own views move alike): a new object.
    live = LiveMap(MapConfig(), FEATURE_LATENT, latent_dim=2)
    live.apply(truck(0.0, [0.0], [[0, 0]], "v0"))
    live.apply(truck(0.0, [3.6], [[0, 0]], "v1"))
    (state,) = live.objects()
    assert state.position_m == pytest.approx((0.0, 0.0, 1.0), abs=1e-6) and state.vehicles == ("v0",)
    assert live.offsets_m == {} and live.counters["views_not_combined"] == 1
    assert live.match(truck(0.05, [3.6], [[0, 0]], "v1")).object_ids == [state.id]
    live.apply(truck(0.1, [2.0], [[0, 0]], "v1"))
    (state,) = live.objects()
    assert state.position_m == pytest.approx((1.0, 0.0, 1.0), abs=1e-6) and live.offsets_m == {}
    assert live.match(truck(0.2, [4.5], [[0, 0]], "v1")).object_ids == [None]
    assert live.match(truck(0.2, [4.5], [[0, 0]], "v2")).object_ids == [state.id]
    # Off: the same three views teach nothing.
    live = LiveMap(MapConfig(offset_rate=0.0), FEATURE_LATENT, latent_dim=2)
    three_views(live, 0.0, 3.6)
    assert live.offsets_m == {} and live.counters["offset_updates"] == 0
