"""``livemap sim evaluate`` (``tools.sim.evaluate``) and the policy sections every ``livemap sim`` path builds from
the one registry (``sim_policy_config``; ``sim sweep`` included), on the small FCD file of ``test_sim_cli``."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

import tools.sim.run
from livemap.config import ConfigError
from livemap.control import POLICIES
from livemap.control.rm import FEATURES, regression_document
from tests.test_sim_cli import fcd  # noqa: F401 (the fixture)
from tools.cli import main
from tools.sim.config import SimConfig
from tools.sim.evaluate import evaluate
from tools.sim.run import sim_policy_config
from tools.train_policy import SHIPPED_POLICY_TRAINING, training_sim_seeds


POLICY = Path(__file__).resolve().parents[1] / "models" / "policy.onnx"  # the shipped one (no torch to build one)


@pytest.fixture()
def rm_y4(tmp_path):
    """A regression whose lowest latency is always at y = 4 (LP's), fitted on seed 7."""
    y = [0] * len(FEATURES)
    y[FEATURES.index("y=4")] = 1
    path = tmp_path / "rm-y4.json"
    path.write_text(json.dumps(regression_document(np.zeros(len(FEATURES)), np.ones(len(FEATURES)), [y], [-1.0],
                                                   10.0, "latency_ms", "y4", {"seeds": [7]})))
    return path


def test_every_registered_algorithm_gets_its_section_with_the_simulations_edge():
    config = SimConfig(servers=7, beta=0.7, uplink_bandwidth_mhz=0.3)
    for algo in POLICIES:
        section = sim_policy_config(algo, config)
        assert section.type == algo
        fields = type(section).model_fields
        if "edge_servers" in fields:
            assert (section.edge_servers, section.uplink_bandwidth_mhz) == (7, 0.3)
        if "beta" in fields:
            assert section.beta == 0.7
    assert {a for a in POLICIES if "policy" in type(sim_policy_config(a, config)).model_fields} == \
        {"head", "head-strict", "lite", "dhead", "rm"}
    with pytest.raises(ConfigError, match="unknown algorithm 'nope'"):
        sim_policy_config("nope", config)


def test_evaluate_pools_the_seeds_and_gives_the_ratios(fcd, rm_y4):  # noqa: F811
    base = SimConfig(vehicles=3, seconds=6, mobility={"fcd": str(fcd)})
    e = evaluate(base, [4, 5], ["head", "lp", "rm"], {"policy": POLICY, "rm": rm_y4})
    assert [(r["algo"], r["seed"]) for r in e["per_run"]] == [("head", 4), ("head", 5), ("lp", 4), ("lp", 5),
                                                               ("rm", 4), ("rm", 5)]
    lp, rm, head = (e["per_algo"][a] for a in ("lp", "rm", "head"))
    runs = [r for r in e["per_run"] if r["algo"] == "lp"]
    assert lp["tasks"] == sum(r["tasks"] for r in runs)
    assert lp["latency_mean_ms"] == pytest.approx(
        sum(r["latency_mean_ms"] * r["tasks"] for r in runs) / lp["tasks"], abs=0.06)
    assert lp["slots"] == 2 * 7 and lp["slots_at_or_above_beta"] == 1.0
    # RM choosing y = 4 for everyone is LP, task for task
    assert {k: v for k, v in rm.items()} == {k: v for k, v in lp.items()}
    ratios = {r["ratio"]: r for r in e["ratios"]}
    assert set(ratios) == {"head/rm", "head/lp"}
    assert ratios["head/lp"]["mean_latency"] == round(head["latency_mean_ms"] / lp["latency_mean_ms"], 4)
    assert ratios["head/lp"]["met"] is (ratios["head/lp"]["mean_latency"] <= 0.65)
    assert head["scheduled_ratio"] < 1.0  # the three side by side: HEAD leaves the middle one out
    # in processes, the same runs give the same numbers (each run is seeded), in the same order
    parallel = evaluate(base, [4, 5], ["head", "lp", "rm"], {"policy": POLICY, "rm": rm_y4}, jobs=3)
    assert parallel["per_algo"] == e["per_algo"] and parallel["ratios"] == e["ratios"]
    assert [{k: v for k, v in r.items() if k != "wall_s"} for r in parallel["per_run"]] == \
        [{k: v for k, v in r.items() if k != "wall_s"} for r in e["per_run"]]
    with pytest.raises(ConfigError, match="--jobs: at least 1, got 0"):
        evaluate(base, [4], ["lp"], jobs=0)


def test_evaluate_refuses_a_seed_a_training_used(fcd, rm_y4):  # noqa: F811
    base = SimConfig(vehicles=3, seconds=6, mobility={"fcd": str(fcd)})
    with pytest.raises(ConfigError, match=r"--seeds: training used 7 \(.*rm-y4.json's fit\)"):
        evaluate(base, [3, 7], ["lp", "rm"], {"rm": rm_y4})
    used = training_sim_seeds(**SHIPPED_POLICY_TRAINING)[5]
    with pytest.raises(ConfigError, match=f"training used {used} .models/policy.onnx's training."):
        evaluate(base, [used], ["head"])
    with pytest.raises(ConfigError, match="--seeds: distinct seeds"):
        evaluate(base, [3, 3], ["lp"])


def test_sim_evaluate_prints_and_writes(fcd, tmp_path, capsys):  # noqa: F811
    out, rows = tmp_path / "e.json", tmp_path / "e.csv"
    assert main(["sim", "evaluate", "--seeds", "4", "--algos", "lp,ro", "--vehicles", "3", "--seconds", "4", "--fcd",
                 str(fcd), "--json", str(out), "--csv", str(rows), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    e = json.loads(out.read_text())
    lp = e["per_algo"]["lp"]
    assert f"{'lp':<12} {lp['latency_mean_ms']:>9.1f} {lp['latency_p95_ms']:>9.1f} {lp['latency_p99_ms']:>9.1f}" in printed
    assert [r["algo"] for r in csv.DictReader(rows.open())] == ["lp", "ro"]
    assert main(["sim", "evaluate", "--algos", "lp,nope", "--fcd", str(fcd)]) == 2
    assert capsys.readouterr().err.startswith("livemap: error: --algos: expected a comma-separated list of ")


def test_sweep_gives_a_learned_algorithm_its_policy_and_the_swept_edge(fcd, tmp_path, monkeypatch):  # noqa: F811
    seen = []
    real = tools.sim.run.run_config

    def recording(config, progress=False, mobility=None):
        seen.append(config.policy)
        return real(config, progress, mobility)

    monkeypatch.setattr(tools.sim.run, "run_config", recording)
    assert main(["sim", "sweep", "--param", "servers", "--values", "1", "3", "--algos", "head", "--policy",
                 str(POLICY), "--vehicles", "3", "--seconds", "4", "--fcd", str(fcd), "--out", str(tmp_path),
                 "--no-progress"]) == 0
    assert [(p.type, p.policy, p.edge_servers, p.beta) for p in seen] == [("head", POLICY, 1, 0.8), ("head", POLICY, 3, 0.8)]
