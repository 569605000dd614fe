"""HEAD, LiveMap-Lite and D-HEAD on hand-made fleets: who is scheduled (what aor_schedule says, hand-checked),
x = 0 for the others, the learned y on the one state layout, D-HEAD's linear prediction from the edge's
fleet records and its asynchronous rescheduling, and the configuration errors naming their keys."""

import numpy as np
import pytest

from livemap.classes import CLASS_INDEX
from livemap.config import (ConfigError, DHeadChooserConfig, DHeadPolicyConfig, EdgeConfig, HeadPolicyConfig,
                            LitePolicyConfig, VehicleConfig, validate_config)
from livemap.control import build_chooser, build_policy
from livemap import wire
from livemap.control.dhead import DHeadChooser, DHeadPolicy, FleetEstimate, predict_next
from livemap.control.head import HeadPolicy, LitePolicy
from livemap.control.learned import LearnedPolicy
from livemap.control.policy import Decision, FleetRecord, StaticPolicy, VehicleReport
from livemap.control.scheduling import aor_schedule
from livemap.control.state import STATE_NAMES, SystemState, state_vector
from livemap.map import ObjectState
from edge_server.control import ControlPlane


class Recorder:
    """A learned policy that answers ``y`` and keeps the states it was asked about."""

    def __init__(self, y=3):
        self.y, self.states = y, []

    def choose(self, states):
        states = np.array(states, np.float32, ndmin=2)
        self.states.extend(states)
        return [self.y] * len(states)


def column(states, name):
    return [float(s[STATE_NAMES.index(name)]) for s in states]


def report(v, x, y, r=10.0, **kw):
    return VehicleReport(v, r, position_m=(x, y), **kw)


def test_head_schedules_what_aor_schedule_says_and_answers_x_0_to_the_others():
    # a and b share one circle, c is alone: pruning drops a (the first of the highest AoR), then b and c each hold
    # half the union and stay (beta 0.8)
    reports = {"a": report("a", 0, 0), "b": report("b", 0, 0, frames_in_flight=1), "c": report("c", 100, 0)}
    np.testing.assert_array_equal(aor_schedule([[0, 0], [0, 0], [100, 0]], [10, 10, 10], 0.8), [False, True, True])
    learned = Recorder(y=2)
    head = HeadPolicy(learned, HeadPolicyConfig(interval_s=2.0))
    assert head.decide(reports, 0.0) == {"a": Decision(0, 4), "b": Decision(1, 2), "c": Decision(1, 2)}
    assert column(learned.states, "connected_vehicles") == [2, 2]  # b and c, in id order
    assert column(learned.states, "queued_vehicles") == [1, 1]  # b has a frame in flight
    assert column(learned.states, "edge_servers") == [5, 5]


def test_head_keeps_its_schedule_for_its_period_and_places_a_new_vehicle_at_once():
    head = HeadPolicy(Recorder(), HeadPolicyConfig(interval_s=2.0))
    head.decide({"a": report("a", 0, 0), "b": report("b", 0, 0), "c": report("c", 100, 0)}, 0.0)
    apart = {"a": report("a", -300, 0), "b": report("b", 0, 0), "c": report("c", 100, 0)}
    assert head.decide(apart, 1.9)["a"].x == 0  # moved away, but the schedule stands until t = 2
    assert head.decide(apart, 2.0)["a"].x == 1  # rescheduled: a covers its own circle now
    assert head.next_schedule_s == 4.0
    joined = {**apart, "d": report("d", 100, 0)}  # d shares c's circle: placed at once, between periods
    decisions = head.decide(joined, 2.5)
    assert (decisions["c"].x, decisions["d"].x) == (0, 1)
    unplaced = head.decide({**joined, "e": VehicleReport("e", 10.0)}, 2.6)
    assert unplaced["e"] == Decision(1, 3)  # no position yet: scheduled, so that its frames come


def test_lite_schedules_everyone():
    learned = Recorder(y=4)
    lite = LitePolicy(learned, LitePolicyConfig())
    assert lite.decide({"a": report("a", 0, 0), "b": report("b", 0, 0)}, 0.0) == {"a": Decision(1, 4),
                                                                                   "b": Decision(1, 4)}
    assert column(learned.states, "connected_vehicles") == [2, 2]


def make_policy_file(path):
    from models.dqn import DqnAgent, DqnConfig, export_policy

    agent = DqnAgent(len(STATE_NAMES), 5, DqnConfig(seed=4), state_mean=np.zeros(len(STATE_NAMES)),
                     state_std=np.full(len(STATE_NAMES), 20.0))
    export_policy(agent, path, state_names=list(STATE_NAMES), action_partitions=[0, 1, 2, 3, 4], version="t")


def test_head_from_its_configuration_runs_the_onnx_policy_on_the_state(tmp_path):
    make_policy_file(tmp_path / "p.onnx")
    head = build_policy(HeadPolicyConfig(policy=tmp_path / "p.onnx", edge_servers=3, uplink_bandwidth_mhz=1.0))
    rng = np.random.default_rng(0)
    reports = {f"v{i}": report(f"v{i}", float(x), float(y), latency_ms_last=float(l), y_last=int(k))
               for i, (x, y, l, k) in enumerate(zip(rng.uniform(0, 60, 12), rng.uniform(0, 60, 12),
                                                    rng.uniform(100, 9000, 12), rng.integers(0, 5, 12)))}
    decisions = head.decide(reports, 0.0)
    ids = sorted(reports)
    mask = aor_schedule([reports[v].position_m for v in ids], [10.0] * 12, 0.8)
    assert [decisions[v].x for v in ids] == mask.astype(int).tolist()
    system = SystemState(3, 1.0, int(mask.sum()), 0, 1.0, 0.1)
    runner = LearnedPolicy(tmp_path / "p.onnx")
    expected = runner.choose(np.stack([state_vector(reports[v], system) for v, keep in zip(ids, mask) if keep]))
    assert [decisions[v].y for v, keep in zip(ids, mask) if keep] == expected
    assert {decisions[v] for v, keep in zip(ids, mask) if not keep} == {Decision(0, 4)}


# ---------------------------------------------------------------------------------------------- D-HEAD

CAR = CLASS_INDEX["car"]


def rec(v, x, y, r=10.0, t_s=10.0):
    return FleetRecord(v, (x, y), r, t_s)


def test_dhead_predicts_the_fleet_linearly_from_its_records():
    assert predict_next((1.0, 2.0), (3.0, 5.0)) == (5.0, 8.0) and predict_next(None, (3.0, 5.0)) == (3.0, 5.0)
    estimate = FleetEstimate()
    estimate.observe([rec("a", 0.0, 0.0, t_s=10.0), rec("b", 50.0, 0.0, 20.0, t_s=10.0)])
    ids, centres, radii = estimate.predicted()
    assert ids == ["a", "b"] and radii.tolist() == [10.0, 20.0]
    np.testing.assert_array_equal(centres, [[0.0, 0.0], [50.0, 0.0]])  # one record each: where it was
    estimate.observe([rec("a", 1.0, 2.0, t_s=10.5), rec("b", 50.0, 2.0, 20.0, t_s=10.5)])
    np.testing.assert_array_equal(estimate.predicted()[1], [[2.0, 4.0], [50.0, 4.0]])
    # a's report repeated (same t_s: it has not moved a slot on), b's older one ignored, c new
    estimate.observe([rec("a", 1.0, 2.0, t_s=10.5), rec("b", 50.0, 9.0, 20.0, t_s=10.0), rec("c", 7.0, 7.0)])
    np.testing.assert_array_equal(estimate.predicted()[1], [[2.0, 4.0], [50.0, 4.0], [7.0, 7.0]])
    estimate.observe([rec("b", 50.0, 3.0, 20.0, t_s=11.0)])  # a and c left the fleet: forgotten
    ids, centres, _ = estimate.predicted()
    assert ids == ["b"] and centres.tolist() == [[50.0, 4.0]]  # 2 g(t) - g(t-1): 2 x 3 - 2


def test_dhead_ignores_a_background_car_the_edge_does_not_count_as_connected():
    # The vehicle v1 at (2, 5), radius 10; a background car 5 m from it, at (2, 0), is in the map (the replica)
    # but is no connected vehicle; v3 is far. v1 is alone on its circle: leaving would keep 314.16 of 628.32 m2
    # (0.5 < beta 0.8), so it offloads. Counted as a vehicle of its radius, the car would cover all but the
    # 98.95 m2 v1 holds alone (a circle minus the 215.21 m2 lens at 5 m): 0.864 of the union, and v1 would leave.
    plane = ControlPlane(StaticPolicy(1, 3), interval_s=2.0, vehicle_timeout_s=5.0)
    for v, xy in (("v1", (2.0, 5.0)), ("v3", (50.0, 0.0))):
        plane.on_request(VehicleReport(v, 10.0, position_m=xy, t_s=10.0), now_s=1.0)
    replica = [ObjectState(id=1, cls=CAR, position_m=(2.0, 0.0, 0.0), velocity_mps=(0.0, 0.0, 0.0), confidence=0.9,
                           first_seen_s=0.0, last_seen_s=10.0, vehicles=("v1",))]
    assert [o.position_m[:2] for o in replica] == [(2.0, 0.0)]  # what the map holds; the fleet does not
    fleet = plane.fleet("v1", now_s=1.0)
    assert fleet == (rec("v1", 2.0, 5.0), rec("v3", 50.0, 0.0))
    sent = wire.decode(wire.encode(wire.ControlResponse(1, Decision(1, 3), "e", fleet)))
    assert sent.fleet == fleet
    learned = Recorder(y=2)
    chooser = DHeadChooser(learned, DHeadChooserConfig(beta=0.8))
    chooser.observe(sent.fleet)
    me = VehicleReport("v1", 10.0, position_m=(2.0, 5.0), t_s=10.0)
    assert chooser.choose(me) == Decision(1, 2)
    assert column(learned.states, "connected_vehicles") == [2]  # v1 and v3
    # A connected vehicle where the car is: v1 and v2 tie on AoR, v1 (first by id) goes first and may (0.864)
    plane.on_request(VehicleReport("v2", 10.0, position_m=(2.0, 0.0), t_s=10.0), now_s=1.5)
    chooser.observe(wire.decode(wire.encode(wire.ControlResponse(2, Decision(1, 3), "e",
                                                                 plane.fleet("v1", 1.5)))).fleet)
    assert chooser.choose(VehicleReport("v1", 10.0, position_m=(2.0, 5.0), t_s=10.0, frames=1)) == Decision(0, 4)


def test_dhead_takes_each_vehicles_radius_from_its_record():
    # v1 (2, 5) r 10; v2 at (2, 0) with radius 4 lies inside v1's circle (5 + 4 < 10); v3 far. With the true
    # radii v1 and v2 tie on AoR (e = 50.27 / 314.16 each); v1 first: leaving keeps 364.42 of 628.32 m2 (0.58):
    # it stays, and v2 (nothing of its own) goes. Had v1 given v2 its own radius 10 it would have left (0.864).
    fleet = [rec("v1", 2.0, 5.0), rec("v2", 2.0, 0.0, r=4.0), rec("v3", 50.0, 0.0)]
    estimate = FleetEstimate()
    estimate.observe(fleet)
    assert estimate.schedule(0.8) == {"v1": True, "v2": False, "v3": True}
    same_radius = FleetEstimate()
    same_radius.observe([rec("v1", 2.0, 5.0), rec("v2", 2.0, 0.0), rec("v3", 50.0, 0.0)])
    assert same_radius.schedule(0.8) == {"v1": False, "v2": True, "v3": True}
    for v, x in (("v1", 1), ("v2", 0), ("v3", 1)):  # every vehicle of the fleet prunes the same layout: they agree
        chooser = DHeadChooser(Recorder(y=2), DHeadChooserConfig(beta=0.8))
        chooser.observe(fleet)
        assert chooser.choose(VehicleReport(v, 10.0, position_m=(0.0, 0.0))).x == x


def test_dhead_reschedules_when_its_last_offloading_completes_and_adds_itself_if_not_yet_in_the_fleet():
    learned = Recorder(y=4)
    strict = DHeadChooser(learned, DHeadChooserConfig(beta=0.9))
    loose = DHeadChooser(Recorder(), DHeadChooserConfig(beta=0.8))
    for c in (strict, loose):  # "me" is not in the fleet yet: it adds itself at its own position and radius
        c.observe([rec("other", 2.0, 0.0), rec("far", 50.0, 0.0)])
    me = VehicleReport("me", 10.0, position_m=(2.0, 5.0), frames=0)
    assert loose.choose(me, None) == Decision(0, 4)  # 0.864 >= 0.8 (me and other tie on AoR; "me" goes first)
    assert strict.choose(me, None) == Decision(1, 4)  # 0.864 < 0.9: it must offload
    assert column(learned.states, "connected_vehicles") == [3] and column(learned.states, "queued_vehicles") == [3]
    assert strict.schedules == 1
    strict.observe([])  # the others left the fleet
    in_flight = VehicleReport("me", 10.0, position_m=(2.0, 5.0), frames=1, frames_in_flight=1)
    assert strict.choose(in_flight, None) == Decision(1, 4) and strict.schedules == 1  # not completed yet
    done = VehicleReport("me", 10.0, position_m=(2.0, 5.0), frames=1)
    assert strict.choose(done, None) == Decision(1, 4) and strict.schedules == 2
    assert column(learned.states, "connected_vehicles")[-1] == 1  # alone in its estimate now
    nowhere = DHeadChooser(Recorder(), DHeadChooserConfig(beta=0.8))
    nowhere.observe([rec("other", 2.0, 0.0)])
    assert nowhere.choose(VehicleReport("me", 10.0), None).x == 1 and nowhere.connected == 2  # unplaced: offloads


def test_dhead_as_the_simulators_policy_prunes_one_shared_estimate_of_the_fleet():
    policy = DHeadPolicy(Recorder(), DHeadPolicyConfig(beta=0.8))
    reports = {"a": report("a", 0, 0, t_s=0.0), "b": report("b", 0, 5.0, t_s=0.0), "c": report("c", 100, 0, t_s=0.0)}
    # a and b overlap: a (first of the tied AoR) may leave (0.864 >= 0.8) and b then must stay: the two agree
    assert policy.decide(reports, 0.0) == {"a": Decision(0, 4), "b": Decision(1, 3), "c": Decision(1, 3)}
    assert set(policy.choosers) == {"a", "b", "c"}
    assert all(c.estimate is policy.estimate for c in policy.choosers.values())
    # a moves away 50 m per slot: predicted at (-100, 0) next, it must offload; b may leave? No: b alone now
    moved = {"a": report("a", -50, 0, t_s=2.0), "b": report("b", 0, 5.0, t_s=2.0), "c": report("c", 100, 0, t_s=2.0)}
    assert {v: d.x for v, d in policy.decide(moved, 2.0).items()} == {"a": 1, "b": 1, "c": 1}
    np.testing.assert_array_equal(policy.estimate.predicted()[1], [[-100.0, 0.0], [0.0, 5.0], [100.0, 0.0]])


def test_the_configuration_errors_name_their_keys(tmp_path):
    with pytest.raises(ConfigError, match=r"control\.policy\.beta: Input should be less than or equal to 1"):
        validate_config(EdgeConfig, {"control": {"policy": {"type": "head", "beta": 2}}}, "edge.yaml")
    with pytest.raises(ConfigError, match=r"unknown key 'control\.policy\.interval'"):
        validate_config(EdgeConfig, {"control": {"policy": {"type": "head", "interval": 2}}}, "edge.yaml")
    with pytest.raises(ConfigError, match=r"unknown key 'control\.chooser\.vehicle_classes'"):
        validate_config(VehicleConfig, {"vehicle_id": "v1", "source": {"type": "trace", "path": "t"},
                                        "control": {"chooser": {"type": "dhead", "vehicle_classes": ["car"]}}},
                        "vehicle.yaml")
    from livemap.onnx_model import ModelNotFoundError

    with pytest.raises(ModelNotFoundError, match=r"nope\.onnx: model file does not exist"):
        build_chooser(DHeadChooserConfig(policy=tmp_path / "nope.onnx"))
