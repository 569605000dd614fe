"""Exact expectations for livemap/map.py that its mutation run (docs/mutation-testing.md) found untested: the
footprint rule's mask and precision, proposals checked against the matching gate at the frame's prediction,
the cell bound at exactly its size and after expiry, ORB costs of the detections after one without
descriptors, the snapshot's features, and the dtype of what an object stores."""

import numpy as np
import pytest

from livemap.classes import CLASS_INDEX
from livemap.config import MapConfig
from livemap.map import (FEATURE_LATENT, FEATURE_ORB, FrameObservations, LiveMap, ObjectState, reported_view,
                         unique_by_footprint)

CAR, PERSON = CLASS_INDEX["car"], CLASS_INDEX["person"]


def obs(t, positions, classes=None, features=None, vehicle="v0"):
    positions = np.asarray(positions, np.float32).reshape(-1, 3)
    n = len(positions)
    classes = np.full(n, PERSON, np.int32) if classes is None else np.asarray(classes, np.int32)
    return FrameObservations(f"{vehicle}:{t}", vehicle, t, classes, positions, np.full(n, 0.9, np.float32), features)


# ------------------------------------------------------------------ the footprint rule (unique_by_footprint)


@pytest.mark.parametrize("positions, width_fraction, expected", [
    ([[0.0, 0.0, 0.0]], 1.0, [True]),  # one item
    ([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]], 0.0, [True, True]),  # the rule off
    ([[0.0, 0.0, 0.0], [50.0, 0.0, 0.0]], 1.0, [True, True]),  # no pair within reach
    ([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]], 1.0, [True, False]),  # one pair
], ids=["one", "off", "no-pairs", "a-pair"])
def test_unique_by_footprint_gives_a_boolean_mask_on_every_path(positions, width_fraction, expected):
    # The pipeline indexes with it and inverts it (~unique): a float mask of ones would break both.
    keep = unique_by_footprint(np.array(positions), np.full(len(positions), CAR), np.ones(len(positions)),
                               width_fraction)
    assert keep.dtype == np.bool_ and keep.tolist() == expected
    assert (~keep).tolist() == [not k for k in expected]


def test_unique_by_footprint_takes_unsigned_and_list_inputs_at_their_values():
    # Priorities 0 and 1 as uint8: negated unconverted, 0 would stay 0 and 1 wrap to 255 (the 0 first).
    pair = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]])
    assert unique_by_footprint(pair, np.full(2, CAR), np.array([0, 1], np.uint8), 1.0).tolist() == [False, True]
    # Class ids as a plain list, without class groups.
    assert unique_by_footprint(pair, [CAR, CAR], [2.0, 1.0], 1.0).tolist() == [True, False]


def test_unique_by_footprint_compares_float32_positions_in_float64():
    # Two cars 1.80000003 m apart in float64: not closer than the car's 1.8 m width, both kept. The float32
    # norm of the same difference rounds to 1.79999995, which is. (A truck far off widens the k-d tree's
    # search to its 2.4 m width, so that the pair reaches the exact test.)
    positions = np.array([[0.0, 0.0, 0.0], [1.729650855064392, 0.49830514192581177, 0.0], [100.0, 0.0, 0.0]],
                         np.float32)
    assert float(np.linalg.norm(positions[1] - positions[0])) < 1.8  # the float32 arithmetic
    assert float(np.linalg.norm(positions[1].astype(np.float64))) == pytest.approx(1.8000000263596347, abs=1e-15)
    classes = np.array([CAR, CAR, CLASS_INDEX["truck"]])
    assert unique_by_footprint(positions, classes, np.array([2.0, 1.0, 1.0]), 1.0).tolist() == [True, True, True]


def test_reported_view_keeps_an_object_at_the_coast_limit_plus_its_tolerance():
    config = MapConfig(report_min_observations=1, report_coast_s=0.1)
    state = ObjectState(1, CAR, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0), 0.9, 0.0, 0.0, ("a",), 1)
    limit = 0.1 + 1e-6  # report_coast_s plus the 1e-6 s for rounding: age equal to it is still within
    assert [s.id for s in reported_view([state], limit, config)] == [1]
    assert reported_view([state], limit + 1e-9, config) == []


# ------------------------------------------------------------------ proposals (partition point 4)


def _walking_person(live):
    """One person at x = 0, 1, 2 at t = 0, 0.1, 0.2: 10 m/s along x from the third view on (span 0.2 s)."""
    for k in range(3):
        live.apply(obs(0.1 * k, [[1.0 * k, 0.0, 1.0]]))
    (state,) = live.objects()
    assert state.id == 1 and state.position_m == pytest.approx((2.0, 0.0, 1.0))
    assert state.velocity_mps == pytest.approx((10.0, 0.0, 0.0))
    return state.id


@pytest.mark.parametrize("t, x, accepted", [
    (0.5, 5.0, True),  # the prediction for 0.5 s: 2 + 10 x 0.3 = 5
    (0.5, 6.9, True),  # 1.9 m ahead of it (the person's gate: 2 m)
    (0.5, 3.1, True),  # 1.9 m behind it
    (0.5, 2.0, False),  # where it was last seen: 3 m from the prediction
    (0.5, 7.1, False),  # 2.1 m
    (0.0, 3.9, True),  # a frame older than the object is not predicted backwards: 1.9 m from x = 2
    (0.3, 2.5, True),  # 0.1 s on: predicted at 3, 0.5 m
], ids=["at", "ahead", "behind", "unmoved", "outside", "older-frame", "short-step"])
def test_a_proposal_is_checked_against_the_objects_prediction_for_the_frame(t, x, accepted):
    live = LiveMap()
    obj_id = _walking_person(live)
    (s,) = live.apply(obs(t, [[x, 0.0, 1.0]]), [obj_id], proposals_version=live.version).changed
    counts = (live.counters["proposals_accepted"], live.counters["proposals_outside_gate"],
              live.counters["proposals_rematched"])
    assert counts == ((1, 0, 0) if accepted else (0, 1, 1))
    if accepted:
        assert s.id == obj_id


def test_a_proposal_at_the_gate_is_taken_and_one_just_beyond_it_is_not():
    # A person's gate is 2 m: a stationary person, proposals 1.99 m and 2.01 m away (in float64 the squared
    # distance 3.9601 and 4.0401 against 4).
    for x, accepted in ((1.99, True), (2.01, False)):
        live = LiveMap()
        obj_id = live.apply(obs(0.0, [[0.0, 0.0, 1.0]])).changed[0].id
        live.apply(obs(0.1, [[x, 0.0, 1.0]]), [obj_id], proposals_version=live.version)
        assert live.counters["proposals_accepted"] == int(accepted), x
        assert live.counters["proposals_outside_gate"] == int(not accepted), x


def test_proposals_of_several_new_objects_are_taken_and_one_object_twice_is_not():
    live = LiveMap()
    a = live.apply(obs(0.0, [[0.0, 0.0, 1.0]])).changed[0].id
    # Two detections both proposed new: two new objects, as proposed (matching would join the first to a).
    d = live.apply(obs(0.1, [[0.1, 0.0, 1.0], [30.0, 0.0, 1.0]]), [None, None], proposals_version=live.version)
    assert [s.id for s in d.changed] == [2, 3] and live.counters["proposals_accepted"] == 1
    # Object a proposed for two detections of its class, both within its gate: refused, re-matched.
    d = live.apply(obs(0.2, [[0.2, 0.0, 1.0], [0.5, 0.0, 1.0]]), [a, a], proposals_version=live.version)
    assert live.counters["proposals_accepted"] == 1 and live.counters["proposals_rematched"] == 1
    assert live.counters["proposals_outside_gate"] == 0 and len({s.id for s in d.changed}) == 2


# ------------------------------------------------------------------ the cell bound


def test_a_cell_at_exactly_its_bound_is_not_shed_when_another_cell_is_over():
    live = LiveMap(MapConfig(max_objects_per_cell=100, cell_m=100.0))
    grid = np.array([[5.0 * (i % 10), 5.0 * (i // 10), 1.0] for i in range(100)])
    live.apply(obs(0.0, grid))  # objects 1..100 in the cell (0, 0): exactly the bound
    live.apply(obs(0.01, grid + [100.0, 0.0, 0.0]))  # 101..200 in the cell (1, 0)
    d = live.apply(obs(0.02, [[195.0, 95.0, 1.0]]))  # 201 in (1, 0): 101 > 100
    # The cell over its bound sheds its two oldest (one over, plus a hundredth of the bound); the full one nothing.
    assert d.removed == (101, 102) and len(live) == 199 and live.counters["objects_shed"] == 2


def test_an_expired_object_no_longer_counts_in_its_cell():
    live = LiveMap(MapConfig(ttl_s=0.5, max_objects_per_cell=2))
    live.apply(obs(0.0, [[0.0, 0.0, 1.0], [10.0, 0.0, 1.0]]))  # 1 and 2 in the cell (0, 0)
    d = live.apply(obs(1.0, [[20.0, 0.0, 1.0]]))  # both expire; 3
    assert d.removed == (1, 2)
    d = live.apply(obs(1.1, [[30.0, 0.0, 1.0]]))  # 4: the cell holds 3 and 4, at its bound, not over it
    assert d.removed == () and len(live) == 2 and live.counters["objects_shed"] == 0


# ------------------------------------------------------------------ features


def test_orb_costs_go_on_after_a_detection_without_descriptors():
    zeros, ones = np.zeros((1, 32), np.uint8), np.full((1, 32), 255, np.uint8)
    live = LiveMap(MapConfig(), feature_kind=FEATURE_ORB)  # orb_weight 2
    a, b = (s.id for s in live.apply(obs(0.0, [[0.0, 0.0, 1.0], [10.0, 0.0, 1.0]], features=[zeros, zeros])).changed)
    # The first detection has no descriptors (geo alone: joins b); the second, 1.9 m from a, looks nothing like
    # it: 3.61 + 2 x 1.0 = 5.61 > 4, new (without its ORB term, 3.61, it would join a).
    probe = obs(0.1, [[10.1, 0.0, 1.0], [1.9, 0.0, 1.0]], features=[np.zeros((0, 32), np.uint8), ones])
    assert live.match(probe).object_ids == [b, None]
    assert live.match(obs(0.1, [[1.9, 0.0, 1.0]], features=[zeros])).object_ids == [a]  # 3.61 + 0


def test_a_snapshot_of_a_map_without_features_carries_none():
    live = LiveMap()
    live.apply(obs(0.0, [[0.0, 0.0, 1.0], [10.0, 0.0, 1.0]]))
    assert live.snapshot().features == {}


def test_a_stored_latent_is_float32_as_the_bank_holds_it():
    live = LiveMap(MapConfig(), FEATURE_LATENT, latent_dim=2)
    (s,) = live.apply(obs(0.0, [[0.0, 0.0, 1.0]], features=np.array([[0.1, 0.2]], np.float64))).changed
    assert s.new_feature.dtype == np.float32
    assert s.new_feature.tolist() == np.array([0.1, 0.2], np.float32).tolist()
    stored = live.store.latents(live.store.slot_of[s.id])
    assert stored.dtype == np.float32 and stored.tolist() == [s.new_feature.tolist()]
    assert [f.dtype for f in live.snapshot().features[s.id]] == [np.float32]  # the bank is float32 from the start


# ------------------------------------------------------------------ combination: class, trust, cells


def test_a_detection_with_zero_confidence_makes_an_object_of_its_own_class():
    live = LiveMap()
    d = live.apply(FrameObservations("f", "v0", 0.0, np.array([CAR], np.int32), np.array([[0.0, 0.0, 1.0]], np.float32),
                                     np.array([0.0], np.float32)))
    assert [s.cls for s in d.changed] == [CAR] and live.store.cls[live.store.slot_of[1]] == CAR


def _second_view(live_config, cls, first, second):
    """Vehicle a sees the object at ``first``, vehicle b at ``second`` (same time): b's view agrees or not."""
    live = LiveMap(live_config)
    live.apply(obs(0.0, [first], classes=[cls], vehicle="a"))
    live.apply(obs(0.0, [second], classes=[cls], vehicle="b"), [1], proposals_version=live.version)
    assert len(live) == 1 and live.counters["proposals_accepted"] == 1
    return (live.counters["views_agreeing"], live.counters["views_disputed"], live.counters["views_disagreeing"],
            live.trust.get("b", 1.0))


@pytest.mark.parametrize("cls, second, agreed", [
    (PERSON, [0.0, 1.0, 1.0], True),  # exactly trust_agree_m (1 m x the person's scale 1): still agrees
    (PERSON, [0.0, -1.5, 1.0], False),  # 1.5 m, on the negative side of y
    (PERSON, [0.0, 0.0, -0.5], False),  # 1.5 m in z
    (CLASS_INDEX["truck"], [1.4, 0.0, 1.0], True),  # a truck's scale 1.5: agrees within 1.5 m
    (CLASS_INDEX["truck"], [1.6, 0.0, 1.0], False),
], ids=["at-the-limit", "negative-y", "z", "truck-inside", "truck-outside"])
def test_a_view_agrees_within_trust_agree_m_times_the_class_scale(cls, second, agreed):
    counts = _second_view(MapConfig(trust_agree_m=1.0), cls, [0.0, 0.0, 1.0], second)
    # two vehicles: a view that agrees keeps b's trust at 1; one that does not is a 1-1 dispute (no third vehicle to
    # say who is right), which moves neither trust (livemap/trust.py)
    assert counts == ((1, 0, 0, 1.0) if agreed else (0, 1, 0, 1.0))


def test_an_object_that_moves_to_another_cell_leaves_its_old_one():
    live = LiveMap(MapConfig(max_objects_per_cell=1, cell_m=10.0))
    live.apply(obs(0.0, [[9.0, 5.0, 1.0]]))  # 1 in the cell (0, 0)
    assert live.apply(obs(0.1, [[10.5, 5.0, 1.0]])).changed[0].id == 1  # 1 moves into (1, 0)
    d = live.apply(obs(0.2, [[5.0, 5.0, 1.0]]))  # 2 in (0, 0): one object there, at its bound
    assert [s.id for s in d.changed] == [2] and d.removed == () and len(live) == 2
    assert live._cells == {(0, 0): {2}, (1, 0): {1}}


# ------------------------------------------------------------------ velocity and the index's reach


def test_views_too_close_in_time_for_a_velocity_give_zero_even_without_a_minimum_span():
    # trajectory_min_span_s 0: two views 1 ms apart pass the span check; their time spread (denominator
    # 2 x 0.0005^2 = 5e-7 s^2) is under the 1e-6 guard: no velocity from them.
    live = LiveMap(MapConfig(trajectory_min_span_s=0.0))
    live.apply(obs(0.0, [[0.0, 0.0, 1.0]]))
    (s,) = live.apply(obs(0.001, [[0.01, 0.0, 1.0]])).changed
    assert s.id == 1 and s.velocity_mps == (0.0, 0.0, 0.0) and live.counters["velocities_clamped"] == 0


def test_a_velocity_at_exactly_its_class_limit_is_not_counted_as_clamped():
    # x = 0, 1, 2 at t = 0, 0.25, 0.5 (exact in binary) fits 4 m/s exactly, a person's limit here.
    live = LiveMap(MapConfig(max_speed_mps={"person": 4.0}))
    for t, x in ((0.0, 0.0), (0.25, 1.0), (0.5, 2.0)):
        (s,) = live.apply(obs(t, [[x, 0.0, 1.0]])).changed
    assert s.velocity_mps == (4.0, 0.0, 0.0) and live.counters["velocities_clamped"] == 0


def test_the_index_reaches_an_object_moving_along_y_to_its_prediction():
    # A person walking 10 m/s along y: 0.4 s after the index was built its prediction is 4 m on, beyond the
    # 2 m gate from where the index has it; the query must widen by its speed (or rebuild) to find it.
    live = LiveMap()
    for k in range(3):
        live.apply(obs(0.1 * k, [[0.0, 1.0 * k, 1.0]]))
    (state,) = live.objects()
    assert state.velocity_mps == pytest.approx((0.0, 10.0, 0.0))
    assert live.match(obs(0.2, [[0.0, 2.0, 1.0]])).object_ids == [1]  # builds the index at t = 0.2
    probe = obs(0.6, [[0.0, 6.0, 1.0]])
    assert live.match(probe).object_ids == live.match(probe, use_index=False).object_ids == [1]


@pytest.mark.parametrize("axis", [0, 1, 2], ids=["x", "y", "z"])
def test_the_index_measures_drift_from_where_it_indexed_an_object_on_the_negative_side(axis):
    """Indexed at -2 m on one axis (at t = 0.01), an object walks 1.9 m steps through 0: its drift from the
    indexed position is 1.9, then 3.8 m, and the fourth detection, 5.7 m from it, lies within the 2 m gate
    plus that drift (5.8). A drift taken from the positions' sum instead (|-0.1 - 2|, |1.8 - 2|: at most
    2.1 m) would miss it, and make it a second object."""
    for use_index in (True, False):
        live = LiveMap()
        for k in range(4):
            position = [0.0, 0.0, 1.0]
            position[axis] = -2.0 + 1.9 * k
            assert [s.id for s in live.apply(obs(0.01 * k, [position]), use_index=use_index).changed] == [1], k


def test_an_unknown_feature_kind_is_refused_by_name():
    with pytest.raises(ValueError, match=r"feature kind must be one of \('none', 'latent', 'orb'\), got 'sift'"):
        LiveMap(feature_kind="sift")


def test_candidates_of_an_empty_map_have_the_shapes_of_a_full_answer():
    slots, predicted, sq_dist = LiveMap().store.candidates(np.zeros((3, 3)), 0.0, 2.0)
    assert (slots.shape, slots.dtype, predicted.shape, sq_dist.shape) == ((0,), np.int64, (0, 3), (3, 0))


def test_an_update_older_than_the_index_drifts_by_its_prediction_for_the_index_time():
    """Indexed at x = 0 for t = 10 (at rest), the object is then updated with a view from t = 9: at x = 1, moving
    +1 m/s in x. For the index's time it is predicted at x = 2, 2 m from where the index holds it: that drift (under
    the 5 m slack, so no rebuild) widens the query, and a point at x = 2 finds it within 0.5 m, as brute force does.
    A drift taken along the velocity backwards (x - v * 1 = 0: no drift) would miss it."""
    live = LiveMap()
    live.apply(obs(10.0, [[0.0, 0.0, 1.0]]))
    store = live.store
    point = np.array([[2.0, 0.0, 1.0]])
    assert store.candidates(np.array([[0.0, 0.0, 1.0]]), 10.0, 0.5)[0].tolist() == [0]  # indexed for t = 10
    slot = store.slot_of[1]
    store.move(slot, np.array([1.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]), 9.0)
    assert store._drift_m == pytest.approx(2.0)
    brute = store.candidates(point, 10.0, 0.5, use_index=False)[0].tolist()
    assert brute == [slot] and store.candidates(point, 10.0, 0.5)[0].tolist() == brute
