"""Training the policy: a resumed run continues exactly as the uninterrupted one, its files are written, and
the comparison refuses a seed training used."""

import csv

import pytest
import torch

from livemap.config import ConfigError
from tools.train_policy import compare, main, training_sim_seeds

SMALL = ["--episode-seconds", "4", "--norm-seconds", "2", "--set", "vehicles=4", "--set", "mobility.warmup_s=5",
         "--dqn", "learn_start=8", "--dqn", "batch_size=8", "--dqn", "hidden=[16]", "--export-every", "100",
         "--eval-seconds", "0", "--no-progress"]


def curve(run):
    with (run / "curve.csv").open() as f:
        return [{k: v for k, v in row.items() if k != "wall_s"} for row in csv.DictReader(f)]


@pytest.mark.slow
def test_a_resumed_run_continues_exactly_as_the_uninterrupted_one(tmp_path):
    assert main(["--out", str(tmp_path / "straight"), "--episodes", "2", *SMALL]) == 0
    assert main(["--out", str(tmp_path / "cut"), "--episodes", "1", *SMALL]) == 0
    assert main(["--resume", str(tmp_path / "cut"), "--episodes", "2", *SMALL]) == 0
    straight, cut = curve(tmp_path / "straight"), curve(tmp_path / "cut")
    assert len(straight) == 2 and straight == cut and int(straight[1]["updates"]) > 0
    a = torch.load(tmp_path / "straight" / "checkpoint.pt", weights_only=False)["agent"]["online"]
    b = torch.load(tmp_path / "cut" / "checkpoint.pt", weights_only=False)["agent"]["online"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    for name in ("curve.png", "policy.onnx", "seeds.txt", "settings.json"):
        assert (tmp_path / "cut" / name).is_file()
    seeds = (tmp_path / "cut" / "seeds.txt").read_text().split()
    assert len(seeds) == 3  # the normalisation rollout's and the two episodes'
    assert [int(v) for v in seeds] == training_sim_seeds(0, 2)  # what `livemap sim evaluate` refuses
    assert main(["--out", str(tmp_path / "cut"), "--episodes", "3", *SMALL]) == 2  # a run is there already


def test_the_comparison_refuses_a_seed_training_used(tmp_path):
    with pytest.raises(ConfigError, match="--eval-seed 7: training used this simulation seed"):
        compare(None, None, [3, 7], 7, 10.0, tmp_path)


def test_a_dqn_override_must_be_a_dqn_setting(tmp_path, capsys):
    assert main(["--out", str(tmp_path / "run"), "--dqn", "gamma_x=0.5", "--episodes", "1"]) == 2
    assert "--dqn gamma_x: not a DqnConfig key" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
