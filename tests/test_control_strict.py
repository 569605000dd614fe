"""HEAD-strict (``livemap.control.strict``): on a scripted fleet where HEAD's schedule breaks the coverage
constraint between two schedules, the strict variant's predicted layouts keep every slot at or above beta."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from livemap.config import HeadPolicyConfig, HeadStrictPolicyConfig
from livemap.control.head import HeadPolicy
from livemap.control.policy import VehicleReport
from livemap.control.scheduling import aor_schedule
from livemap.control.strict import HeadStrictPolicy
from tests.sim_fakes import FixedChannel, make_profile
from tests.test_sim_cli import fcd  # noqa: F401 (the fixture)
from tools.cli import main
from tests.test_control_head import Recorder
from tools.sim.config import SimConfig
from tools.sim.engine import Simulation

R_M = 10.0
AREA = math.pi * R_M ** 2


def lens(d, r=R_M):
    return 2 * r * r * math.acos(d / (2 * r)) - d / 2 * math.sqrt(4 * r * r - d * d)


class Scripted:
    """v0 drives east at 10 m/s from (-20, 0), through v1 standing at (0, 0) (they coincide at t = 2 s); v2 stands
    far away at (100, 0)."""

    n, duration_s = 3, 60.0

    def positions_m(self, t_s):
        return np.array([[-20.0 + 10.0 * t_s, 0.0], [0.0, 0.0], [100.0, 0.0]])

    def heading_rad(self, t_s):
        return np.zeros(3)


def simulate(policy, seconds=6.0):
    config = SimConfig(vehicles=3, seconds=seconds, radius_m=R_M, beta=0.8, decision_interval_s=2.0,
                       coverage_interval_s=1.0)
    sim = Simulation(config, make_profile({3: [(20.0, 1000, 1.0, 1000)]}), policy, FixedChannel([2.0] * 3, [2.0] * 3),
                     Scripted())
    return sim.run().summary()


def test_head_breaks_beta_between_schedules_where_head_strict_does_not():
    # t = 0: the circles only touch (nobody can go); t = 2: v0 sits on v1 and HEAD drops v0 (the tie of AoR
    # goes to the lower index); t = 3: v0 is 10 m on, outside the schedule: 2A / (3A - lens(10 m)) < 0.8.
    at_3s = 2 * AREA / (3 * AREA - lens(10.0))
    assert at_3s == pytest.approx(0.7666, abs=1e-4)
    head = simulate(HeadPolicy(Recorder(), HeadPolicyConfig(interval_s=2.0, beta=0.8)))
    assert head["coverage"] == {"mean": round((6 + at_3s) / 7, 4), "min": round(at_3s, 4),
                                "fraction_at_or_above_beta": round(6 / 7, 4), "slots": 7}
    # HEAD-strict knows v0's velocity at t = 2 (from t = 0) and keeps it: at t = 3 (predicted 10 m on) the
    # union without it would be the same 0.766 < 0.82.
    strict = simulate(HeadStrictPolicy(Recorder(), HeadStrictPolicyConfig(interval_s=2.0, beta=0.8, margin=0.02)))
    assert strict["coverage"] == {"mean": 1.0, "min": 1.0, "fraction_at_or_above_beta": 1.0, "slots": 7}
    assert strict["scheduled_ratio"] == 1.0 and head["scheduled_ratio"] == round((3 + 2 / 3) / 4, 4)  # decisions at 0, 2, 4, 6 s


def test_the_predicted_layouts_follow_each_vehicles_last_velocity():
    policy = HeadStrictPolicy(Recorder(), HeadStrictPolicyConfig(interval_s=2.0, horizon_step_s=0.5))
    first = {"a": VehicleReport("a", 10.0, position_m=(0.0, 0.0), t_s=0.0),
             "b": VehicleReport("b", 10.0, position_m=(5.0, 5.0), t_s=0.0)}
    policy.decide(first, 0.0)
    second = {"a": VehicleReport("a", 10.0, position_m=(4.0, 2.0), t_s=2.0),
              "b": VehicleReport("b", 10.0, position_m=(5.0, 5.0), t_s=2.0),
              "c": VehicleReport("c", 10.0, position_m=(9.0, 0.0), t_s=2.0)}  # new: stands still
    policy.observe(second, 2.0)
    layouts = policy.predicted_layouts(["a", "b", "c"], np.array([[4.0, 2.0], [5.0, 5.0], [9.0, 0.0]]), 2.0)
    assert len(layouts) == 4  # 0.5, 1, 1.5 and 2 s ahead
    assert layouts[0].tolist() == [[5.0, 2.5], [5.0, 5.0], [9.0, 0.0]]
    assert layouts[3].tolist() == [[8.0, 4.0], [5.0, 5.0], [9.0, 0.0]]


def test_a_layout_ahead_can_only_keep_more_vehicles():
    centres = np.array([[0.0, 0.0], [0.0, 0.0], [100.0, 0.0]])
    assert aor_schedule(centres, R_M, 0.8).tolist() == [False, True, True]
    ahead = centres + [[10.0, 0.0], [0.0, 0.0], [0.0, 0.0]]
    assert aor_schedule(centres, R_M, 0.8, also_at=[ahead]).tolist() == [True, True, True]
    assert aor_schedule(centres, R_M, 0.8, also_at=[centres]).tolist() == [False, True, True]
    with pytest.raises(ValueError, match="also_at"):
        aor_schedule(centres, R_M, 0.8, also_at=[centres[:2]])


def test_sim_algo_head_strict_runs_with_the_policy_file(fcd, tmp_path):  # noqa: F811
    out = tmp_path / "strict.json"
    policy = Path(__file__).resolve().parents[1] / "models" / "policy.onnx"
    assert main(["sim", "--algo", "head-strict", "--policy", str(policy), "--vehicles", "3", "--seconds", "10",
                 "--fcd", str(fcd), "--radius-m", "20", "--json", str(out), "--no-progress"]) == 0
    s = json.loads(out.read_text())
    assert s["config"]["policy"]["type"] == "head-strict" and s["config"]["policy"]["margin"] == 0.02
    # the three drive side by side: the layout ahead is the layout now, and the middle one goes as under HEAD
    assert s["scheduled_ratio"] == pytest.approx(2 / 3, abs=1e-4) and s["coverage"]["fraction_at_or_above_beta"] == 1.0
