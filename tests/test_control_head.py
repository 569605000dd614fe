"""HEAD, LiveMap-Lite and D-HEAD on hand-made fleets: who is scheduled (what aor_schedule says, hand-checked),
x = 0 for the others, the learned y on the one state layout, D-HEAD's linear prediction from a constructed
replica and its asynchronous rescheduling, and the configuration errors naming their keys."""

import numpy as np
import pytest

from livemap.classes import CLASS_INDEX
from livemap.config import (ConfigError, DHeadChooserConfig, DHeadPolicyConfig, EdgeConfig, HeadPolicyConfig,
                            LitePolicyConfig, VehicleConfig, validate_config)
from livemap.control import build_chooser, build_policy
from livemap.control.dhead import DHeadChooser, DHeadPolicy, predict_next
from livemap.control.head import HeadPolicy, LitePolicy
from livemap.control.learned import LearnedPolicy
from livemap.control.policy import Decision, VehicleReport
from livemap.control.scheduling import aor_schedule
from livemap.control.state import STATE_NAMES, SystemState, state_vector
from livemap.map import ObjectState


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

CAR, BUS, PERSON = CLASS_INDEX["car"], CLASS_INDEX["bus"], CLASS_INDEX["person"]


def obj(i, cls, x, y, seen_s):
    return ObjectState(id=i, cls=cls, position_m=(x, y, 0.0), velocity_mps=(0.0, 0.0, 0.0), confidence=0.9,
                       first_seen_s=0.0, last_seen_s=seen_s, vehicles=("other",))


def replica(t_s, car_x, bus_y):
    return [obj(1, CAR, car_x, 0.0, t_s), obj(2, BUS, 50.0, bus_y, t_s), obj(3, PERSON, 2.0, 4.0, t_s),
            obj(4, CAR, 20.0, 20.0, t_s - 6.0),  # not seen for 6 s (> max_age_s 5): gone
            obj(5, CAR, 2.5, 6.0, t_s)]  # 1.1 m from the vehicle's own position: itself


def test_dhead_predicts_the_others_linearly_from_its_replica():
    assert predict_next((1.0, 2.0), (3.0, 5.0)) == (5.0, 8.0) and predict_next(None, (3.0, 5.0)) == (3.0, 5.0)
    chooser = DHeadChooser(Recorder(), DHeadChooserConfig())
    chooser.observe(replica(10.0, 0.0, 0.0), 10.0)
    own = (2.0, 5.0)
    np.testing.assert_array_equal(chooser.predicted_positions(own), [[0.0, 0.0], [50.0, 0.0]])  # one slot: as seen
    chooser.observe(replica(10.5, 1.0, 2.0), 10.5)
    np.testing.assert_array_equal(chooser.predicted_positions(own), [[2.0, 0.0], [50.0, 4.0]])
    chooser.observe([obj(2, BUS, 50.0, 3.0, 11.0)], 11.0)  # the car left the replica: forgotten
    np.testing.assert_array_equal(chooser.predicted_positions(own), [[50.0, 4.0]])  # 2 g(t) - g(t-1): 2 x 3 - 2


def test_dhead_prunes_its_own_estimate_when_its_last_offloading_completes():
    # own circle at (2, 5), the car predicted at (2, 0), the bus far: radius 10. Dropping itself loses its
    # exclusive 98.95 m2 (a circle minus the lens at 5 m, 314.16 - 215.21) of 727.27: 0.864 of the union left
    learned = Recorder(y=4)
    strict = DHeadChooser(learned, DHeadChooserConfig(beta=0.9))
    loose = DHeadChooser(Recorder(), DHeadChooserConfig(beta=0.8))
    for c in (strict, loose):
        c.observe(replica(10.0, 0.0, 0.0), 10.0)
        c.observe(replica(10.5, 1.0, 2.0), 10.5)
    me = VehicleReport("me", 10.0, position_m=(2.0, 5.0), frames=0)
    assert loose.choose(me, None) == Decision(0, 4)  # 0.864 >= 0.8: it may stay out
    assert strict.choose(me, None) == Decision(1, 4)  # 0.864 < 0.9: it must offload
    assert column(learned.states, "connected_vehicles") == [3] and column(learned.states, "queued_vehicles") == [3]
    assert strict.schedules == 1
    strict.observe([], 11.0)  # the others are gone from its replica
    in_flight = VehicleReport("me", 10.0, position_m=(2.0, 5.0), frames=1, frames_in_flight=1)
    assert strict.choose(in_flight, None) == Decision(1, 4) and strict.schedules == 1  # not completed yet
    done = VehicleReport("me", 10.0, position_m=(2.0, 5.0), frames=1)
    assert strict.choose(done, None) == Decision(1, 4) and strict.schedules == 2
    assert column(learned.states, "connected_vehicles")[-1] == 1  # alone in its estimate now


def test_dhead_as_the_simulators_policy_gives_each_vehicle_its_own_chooser():
    policy = DHeadPolicy(Recorder(), DHeadPolicyConfig(beta=0.8))
    reports = {"a": report("a", 0, 0), "b": report("b", 0, 5.0), "c": report("c", 100, 0)}
    first = policy.decide(reports, 0.0)
    # a and b each see the other on its own circle's neighbour and itself first: each may leave (0.864 >= 0.8)
    assert first == {"a": Decision(0, 4), "b": Decision(0, 4), "c": Decision(1, 3)}
    assert set(policy.choosers) == {"a", "b", "c"}


def test_the_configuration_errors_name_their_keys(tmp_path):
    with pytest.raises(ConfigError, match=r"control\.policy\.beta: Input should be less than or equal to 1"):
        validate_config(EdgeConfig, {"control": {"policy": {"type": "head", "beta": 2}}}, "edge.yaml")
    with pytest.raises(ConfigError, match=r"unknown key 'control\.policy\.interval'"):
        validate_config(EdgeConfig, {"control": {"policy": {"type": "head", "interval": 2}}}, "edge.yaml")
    with pytest.raises(ConfigError, match=r"control\.chooser\.vehicle_classes: unknown classes \['plane'\]"):
        validate_config(VehicleConfig, {"vehicle_id": "v1", "source": {"type": "trace", "path": "t"},
                                        "control": {"chooser": {"type": "dhead", "vehicle_classes": ["plane"]}}},
                        "vehicle.yaml")
    from livemap.onnx_model import ModelNotFoundError

    with pytest.raises(ModelNotFoundError, match=r"nope\.onnx: model file does not exist"):
        build_chooser(DHeadChooserConfig(policy=tmp_path / "nope.onnx"))
