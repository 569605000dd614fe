"""The paper's comparison algorithms as policies: their decisions, their configuration, and the edge's use of them."""

from __future__ import annotations

import pytest

from livemap.config import ConfigError, EdgeConfig, PolicyConfig, validate_config
from livemap.control import Decision, VehicleReport
from livemap.control.baselines import EdgeOffloadingPolicy, LocalProcessingPolicy, RandomOffloadingPolicy
from livemap.control.policy import POLICIES, build_policy

REPORTS = {f"v{i}": VehicleReport(f"v{i}", 50.0) for i in range(20)}


def test_eo_offloads_everything_and_lp_nothing_it_can_keep():
    assert EdgeOffloadingPolicy().decide(REPORTS, 0.0) == {v: Decision(1, 0) for v in REPORTS}
    assert LocalProcessingPolicy().decide(REPORTS, 0.0) == {v: Decision(1, 4) for v in REPORTS}


def test_ro_draws_every_y_repeatably_and_whatever_the_order_of_the_reports():
    a, b = RandomOffloadingPolicy(seed=11), RandomOffloadingPolicy(seed=11)
    first = a.decide(REPORTS, 0.0)
    assert first == b.decide(dict(reversed(list(REPORTS.items()))), 0.0)
    assert all(d.x == 1 for d in first.values())
    draws = [d.y for _ in range(20) for d in a.decide(REPORTS, 0.0).values()]
    assert set(draws) == {0, 1, 2, 3, 4}
    assert max(draws.count(y) for y in range(5)) < 0.3 * len(draws)  # 400 draws: each y about 80 times
    assert RandomOffloadingPolicy(seed=12).decide(REPORTS, 0.0) != first
    assert {d.y for d in RandomOffloadingPolicy(seed=1, choices=(1, 3)).decide(REPORTS, 0.0).values()} == {1, 3}
    with pytest.raises(ValueError, match="non-empty subset"):
        RandomOffloadingPolicy(choices=(5,))


@pytest.mark.parametrize("kind, cls", [("eo", EdgeOffloadingPolicy), ("lp", LocalProcessingPolicy),
                                       ("ro", RandomOffloadingPolicy)])
def test_an_edge_configuration_names_a_baseline(kind, cls):
    config = validate_config(EdgeConfig, {"control": {"policy": {"type": kind}}}, "edge.yaml")
    policy = build_policy(config.control.policy)
    assert type(policy) is cls
    assert set(policy.decide(REPORTS, 1.0)) == set(REPORTS)


def test_baseline_configuration_errors_name_the_key():
    with pytest.raises(ConfigError, match="edge.yaml: control.policy.choices: every choice must be a partition point"):
        validate_config(EdgeConfig, {"control": {"policy": {"type": "ro", "choices": [0, 5]}}}, "edge.yaml")
    with pytest.raises(ConfigError, match="unknown key 'control.policy.y'"):
        validate_config(EdgeConfig, {"control": {"policy": {"type": "eo", "y": 2}}}, "edge.yaml")
    with pytest.raises(ConfigError, match="control.policy.type: must be one of"):
        validate_config(EdgeConfig, {"control": {"policy": {"type": "nope"}}}, "edge.yaml")


def test_every_policy_type_has_a_class_and_a_configuration():
    from typing import get_args

    union = get_args(get_args(PolicyConfig)[0])
    assert {m.model_fields["type"].default for m in union} == set(POLICIES)
