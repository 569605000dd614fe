"""``livemap sim --algo head|lite|dhead --policy FILE`` end to end on a small FCD file: three vehicles driving
side by side, so that the layout, and HEAD's schedule with it, is the same at every decision."""

from __future__ import annotations

import json

import numpy as np
import pytest

from livemap.control.scheduling import aor_schedule
from livemap.control.state import STATE_NAMES
from tests.test_sim_cli import fcd  # noqa: F401 (the fixture)
from tools.cli import main


@pytest.fixture(scope="module")
def policy_file(tmp_path_factory):
    from models.dqn import DqnAgent, DqnConfig, export_policy

    path = tmp_path_factory.mktemp("policy") / "policy.onnx"
    agent = DqnAgent(len(STATE_NAMES), 5, DqnConfig(seed=2), state_mean=np.zeros(len(STATE_NAMES)),
                     state_std=np.full(len(STATE_NAMES), 10.0))
    export_policy(agent, path, state_names=list(STATE_NAMES), action_partitions=[0, 1, 2, 3, 4], version="t")
    return path


def run(algo, fcd, policy, tmp_path, *extra):
    out = tmp_path / f"{algo}.json"
    assert main(["sim", "--algo", algo, "--policy", str(policy), "--vehicles", "3", "--seconds", "10", "--fcd",
                 str(fcd), "--seed", "4", "--json", str(out), "--no-progress", *extra]) == 0
    return json.loads(out.read_text())


def test_head_in_the_simulator_schedules_what_aor_schedule_says(fcd, policy_file, tmp_path):  # noqa: F811
    s = run("head", fcd, policy_file, tmp_path, "--radius-m", "20")
    mask = aor_schedule([[0.0, 30.0], [0.0, 45.0], [0.0, 60.0]], [20.0] * 3, 0.8)
    assert mask.tolist() == [True, False, True]  # the middle one's circle is mostly its neighbours'
    assert s["scheduled_ratio"] == pytest.approx(2 / 3, abs=1e-4) and s["local_tasks"] > 0
    assert s["config"]["policy"]["type"] == "head" and s["config"]["policy"]["policy"] == str(policy_file)
    assert s["config"]["policy"]["edge_servers"] == 5 and s["config"]["policy"]["uplink_bandwidth_mhz"] == 0.1


def test_lite_and_dhead_run_with_the_policy(fcd, policy_file, tmp_path):  # noqa: F811
    lite = run("lite", fcd, policy_file, tmp_path)
    assert lite["scheduled_ratio"] == 1.0 and lite["coverage"]["mean"] == 1.0
    dhead = run("dhead", fcd, policy_file, tmp_path, "--radius-m", "20")
    assert dhead["config"]["policy"]["type"] == "dhead" and dhead["coverage"]["slots"] == 11


def test_a_missing_or_misplaced_policy_is_one_line(fcd, tmp_path, capsys):  # noqa: F811
    assert main(["sim", "--algo", "head", "--policy", str(tmp_path / "no.onnx"), "--vehicles", "3", "--fcd",
                 str(fcd), "--seconds", "5"]) == 2
    assert capsys.readouterr().err.strip() == f"livemap: error: --policy: {tmp_path / 'no.onnx'}: model file does not exist"
    assert main(["sim", "--algo", "lp", "--policy", "x.onnx", "--vehicles", "3", "--fcd", str(fcd)]) == 2
    assert "--policy: only for an algorithm with a policy file (dhead, head, head-strict, lite, rm), not lp" \
        in capsys.readouterr().err
