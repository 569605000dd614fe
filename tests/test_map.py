import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from livemap.classes import CLASS_INDEX
from livemap.config import MapConfig, MatchingConfig
from livemap.map import FEATURE_LATENT, FrameObservations, LiveMap, LocalMapReplica

CAR, PERSON = CLASS_INDEX["car"], CLASS_INDEX["person"]


def obs(t, positions, classes=None, conf=None, vehicle="v0", features=None, frame=None):
    positions = np.asarray(positions, np.float32).reshape(-1, 3)
    n = len(positions)
    classes = np.full(n, PERSON, np.int32) if classes is None else np.asarray(classes, np.int32)
    conf = np.full(n, 0.9, np.float32) if conf is None else np.asarray(conf, np.float32)
    return FrameObservations(frame or f"{vehicle}:{t}", vehicle, t, classes, positions, conf, features)


def test_confidence_weighted_combination_of_two_views():
    live = LiveMap()
    live.apply(obs(0.0, [[10.0, 0.0, 1.0]], conf=[0.9], vehicle="a"))
    delta = live.apply(obs(0.0, [[10.8, 0.4, 1.0]], conf=[0.3], vehicle="b"))
    (state,) = delta.changed
    expected = (0.9 * np.array([10.0, 0.0, 1.0]) + 0.3 * np.array([10.8, 0.4, 1.0])) / 1.2
    assert np.allclose(state.position_m, expected, atol=1e-5)
    assert state.vehicles == ("a", "b") and state.confidence == pytest.approx(0.9)
    assert len(live) == 1


def test_near_matches_far_and_other_class_do_not():
    live = LiveMap()
    first = live.apply(obs(0.0, [[0.0, 0.0, 1.0]]))
    obj_id = first.changed[0].id
    d = live.apply(obs(0.1, [[0.5, 0.0, 1.0], [9.0, 0.0, 1.0], [0.2, 0.1, 1.0]], classes=[PERSON, PERSON, CAR]))
    ids = [s.id for s in d.changed]
    assert ids[0] == obj_id and ids[1] != obj_id and ids[2] not in (obj_id, ids[1])
    assert len(live) == 3


def test_confusable_classes_join_one_object_whose_class_is_the_best_supported():
    car, truck, bus = CLASS_INDEX["car"], CLASS_INDEX["truck"], CLASS_INDEX["bus"]
    live = LiveMap()
    obj_id = live.apply(obs(0.0, [[0.0, 0.0, 1.0]], classes=[car], conf=[0.5])).changed[0].id
    d = live.apply(obs(0.1, [[0.2, 0.0, 1.0]], classes=[truck], conf=[0.4]))
    assert d.changed[0].id == obj_id and d.changed[0].cls == car  # 0.5 for car against 0.4 for truck
    d = live.apply(obs(0.2, [[0.3, 0.0, 1.0]], classes=[truck], conf=[0.3]))
    assert d.changed[0].id == obj_id and d.changed[0].cls == truck  # 0.7 against 0.5
    d = live.apply(obs(0.3, [[0.3, 0.0, 1.0]], classes=[bus], conf=[0.9]))
    assert d.changed[0].cls == bus and len(live) == 1
    # A person at the same place is another object, and a map without groups keeps classes apart.
    assert live.apply(obs(0.4, [[0.3, 0.0, 1.0]], classes=[PERSON])).changed[0].id != obj_id
    strict = LiveMap(MapConfig(matching=MatchingConfig(class_groups=[])))
    first = strict.apply(obs(0.0, [[0.0, 0.0, 1.0]], classes=[car])).changed[0].id
    assert strict.apply(obs(0.1, [[0.1, 0.0, 1.0]], classes=[truck])).changed[0].id != first


def test_replica_follows_the_class_vote_and_matches_like_the_edge():
    car, truck = CLASS_INDEX["car"], CLASS_INDEX["truck"]
    live, replica = LiveMap(), LocalMapReplica()
    for k, (cls, conf) in enumerate([(car, 0.3), (truck, 0.9)]):
        assert replica.apply(live.apply(obs(k * 0.1, [[0.1 * k, 0.0, 1.0]], classes=[cls], conf=[conf])))
    (state,) = live.objects()
    assert state.cls == truck and replica.states[state.id].cls == truck
    probe = obs(0.2, [[0.2, 0.0, 1.0], [0.2, 0.0, 1.0]], classes=[car, PERSON])
    assert replica.match(probe).object_ids == live.match(probe).object_ids == [state.id, None]


def test_class_groups_are_validated_by_name():
    with pytest.raises(ValueError, match="class_groups.*'lorry'"):
        MatchingConfig(class_groups=[["car", "lorry"]])
    with pytest.raises(ValueError, match="class_groups.*'car' is in class groups 0 and 1"):
        MatchingConfig(class_groups=[["car", "truck"], ["bus", "car"]])


def test_assignment_is_global_not_greedy():
    live = LiveMap()
    d0 = live.apply(obs(0.0, [[0.0, 0.0, 1.0], [1.6, 0.0, 1.0]]))
    a, b = (s.id for s in d0.changed)
    # Greedy nearest-first would give the first detection b (0.6 m) and leave the second unmatched.
    d1 = live.apply(obs(0.2, [[1.0, 0.0, 1.0], [2.7, 0.0, 1.0]]))
    assert [s.id for s in d1.changed] == [a, b]


def test_trajectory_prediction_keeps_a_fast_object():
    live = LiveMap()
    speed = 12.0  # m/s, a car
    for k in range(5):
        d = live.apply(obs(k * 0.1, [[speed * k * 0.1, 0.0, 0.7]], classes=[CAR]))
    car = d.changed[0].id
    assert d.changed[0].velocity_mps[0] == pytest.approx(speed, rel=1e-3)
    # Unseen for 0.5 s it has moved 6 m: only the prediction keeps its identity.
    d = live.apply(obs(0.9, [[speed * 0.9, 0.0, 0.7]], classes=[CAR]))
    assert d.changed[0].id == car and len(live) == 1


def test_expiry_after_ttl_is_a_removal_in_the_delta():
    live = LiveMap(MapConfig(ttl_s=0.5))
    gone = live.apply(obs(0.0, [[0.0, 0.0, 1.0]])).changed[0].id
    live.apply(obs(0.4, [[30.0, 0.0, 1.0]]))
    d = live.apply(obs(0.6, []))
    assert d.removed == (gone,) and len(live) == 1
    assert live.counters["objects_expired"] == 1


def test_versions_replica_gap_and_snapshot():
    live = LiveMap()
    replica = LocalMapReplica()
    deltas = [live.apply(obs(k * 0.1, [[k * 0.3, 0.0, 1.0], [5.0, k * 0.2, 1.0]])) for k in range(6)]
    assert [d.version for d in deltas] == list(range(1, 7))
    assert all(replica.apply(d) for d in deltas[:3])
    assert replica.apply(deltas[4]) is False and replica.gaps == 1 and replica.version == 3  # gap: unchanged
    replica.load_snapshot(live.snapshot())
    assert replica.version == 6 and replica.apply(deltas[5])  # an old delta is ignored
    probe = obs(0.7, [[1.8, 0.0, 1.0], [5.0, 1.2, 1.0], [40.0, 0.0, 1.0]])
    assert replica.match(probe).object_ids == live.match(probe).object_ids
    assert {s.id: s.position_m for s in live.objects()} == {i: s.position_m for i, s in replica.states.items()}


def test_proposals_used_only_at_the_same_version():
    live = LiveMap()
    live.apply(obs(0.0, [[0.0, 0.0, 1.0]]))
    probe = obs(0.1, [[0.3, 0.0, 1.0]])
    proposals = live.match(probe).object_ids
    live.apply(probe, proposals, proposals_version=live.version)
    assert live.counters["proposals_accepted"] == 1
    stale = obs(0.2, [[0.6, 0.0, 1.0]])
    live.apply(stale, [None], proposals_version=live.version - 1)  # stale: re-matched, not a new object
    assert live.counters["proposals_rematched"] == 1 and len(live) == 1
    bogus = obs(0.3, [[0.9, 0.0, 1.0]])
    live.apply(bogus, [12345], proposals_version=live.version)  # an id that does not exist
    assert live.counters["proposals_rematched"] == 2 and len(live) == 1


def test_latent_features_separate_neighbours():
    config = MapConfig(matching=MatchingConfig(vae_weight=1.0, new_object_cost=4.0))
    live = LiveMap(config, FEATURE_LATENT, latent_dim=4)
    red, blue = np.array([1, 0, 0, 0], np.float32), np.array([0, 0, 3, 0], np.float32)
    d0 = live.apply(obs(0.0, [[0, 0, 1], [0.8, 0, 1]], features=np.stack([red, blue])))
    a, b = (s.id for s in d0.changed)
    # Positions swapped closer to the other: appearance decides.
    d1 = live.apply(obs(0.1, [[0.75, 0, 1], [0.05, 0, 1]], features=np.stack([red, blue])))
    assert [s.id for s in d1.changed] == [a, b]
    # each object stored the latent of the detection it was matched to
    assert [s.new_feature.tolist() for s in d1.changed] == [red.tolist(), blue.tolist()]


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n_objects=st.integers(1, 400))
def test_spatial_index_gives_the_brute_force_answer(seed, n_objects):
    rng = np.random.default_rng(seed)
    live = LiveMap(MapConfig(ttl_s=5.0))
    for k in range(0, n_objects, 50):
        m = min(50, n_objects - k)
        live.apply(obs(k * 0.001, rng.uniform(-300, 300, (m, 3)) * [1, 1, 0] + [0, 0, 1],
                       classes=rng.integers(0, 3, m)))
    probe_pos = [s.position_m for s in live.objects()][:30]
    probe = obs(0.5, np.asarray(probe_pos) + rng.normal(0, 0.8, (len(probe_pos), 3)),
                classes=[s.cls for s in live.objects()][:30])
    assert live.match(probe, use_index=True).object_ids == live.match(probe, use_index=False).object_ids


def test_a_slot_reused_after_expiry_is_one_candidate_not_two():
    """An object expires after the index was built and a new one takes its slot at the same place: the slot is
    in the tree (as the old object) and among the unindexed; it must be one candidate, or two detections
    can both be given the one object."""
    live = LiveMap(MapConfig(ttl_s=0.5))
    live.apply(obs(0.0, [[0.0, 0.0, 1.0]]))
    live.apply(obs(0.1, [[0.1, 0.0, 1.0]]))  # builds the index with the object's slot
    (old,) = live.objects()
    (new,) = live.apply(obs(1.0, [[0.0, 0.0, 1.0]])).changed  # the old one expires, the new one reuses its slot
    assert new.id != old.id and live.store.slot_of[new.id] == 0 and 0 in live.store._unindexed
    slots, _, _ = live.store.candidates(np.array([[0.0, 0.0, 1.0]]), 1.05, 2.0)
    assert slots.tolist() == [live.store.slot_of[new.id]]
    two = live.match(obs(1.05, [[0.05, 0.0, 1.0], [0.4, 0.0, 1.0]])).object_ids
    assert two == live.match(obs(1.05, [[0.05, 0.0, 1.0], [0.4, 0.0, 1.0]]), use_index=False).object_ids
    assert two == [new.id, None]


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), n_objects=st.integers(20, 300), speed=st.floats(0.0, 25.0))
def test_spatial_index_stays_exact_while_objects_move(seed, n_objects, speed):
    """The index holds predictions for a reference time; as time goes on and objects move, every frame's
    matching must still equal brute force's."""
    rng = np.random.default_rng(seed)
    start = np.c_[rng.uniform(-200, 200, (n_objects, 2)), np.ones(n_objects)]
    velocity = np.c_[rng.normal(0, speed, (n_objects, 2)), np.zeros(n_objects)]
    classes = rng.integers(0, 3, n_objects)
    indexed, brute = LiveMap(MapConfig(ttl_s=2.0)), LiveMap(MapConfig(ttl_s=2.0))
    for f in range(40):
        t = 0.05 * f
        seen = rng.choice(n_objects, min(30, n_objects), replace=False)
        probe = obs(t, start[seen] + velocity[seen] * t + rng.normal(0, 0.3, (len(seen), 3)) * [1, 1, 0],
                    classes=classes[seen])
        a = indexed.match(probe, use_index=True).object_ids
        b = brute.match(probe, use_index=False).object_ids
        assert a == b, f"frame {f}"
        indexed.apply(probe, use_index=True)
        brute.apply(probe, use_index=False)


def test_reported_view_confirms_coasts_and_predicts():
    from livemap.map import reported_view

    config = MapConfig(report_min_observations=2, report_coast_s=0.25)
    live = LiveMap(config)
    live.apply(obs(0.0, [[0, 0, 1], [30, 0, 1]]))
    assert [s.observations for s in live.objects()] == [1, 1]
    assert reported_view(live.objects(), 0.0, config) == []  # each seen once: not confirmed
    live.apply(obs(0.2, [[2, 0, 1]]))  # the first object again, 2 m on; the second is not seen
    view = reported_view(live.objects(), 0.2, config)
    assert [(s.id, s.observations) for s in view] == [(1, 2)]
    velocity_x = live.objects()[0].velocity_mps[0]
    assert velocity_x == pytest.approx(10.0)  # (2 - 0) m over (0.2 - 0) s
    ahead = reported_view(live.objects(), 0.4, config)  # 0.2 s unseen: moved along its velocity
    assert ahead[0].position_m[0] == pytest.approx(live.objects()[0].position_m[0] + 0.2 * velocity_x)
    assert reported_view(live.objects(), 0.5, config) == []  # 0.3 s unseen: beyond report_coast_s
    assert len(live) == 2  # the map keeps both until the TTL


def test_reported_view_reports_an_object_held_twice_once():
    from livemap.map import ObjectState, reported_view

    def state(obj_id, cls, x, y, observations):
        return ObjectState(obj_id, CLASS_INDEX[cls], (x, y, 1.0), (0.0, 0.0, 0.0), 0.9, 0.0, 1.0, ("a",), observations)

    states = [state(1, "car", 0.0, 0.0, 3), state(2, "car", 1.0, 0.0, 5),  # 1 m apart: one car, held twice
              state(3, "person", 0.5, 0.0, 4),  # on the cars: another class group, its own object
              state(4, "truck", 20.0, 0.0, 4), state(5, "bus", 21.5, 0.0, 3),  # one group: one vehicle
              state(6, "person", 10.0, 0.0, 3), state(7, "person", 10.8, 0.0, 3),  # 0.8 m: two people
              state(8, "car", 30.0, 0.0, 2), state(9, "car", 30.5, 0.0, 9)]  # 8 is unconfirmed: 9 stays
    config = MapConfig(report_min_observations=3, report_duplicate_width_fraction=1.0)
    assert [s.id for s in reported_view(states, 1.0, config)] == [2, 3, 4, 6, 7, 9]
    off = MapConfig(report_min_observations=3, report_duplicate_width_fraction=0.0)
    assert [s.id for s in reported_view(states, 1.0, off)] == [1, 2, 3, 4, 5, 6, 7, 9]


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(0, 40), st.floats(0.0, 3.0))
def test_unique_by_footprint_is_the_greedy_rule(seed, n, width_fraction):
    """The k-d tree's candidate pairs give what the plain greedy loop over every pair gives."""
    from livemap.classes import class_group_ids
    from livemap.map import _CLASS_WIDTH_M, unique_by_footprint

    rng = np.random.default_rng(seed)
    positions = rng.uniform(0.0, 6.0, (n, 3))
    classes = rng.integers(0, len(CLASS_INDEX), n)
    priority = rng.integers(0, 4, n).astype(float)  # ties: input order
    groups = np.array(class_group_ids([["car", "truck", "bus"], ["bicycle", "motorcycle"]]))
    expected = np.ones(n, bool)
    kept: list[int] = []
    for i in np.argsort(-priority, kind="stable"):
        for k in kept:
            if groups[classes[k]] == groups[classes[i]] and np.linalg.norm(positions[k] - positions[i]) < \
                    width_fraction * max(_CLASS_WIDTH_M[classes[k]], _CLASS_WIDTH_M[classes[i]]):
                expected[i] = False
                break
        else:
            kept.append(int(i))
    assert unique_by_footprint(positions, classes, priority, width_fraction, groups).tolist() == expected.tolist()


def test_report_coast_longer_than_the_ttl_is_refused():
    with pytest.raises(ValueError, match="report_coast_s"):
        MapConfig(ttl_s=0.5, report_coast_s=1.0)


# ------------------------------------------------------------------ matching: the cost terms of eq. 5
# D = feature term (min over the object's stored features) + w d^2 / s^2, with s the detection's class scale;
# a pair costing more than new_object_cost (4 by default, w = 1) leaves the detection a new object.


def _one_object(live, cls=PERSON, x=0.0, features=None, t=0.0, vehicle="v0"):
    return live.apply(obs(t, [[x, 0.0, 1.0]], classes=[cls], features=features, vehicle=vehicle)).changed[0].id


@pytest.mark.parametrize("cls, scale_m", [("person", 1.0), ("car", 1.0), ("truck", 1.5), ("bus", 2.0),
                                          ("train", 2.0)])
def test_new_object_threshold_is_measured_in_the_class_scale(cls, scale_m):
    # d^2 / s^2 <= 4 joins: up to d = 2 s. At 0.99 of that the cost is 3.92, at 1.01 it is 4.08.
    live = LiveMap()
    obj_id = _one_object(live, CLASS_INDEX[cls])
    for factor, expected in ((0.99, [obj_id]), (1.01, [None])):
        probe = obs(0.1, [[factor * 2.0 * scale_m, 0.0, 1.0]], classes=[CLASS_INDEX[cls]])
        assert live.match(probe).object_ids == expected, factor
    # A cost of exactly the threshold (d = 2 s, exact in float32) still joins: only above it is new.
    assert live.match(obs(0.1, [[2.0 * scale_m, 0.0, 1.0]], classes=[CLASS_INDEX[cls]])).object_ids == [obj_id]


def test_geo_weight_and_new_object_cost_set_the_threshold_distance():
    # w = 0.25 per m^2, threshold 1: joins up to d = sqrt(1 / 0.25) = 2 m.
    live = LiveMap(MapConfig(matching=MatchingConfig(geo_weight_per_m2=0.25, new_object_cost=1.0)))
    obj_id = _one_object(live)
    assert live.match(obs(0.1, [[1.98, 0.0, 1.0]])).object_ids == [obj_id]
    assert live.match(obs(0.1, [[2.02, 0.0, 1.0]])).object_ids == [None]


def test_latent_term_is_the_min_over_the_objects_stored_features_plus_the_geo_term():
    config = MapConfig(matching=MatchingConfig(vae_weight=1.0, new_object_cost=4.0))
    live = LiveMap(config, FEATURE_LATENT, latent_dim=2)
    first, second = np.array([[0.0, 0.0]], np.float32), np.array([[1.9, 0.0]], np.float32)
    obj_id = _one_object(live, features=first)
    assert _one_object(live, features=second, t=0.1) == obj_id  # the same place (3.61): two stored features

    def match(x, feature):
        return live.match(obs(0.2, [[x, 0.0, 1.0]], features=np.array([feature], np.float32))).object_ids[0]

    # 1.5 m away (geo 2.25): the first feature 1.44 away -> 3.69 joins; the mean over both (3.245) or the
    # latest alone (5.05) would not.
    assert match(1.5, [0.0, 1.2]) == obj_id
    assert match(1.5, [1.9, 1.2]) == obj_id  # as near the second: 1.44 + 2.25
    assert match(1.5, [0.0, 1.4]) is None  # 1.96 + 2.25 = 4.21: both terms count
    assert match(1.9, [math.nan, math.nan]) == obj_id  # no feature: geo alone, 3.61
    assert match(2.1, [math.nan, math.nan]) is None  # 4.41
    # vae_weight scales the feature term: at 0.5, 1.5 m and 1.8 away cost 0.5 * 3.24 + 2.25 = 3.87.
    half = LiveMap(MapConfig(matching=MatchingConfig(vae_weight=0.5)), FEATURE_LATENT, latent_dim=2)
    obj_id = _one_object(half, features=first)
    assert half.match(obs(0.1, [[1.5, 0, 1]], features=np.array([[0.0, 1.8]], np.float32))).object_ids == [obj_id]
    assert half.match(obs(0.1, [[1.5, 0, 1]], features=np.array([[0.0, 1.95]], np.float32))).object_ids == [None]


def test_only_stored_latents_count_not_the_banks_empty_or_stale_slots():
    # One stored feature (5, 5): a detection looking like (0, 0), the bank's unwritten slots, must not join.
    config = MapConfig(ttl_s=0.5, matching=MatchingConfig(vae_weight=1.0))
    live = LiveMap(config, FEATURE_LATENT, latent_dim=2)
    far_look = np.array([[5.0, 5.0]], np.float32)
    obj_id = _one_object(live, features=far_look)
    zero_look = np.zeros((1, 2), np.float32)
    assert live.match(obs(0.1, [[0.0, 0.0, 1.0]], features=zero_look)).object_ids == [None]  # 50: new
    # An object in a reused slot starts with no stored feature: the slot's old one (5, 5) is not its own.
    (new,) = live.apply(obs(1.0, [[0.0, 0.0, 1.0]], features=np.full((1, 2), math.nan, np.float32))).changed
    assert new.id != obj_id and live.store.slot_of[new.id] == 0  # obj_id expired; its slot 0 reused
    assert new.new_feature is None and live.store.bank_count[0] == 0  # a NaN feature is not stored
    assert live.match(obs(1.1, [[1.0, 0.0, 1.0]], features=zero_look)).object_ids == [new.id]  # geo alone: 1


def test_orb_term_is_orb_weight_times_the_min_over_the_stored_views():
    from livemap.map import FEATURE_ORB

    # Single descriptors cross-check with each other, so orb_distance is their Hamming distance / 256.
    zeros, ones = np.zeros((1, 32), np.uint8), np.full((1, 32), 255, np.uint8)
    query = np.zeros((1, 32), np.uint8)
    query[0, :8] = 255  # 64 bits from zeros (0.25), 192 from ones (0.75)
    live = LiveMap(MapConfig(max_features_per_object=2), feature_kind=FEATURE_ORB)  # orb_weight 2
    obj_id = _one_object(live, features=[query], t=-0.1)  # pushed out by the two below
    assert _one_object(live, features=[zeros]) == obj_id
    assert _one_object(live, features=[ones], t=0.1) == obj_id
    assert [v.tolist() for v in live.store.views(live.store.slot_of[obj_id])] == [zeros.tolist(), ones.tolist()]

    def match(x):
        return live.match(obs(0.2, [[x, 0.0, 1.0]], features=[query])).object_ids[0]

    assert match(1.8) == obj_id  # 3.24 + 2 * 0.25 = 3.74 (the mean view, 2 * 0.5, would give 4.24)
    assert match(1.9) is None  # 3.61 + 0.5 = 4.11
    # A detection without descriptors (a small crop) or without a feature: geo alone, 3.61 (not + 2 * 1.0).
    for none in (np.zeros((0, 32), np.uint8), None):
        assert live.match(obs(0.2, [[1.9, 0.0, 1.0]], features=[none])).object_ids == [obj_id]


def test_the_gate_bounds_candidates_when_appearance_alone_decides():
    # w = 0: no geo term, so only gate_m keeps a far look-alike out.
    config = MapConfig(matching=MatchingConfig(geo_weight_per_m2=0.0, gate_m=10.0, vae_weight=1.0))
    live = LiveMap(config, FEATURE_LATENT, latent_dim=2)
    feature = np.array([[1.0, 2.0]], np.float32)
    obj_id = _one_object(live, features=feature)
    assert live.match(obs(0.1, [[9.9, 0.0, 1.0]], features=feature)).object_ids == [obj_id]
    assert live.match(obs(0.1, [[10.1, 0.0, 1.0]], features=feature)).object_ids == [None]


@pytest.mark.parametrize("object_cls, detection_cls, joins", [
    ("car", "truck", True), ("bus", "car", True), ("bicycle", "motorcycle", True),
    ("person", "bicycle", False), ("car", "person", False), ("motorcycle", "car", False),
    ("traffic light", "stop sign", False)])
def test_class_groups_decide_which_classes_may_match(object_cls, detection_cls, joins):
    live = LiveMap()
    obj_id = _one_object(live, CLASS_INDEX[object_cls])
    probe = obs(0.1, [[0.1, 0.0, 1.0]], classes=[CLASS_INDEX[detection_cls]])
    assert live.match(probe).object_ids == [obj_id if joins else None]


def test_hungarian_assignment_on_a_chain_that_greedy_gets_wrong():
    # Objects at x = 0, 1.6, 3.2; detections at 1.0, 2.6, 3.9. Squared distances:
    #   d1: A 1.00, B 0.36      d2: B 1.00, C 0.36      d3: C 0.49, B 5.29
    # Nearest-first takes d1-B and d2-C and leaves d3 only A (15.2: new). The minimum total is
    # d1-A + d2-B + d3-C = 2.49.
    live = LiveMap()
    a, b, c = (s.id for s in live.apply(obs(0.0, [[0.0, 0, 1], [1.6, 0, 1], [3.2, 0, 1]])).changed)
    assert live.match(obs(0.1, [[1.0, 0, 1], [2.6, 0, 1], [3.9, 0, 1]])).object_ids == [a, b, c]


def test_matching_compares_with_each_objects_prediction_for_the_frame_time():
    live = LiveMap()
    for k in range(3):  # 10 m/s along x
        obj_id = _one_object(live, CAR, x=1.0 * k, t=0.1 * k)
    assert live.objects()[0].velocity_mps[0] == pytest.approx(10.0)
    # Predicted for t = 0.5: x = 2 + 10 * 0.3 = 5.
    slots, predicted, _ = live.store.candidates(np.array([[5.0, 0.0, 1.0]]), 0.5, 2.0)
    assert slots.tolist() == [live.store.slot_of[obj_id]] and predicted[0] == pytest.approx([5.0, 0.0, 1.0])
    assert live.match(obs(0.5, [[5.0, 0, 1]], classes=[CAR])).object_ids == [obj_id]
    assert live.match(obs(0.5, [[2.0, 0, 1]], classes=[CAR])).object_ids == [None]  # where it was: 3 m off


# ------------------------------------------------------------------ combination (eq. 6) across time


def test_views_of_several_vehicles_are_moved_to_the_frame_time_and_weighted_by_confidence():
    """P-weighted mean over each vehicle's latest view within combine_window_s (0.3 s), every view moved
    along the object's velocity to the frame's time."""
    live = LiveMap()
    for k in range(3):  # vehicle a: a car at x = 10 t, conf 1: velocity 10 m/s from t = 0.2
        live.apply(obs(0.1 * k, [[1.0 * k, 0.0, 1.0]], classes=[CAR], conf=[1.0], vehicle="a"))
    (state,) = live.objects()
    assert state.position_m == pytest.approx((2.0, 0.0, 1.0)) and state.velocity_mps[0] == pytest.approx(10.0)

    def seen(t, x, conf, vehicle):
        (s,) = live.apply(obs(t, [[x, 0.0, 1.0]], classes=[CAR], conf=[conf], vehicle=vehicle)).changed
        return s

    # b at 0.25 s, x = 2.5, P 0.5; a's view (0.2 s, x = 2) moves 10 * 0.05 = 0.5 m:
    #   (1.0 * 2.5 + 0.5 * 2.5) / 1.5 = 2.5   (unmoved: (1.0 * 2 + 0.5 * 2.5) / 1.5 = 2.17)
    s = seen(0.25, 2.5, 0.5, "b")
    assert s.position_m == pytest.approx((2.5, 0.0, 1.0), abs=1e-6)
    assert s.velocity_mps == pytest.approx((10.0, 0.0, 0.0))  # the history stays on the line
    # c at 0.3 s, x = 3.1, P 0.5: a's view moves 1.0 m to 3.0, b's 0.5 m to 3.0:
    #   (1.0 * 3.0 + 0.5 * 3.0 + 0.5 * 3.1) / 2.0 = 3.025
    s = seen(0.3, 3.1, 0.5, "c")
    assert s.position_m == pytest.approx((3.025, 0.0, 1.0), abs=1e-6)
    assert s.confidence == pytest.approx(1.0) and s.vehicles == ("a", "b", "c") and s.observations == 5
    # b again at 0.52 s, x = 5.2: a's view (0.2 s) is older than 0.52 - 0.3 and drops out, b's new view
    # replaces its old one, c's (0.3 s) moves 0.22 s along the velocity fitted to the history
    # (0, 0) (0.1, 1) (0.2, 2) (0.25, 2.5) (0.3, 3.025): least squares 0.58325 / 0.058 = 10.056 m/s.
    velocity = np.polyfit([0.0, 0.1, 0.2, 0.25, 0.3], [0.0, 1.0, 2.0, 2.5, 3.025], 1)[0]
    assert velocity == pytest.approx(0.58325 / 0.058)
    s = seen(0.52, 5.2, 0.5, "b")
    assert s.position_m[0] == pytest.approx((0.5 * (3.1 + velocity * 0.22) + 0.5 * 5.2) / 1.0, abs=1e-5)
    assert s.confidence == pytest.approx(0.5)  # the best view left in the window: a's 1.0 dropped out
    assert s.first_seen_s == 0.0 and s.last_seen_s == 0.52


def test_a_single_vehicles_new_view_replaces_its_old_one():
    live = LiveMap()
    _one_object(live, x=0.0, t=0.0)
    (s,) = live.apply(obs(0.05, [[0.4, 0.0, 1.0]], conf=[0.2])).changed
    assert s.position_m == pytest.approx((0.4, 0.0, 1.0))  # not (0.9 * 0 + 0.2 * 0.4) / 1.1
    assert s.confidence == pytest.approx(0.2)


@pytest.mark.parametrize("t0", [0.0, 7.0])
def test_velocity_is_zero_until_the_history_spans_the_minimum(t0):
    live = LiveMap()  # trajectory_min_span_s 0.15
    for t, x in ((t0, 0.0), (t0 + 0.1, 1.0)):
        (s,) = live.apply(obs(t, [[x, 0.0, 1.0]], classes=[CAR])).changed
    assert s.velocity_mps == (0.0, 0.0, 0.0)  # 0.1 s of history
    (s,) = live.apply(obs(t0 + 0.15, [[1.5, 0.0, 1.0]], classes=[CAR])).changed
    assert s.velocity_mps == pytest.approx((10.0, 0.0, 0.0))


def test_velocity_is_clamped_to_the_maximum_speed():
    from livemap.map import MAX_SPEED_MPS

    live = LiveMap(MapConfig(matching=MatchingConfig(geo_weight_per_m2=0.0001)))  # joins 70 m jumps
    for k in range(3):  # 700 m/s along (2, 3, 6) / 7
        (s,) = live.apply(obs(0.1 * k, [[20.0 * k, 30.0 * k, 1.0 + 60.0 * k]], classes=[CAR])).changed
    assert s.velocity_mps == pytest.approx(tuple(MAX_SPEED_MPS * np.array([2.0, 3.0, 6.0]) / 7.0))


# ------------------------------------------------------------------ expiry, deltas, replica


def test_expiry_is_strictly_after_the_ttl_and_a_new_sighting_renews_it():
    live = LiveMap(MapConfig(ttl_s=0.5))
    kept = _one_object(live, x=0.0)
    renewed = _one_object(live, x=50.0)
    assert live.apply(obs(0.4, [[50.0, 0.0, 1.0]])).changed[0].id == renewed
    assert live.apply(obs(0.5, [])).removed == ()  # seen 0.5 s ago: not yet expired
    assert live.match(obs(0.5, [[0.0, 0.0, 1.0]])).object_ids == [kept]  # and still matched
    assert live.apply(obs(0.5001, [])).removed == (kept,)
    assert live.apply(obs(0.9, [])).removed == ()  # renewed at 0.4: its stale 0.0 s entry is skipped
    assert live.apply(obs(0.9002, [])).removed == (renewed,) and len(live) == 0
    assert live.counters["objects_expired"] == 2


def test_matching_ignores_objects_past_the_ttl_before_they_are_removed():
    live = LiveMap(MapConfig(ttl_s=0.5))
    _one_object(live)
    replica = LocalMapReplica(MapConfig(ttl_s=0.5))
    replica.load_snapshot(live.snapshot())
    probe = obs(0.6, [[0.0, 0.0, 1.0]])
    assert live.match(probe).object_ids == replica.match(probe).object_ids == [None]
    assert len(live) == 1 and len(replica.states) == 1  # still held: removal comes with the next delta


def test_delta_names_its_frame_and_carries_changes_in_detection_order_and_removals():
    live = LiveMap(MapConfig(ttl_s=0.5))
    d1 = live.apply(obs(0.0, [[0, 0, 1], [10, 0, 1], [20, 0, 1]], frame="f1"))
    assert (d1.version, d1.t_s, d1.frames, d1.removed) == (1, 0.0, ("f1",), ())
    assert [s.id for s in d1.changed] == [1, 2, 3] and [s.observations for s in d1.changed] == [1, 1, 1]
    d2 = live.apply(obs(0.4, [[20.1, 0, 1], [0.1, 0, 1]], frame="f2"))
    assert [s.id for s in d2.changed] == [3, 1] and [s.observations for s in d2.changed] == [2, 2]
    d3 = live.apply(obs(0.6, [[30, 0, 1]], frame="f3"))  # 2 (seen at 0.0) expires
    assert (d3.version, d3.removed, [s.id for s in d3.changed]) == (3, (2,), [4])
    d4 = live.apply(obs(1.0, [], frame="f4"))
    assert (d4.version, d4.removed, d4.changed) == (4, (1, 3), ())
    assert {k: live.counters[k] for k in ("frames_applied", "objects_created", "objects_expired")} == \
        {"frames_applied": 4, "objects_created": 4, "objects_expired": 3}
    snap = live.snapshot()
    assert (snap.version, snap.t_s, [s.id for s in snap.objects]) == (4, 1.0, [4])


def _states_without_features(states):
    from dataclasses import replace

    return {s.id: replace(s, new_feature=None) for s in states}


def test_replica_ignores_duplicates_and_refuses_gaps_unchanged():
    live, replica = LiveMap(), LocalMapReplica()
    deltas = [live.apply(obs(0.1 * k, [[0.1 * k, 0.0, 1.0]])) for k in range(4)]
    assert replica.apply(deltas[0]) and replica.apply(deltas[1])
    before = dict(replica.states)
    assert replica.apply(deltas[1]) is True and replica.apply(deltas[0]) is True  # already applied
    assert replica.version == 2 and replica.states == before and replica.gaps == 0
    assert replica.apply(deltas[3]) is False and replica.apply(deltas[3]) is False
    assert replica.version == 2 and replica.states == before and replica.gaps == 2
    assert replica.apply(deltas[2]) and replica.apply(deltas[3]) and replica.version == 4
    assert replica.states == _states_without_features(live.objects())


def test_replica_from_a_snapshot_then_the_deltas_after_it_equals_the_map():
    """A vehicle that missed deltas loads a snapshot, then applies the deltas that arrived meanwhile (those
    after the snapshot's version; older ones are already in it): it must hold the edge's map."""
    live = LiveMap(MapConfig(ttl_s=0.3))
    deltas = [live.apply(obs(0.1 * k, [[0.2 * k, 0.0, 1.0], [5.0 + 3 * k, 0.0, 1.0]])) for k in range(8)]
    replica = LocalMapReplica(MapConfig(ttl_s=0.3))
    assert replica.apply(deltas[0]) and replica.apply(deltas[3]) is False
    later = LiveMap(MapConfig(ttl_s=0.3))  # the map as it was at version 5, rebuilt from the same frames
    for k in range(5):
        later.apply(obs(0.1 * k, [[0.2 * k, 0.0, 1.0], [5.0 + 3 * k, 0.0, 1.0]]))
    replica.load_snapshot(later.snapshot())
    assert replica.version == 5
    for d in deltas[2:]:  # the buffered deltas 3..8; 3..5 are in the snapshot
        assert replica.apply(d)
    assert replica.version == 8 and replica.states == _states_without_features(live.objects())
    assert set(replica.store.slot_of) == {s.id for s in live.objects()}
    probe = obs(0.8, [[1.6, 0.0, 1.0], [26.0, 0.0, 1.0], [50.0, 0.0, 1.0]])
    assert replica.match(probe).object_ids == live.match(probe).object_ids


def test_snapshot_carries_each_objects_features_oldest_first():
    config = MapConfig(max_features_per_object=2, matching=MatchingConfig(vae_weight=0.1))
    live = LiveMap(config, FEATURE_LATENT, latent_dim=2)
    features = [np.array([[float(k), 0.0]], np.float32) for k in range(4)]
    for k in range(3):
        obj_id = _one_object(live, features=features[k] * 3, t=0.05 * k)
    snap = live.snapshot()
    assert [f.tolist() for f in snap.features[obj_id]] == [[3.0, 0.0], [6.0, 0.0]]  # 0 is gone: 2 kept
    replica = LocalMapReplica(config, FEATURE_LATENT, latent_dim=2)
    replica.load_snapshot(snap)
    slot = replica.store.slot_of[obj_id]
    assert replica.store.latents(slot).tolist() == [[3.0, 0.0], [6.0, 0.0]]
    # The next feature replaces the oldest, in the replica as in the map.
    assert replica.apply(live.apply(obs(0.15, [[0.0, 0.0, 1.0]], features=features[3] * 3)))
    assert replica.store.latents(slot).tolist() == [[6.0, 0.0], [9.0, 0.0]]
    assert live.store.latents(live.store.slot_of[obj_id]).tolist() == [[6.0, 0.0], [9.0, 0.0]]
    # 1.8 m away (3.24) with the evicted feature 3: 0.1 x 3^2 from 6 makes 4.14, new, in both (with 3 still
    # stored it would join, and so it would without any stored feature: geo alone).
    probe = obs(0.2, [[1.8, 0.0, 1.0]], features=np.array([[3.0, 0.0]], np.float32))
    assert replica.match(probe).object_ids == live.match(probe).object_ids == [None]


# ------------------------------------------------------------------ what is reported


def _state(obj_id, cls, x, observations=3, last_seen_s=1.0, velocity=(0.0, 0.0, 0.0), y=0.0):
    from livemap.map import ObjectState

    return ObjectState(obj_id, CLASS_INDEX[cls], (x, y, 1.0), velocity, 0.9, 0.0, last_seen_s, ("a",), observations)


def test_reported_view_boundaries_of_confirmation_and_coasting():
    from livemap.map import reported_view

    config = MapConfig(report_min_observations=3, report_coast_s=0.1)
    states = [_state(1, "car", 0.0, observations=3, velocity=(10.0, -2.0, 0.0)), _state(2, "car", 20.0, 2)]
    assert [s.id for s in reported_view(states, 1.0, config)] == [1]  # 3 confirms, 2 does not
    (coasted,) = reported_view(states, 1.1, config)  # exactly report_coast_s unseen: still reported
    assert coasted.position_m == pytest.approx((1.0, -0.2, 1.0))  # moved 0.1 s along its velocity
    assert reported_view(states, 1.1001, config) == []
    # A state from the future (another vehicle's clock) is not moved backwards.
    assert reported_view(states, 0.9, config)[0].position_m == (0.0, 0.0, 1.0)


@pytest.mark.parametrize("a, b, gap_m, one", [
    ("person", "person", 0.54, True), ("person", "person", 0.56, False),  # person footprint width 0.55 m
    ("car", "truck", 2.39, True), ("car", "truck", 2.41, False),  # one group: the wider width, truck 2.4
    ("car", "person", 0.1, False),  # other groups: both
])
def test_reported_view_duplicate_rule_at_the_footprint_width(a, b, gap_m, one):
    from livemap.map import reported_view

    config = MapConfig(report_duplicate_width_fraction=1.0)
    states = [_state(1, a, 0.0, observations=3), _state(2, b, gap_m, observations=4)]
    assert [s.id for s in reported_view(states, 1.0, config)] == ([2] if one else [1, 2])  # more detections win


def test_unique_by_footprint_keeps_what_only_a_dropped_item_overlapped():
    from livemap.map import unique_by_footprint

    car = CLASS_INDEX["car"]  # 1.8 m wide
    positions = np.array([[0.0, 0, 0], [1.5, 0, 0], [3.0, 0, 0], [3.0, 1.0, 0]])
    # A (priority 3) drops B (1.5 m); C is 1.5 m from B, which is not kept, and 3 m from A: kept; D is 1 m
    # from C, which has the higher priority: dropped.
    keep = unique_by_footprint(positions, np.full(4, car), np.array([3.0, 2.0, 1.0, 0.5]), 1.0)
    assert keep.tolist() == [True, False, True, False]
    # Equal priorities: input order.
    assert unique_by_footprint(positions[:2], np.full(2, car), np.ones(2), 1.0).tolist() == [True, False]
    assert unique_by_footprint(positions[:2][::-1], np.full(2, car), np.ones(2), 1.0).tolist() == [True, False]
    # A smaller fraction, 0.8 x 1.8 = 1.44 m: A, B and C, 1.5 m apart, are all kept; D, 1 m from C, is not.
    assert unique_by_footprint(positions, np.full(4, car), np.array([3.0, 2.0, 1.0, 0.5]), 0.8).tolist() == \
        [True, True, True, False]


@pytest.mark.parametrize("config", [MapConfig(history_len=3), MapConfig(trajectory_window_s=0.25)],
                         ids=["history_len", "trajectory_window_s"])
def test_velocity_is_fitted_to_the_recent_history_only(config):
    # x = 0, 1, 2, 4 at t = 0, 0.1, 0.2, 0.3. The last three points (the three the history holds, or those
    # within 0.25 s) fit 15 m/s: ((-0.1)(-4/3) + 0.1 (5/3)) / 0.02; all four would fit 13 m/s.
    live = LiveMap(config)
    for t, x in ((0.0, 0.0), (0.1, 1.0), (0.2, 2.0), (0.3, 4.0)):
        (s,) = live.apply(obs(t, [[x, 0.0, 1.0]], classes=[CAR])).changed
    assert s.velocity_mps == pytest.approx((15.0, 0.0, 0.0))
    assert np.polyfit([0.0, 0.1, 0.2, 0.3], [0.0, 1.0, 2.0, 4.0], 1)[0] == pytest.approx(13.0)


def test_proposals_at_the_same_version_are_taken_as_given_and_invalid_ones_rematched():
    car = CLASS_INDEX["car"]
    live = LiveMap()
    a, b = (s.id for s in live.apply(obs(0.0, [[0, 0, 1], [5, 0, 1]], classes=[car, PERSON])).changed)
    # Valid proposals are the vehicle's matching and are used as they are, even where the edge would differ.
    probe = obs(0.1, [[0.1, 0, 1]], classes=[car])
    assert live.match(probe).object_ids == [a]
    (s,) = live.apply(probe, [None], proposals_version=live.version).changed
    assert s.id not in (a, b) and live.counters["proposals_accepted"] == 1 and len(live) == 3
    # The same object proposed twice, or an object of another class group: re-matched here.
    two = obs(0.2, [[0.0, 0, 1], [5.1, 0, 1]], classes=[car, PERSON])
    live.apply(two, [a, a], proposals_version=live.version)
    assert live.counters["proposals_rematched"] == 1 and len(live) == 3
    wrong_group = obs(0.3, [[5.2, 0, 1]], classes=[PERSON])
    (s,) = live.apply(wrong_group, [a], proposals_version=live.version).changed  # a is a car
    assert s.id == b and live.counters["proposals_rematched"] == 2
    wrong_length = obs(0.4, [[5.3, 0, 1]], classes=[PERSON])
    live.apply(wrong_length, [b, None], proposals_version=live.version)
    assert live.counters["proposals_rematched"] == 3 and live.counters["proposals_accepted"] == 1


def test_unique_by_footprint_at_exactly_the_distance_keeps_both():
    from livemap.map import unique_by_footprint

    # 2.5 x the car's 1.8 m is 4.5 m, exactly, and so is the distance: "closer than" it is not.
    car = CLASS_INDEX["car"]
    at = np.array([[0.0, 0.0, 0.0], [4.5, 0.0, 0.0]])
    assert unique_by_footprint(at, np.full(2, car), np.ones(2), 2.5).tolist() == [True, True]
    assert unique_by_footprint(at * 0.999, np.full(2, car), np.ones(2), 2.5).tolist() == [True, False]


@pytest.mark.parametrize("direction", [(1.0, 1.0, 0.0), (1.0, 0.0, 1.0), (0.0, 1.0, 1.0)])
def test_index_keeps_an_object_that_walks_away_from_where_it_was_indexed(direction):
    """Steps of 1.9 m (inside the 2 m gate) in quick succession take an object further from its indexed
    position than the gate; the index must widen its query by that drift (in every axis) or rebuild, and
    give brute force's answer: one object all along."""
    step = 1.9 * np.asarray(direction) / np.linalg.norm(direction)
    indexed, brute = LiveMap(), LiveMap()
    for k in range(8):
        probe = obs(0.01 * k, [np.array([0.0, 0.0, 1.0]) + k * step])
        assert [s.id for s in indexed.apply(probe, use_index=True).changed] == [1], k
        assert [s.id for s in brute.apply(probe, use_index=False).changed] == [1], k


def test_class_vote_keeps_the_first_class_on_a_tie():
    live = LiveMap()
    obj_id = _one_object(live, CAR)
    (s,) = live.apply(obs(0.1, [[0.1, 0.0, 1.0]], classes=[CLASS_INDEX["truck"]], conf=[0.9])).changed
    assert s.id == obj_id and s.cls == CAR  # 0.9 against 0.9: not more support, no change


def test_window_boundaries_are_inclusive():
    """Times and windows exact in binary, so the boundary is hit exactly: a view exactly combine_window_s
    old still combines, a history point exactly trajectory_window_s old is still fitted."""
    live = LiveMap(MapConfig(combine_window_s=0.25))
    live.apply(obs(0.25, [[0.0, 0.0, 1.0]], conf=[1.0], vehicle="a"))
    (s,) = live.apply(obs(0.5, [[0.5, 0.0, 1.0]], conf=[1.0], vehicle="b")).changed
    assert s.position_m == pytest.approx((0.25, 0.0, 1.0))  # (0 + 0.5) / 2; without a's view: 0.5
    # A truck (3 m threshold) at x = 0, 2.5, 5, 10 at t = 0, 0.25, 0.5, 0.75 with a 0.5 s window: the fit
    # is over the last three, ((-0.25)(-10/3) + 0.25 (25/6)) / 0.125 = 15 m/s (the last two: 20).
    live = LiveMap(MapConfig(trajectory_window_s=0.5))
    for t, x in ((0.0, 0.0), (0.25, 2.5), (0.5, 5.0), (0.75, 10.0)):
        (s,) = live.apply(obs(t, [[x, 0.0, 1.0]], classes=[CLASS_INDEX["truck"]])).changed
    assert s.id == 1 and s.velocity_mps == pytest.approx((15.0, 0.0, 0.0))


def test_class_scale_divides_the_geo_term_and_the_feature_term_adds_to_it():
    # A truck (scale 1.5 m), vae_weight 1, a stored feature 1 away from the detection's: inside the 3 m gate
    # the cost is d^2 / 2.25 + 1, so 2.4 m joins (3.56) and 2.7 m does not (4.24).
    truck = CLASS_INDEX["truck"]
    live = LiveMap(MapConfig(matching=MatchingConfig(vae_weight=1.0)), FEATURE_LATENT, latent_dim=2)
    obj_id = _one_object(live, truck, features=np.zeros((1, 2), np.float32))
    look = np.array([[1.0, 0.0]], np.float32)
    assert live.match(obs(0.1, [[2.4, 0, 1]], classes=[truck], features=look)).object_ids == [obj_id]
    assert live.match(obs(0.1, [[2.7, 0, 1]], classes=[truck], features=look)).object_ids == [None]


def test_match_reports_how_many_candidates_it_weighed():
    live = LiveMap()
    assert live.match(obs(0.0, [[0.0, 0.0, 1.0]])).candidates == 0  # an empty map
    live.apply(obs(0.0, [[0.0, 0, 1], [1.5, 0, 1], [30.0, 0, 1]]))
    result = live.match(obs(0.1, [[0.7, 0.0, 1.0]]))  # within the 2 m gate of the first two only
    assert result.candidates == 2 and result.object_ids == [1]
    assert live.match(obs(0.1, [[60.0, 0.0, 1.0]])).candidates == 0
