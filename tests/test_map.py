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
    assert d1.changed[0].new_feature is not None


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
    assert velocity_x == pytest.approx(10.0, rel=0.05)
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
