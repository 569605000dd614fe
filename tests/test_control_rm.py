"""RM (``livemap.control.rm``, ``tools.sim.rm_fit``): the scikit-learn fit recovers a known polynomial, the numpy
evaluation of the shipped numbers equals the pipeline's, the policy schedules everyone at the argmin ``y``, a bad
file is one line naming it, and ``livemap sim --algo rm`` runs from a file."""

from __future__ import annotations

import json

import numpy as np
import pytest

from livemap.config import RmPolicyConfig
from livemap.control import build_policy
from livemap.control.policy import ChannelQuality, VehicleReport
from livemap.control.rm import FEATURES, LatencyRegression, RmPolicy, design, regression_document
from livemap.control.state import STATE_NAMES
from livemap.onnx_model import ModelError
from tests.test_sim_cli import fcd  # noqa: F401 (the fixture)
from tools.cli import main
from tools.sim.rm_fit import fit_pipeline, pipeline_document, training_seeds

N = len(FEATURES)
RSSI, Q = FEATURES.index("uplink_rssi_dbm"), FEATURES.index("queued_vehicles")
Y3, Y4 = FEATURES.index("y=3"), FEATURES.index("y=4")


def truth(x):
    """A known polynomial of degree 2 in two state entries and y's indicators."""
    return 3.0 + 2.0 * x[:, RSSI] - 0.5 * x[:, Q] * x[:, Y4] + 0.25 * x[:, Y3] + 0.1 * x[:, RSSI] * x[:, Q]


def random_rows(rng, n):
    return design(rng.normal(0.0, 3.0, (n, len(STATE_NAMES))) + np.arange(len(STATE_NAMES)),
                  rng.integers(0, 5, n))


def test_the_design_is_the_state_then_the_indicators_of_y():
    assert FEATURES[-5:] == ("y=0", "y=1", "y=2", "y=3", "y=4") and N == len(STATE_NAMES) + 5
    rows = design([[1.0] * len(STATE_NAMES), [2.0] * len(STATE_NAMES)], [4, 0])
    assert rows[:, len(STATE_NAMES):].tolist() == [[0, 0, 0, 0, 1], [1, 0, 0, 0, 0]]
    assert rows[:, :len(STATE_NAMES)].tolist() == [[1.0] * len(STATE_NAMES), [2.0] * len(STATE_NAMES)]
    with pytest.raises(ValueError, match="one y in"):
        design(np.zeros((2, len(STATE_NAMES))), [3, 5])


def test_the_fit_recovers_a_known_polynomial_and_the_file_evaluates_it_as_the_pipeline_does():
    rng = np.random.default_rng(0)
    x = random_rows(rng, 2000)
    pipeline = fit_pipeline(x, truth(x), degree=2, alpha=1e-9)
    fresh = random_rows(rng, 500)
    assert np.max(np.abs(pipeline.predict(fresh) - truth(fresh))) < 1e-6
    regression = LatencyRegression(pipeline_document(pipeline, "latency_ms", "t", {}))
    assert np.max(np.abs(regression.raw(fresh) - pipeline.predict(fresh))) < 1e-9
    ys = fresh[:, -5:].argmax(axis=1)
    assert np.array_equal(regression.predict_ms(fresh[:, :-5], ys), regression.raw(fresh))
    # a degree too low cannot: the products of features are missing
    linear = fit_pipeline(x, truth(x), degree=1, alpha=1e-9)
    assert np.max(np.abs(linear.predict(fresh) - truth(fresh))) > 1.0


def hand_document(target="latency_ms"):
    """On unscaled features: 300 ms for y = 0, 1, 2; 100 for y = 3; 150 + 2 rssi for y = 4 (better than y = 3
    where rssi < -25 dBm: there the 4's lower onboard time wins, above it the 3's smaller upload, say)."""
    powers, coef = [], []
    for term, c in (({Y3: 1}, -200.0), ({Y4: 1}, -150.0), ({Y4: 1, RSSI: 1}, 2.0)):
        row = [0] * N
        for k, p in term.items():
            row[k] = p
        powers.append(row)
        coef.append(c)
    return regression_document(np.zeros(N), np.ones(N), powers, coef, 300.0, target, "hand", {"seeds": [7]})


def reports(rssi_by_vehicle):
    return {v: VehicleReport(v, 50.0, position_m=(0.0, 0.0), channel=ChannelQuality(rssi_dbm=rssi))
            for v, rssi in rssi_by_vehicle.items()}


def test_rm_schedules_every_vehicle_at_the_y_of_the_lowest_predicted_latency():
    regression = LatencyRegression(hand_document())
    state = np.zeros(len(STATE_NAMES))
    state[RSSI] = -60.0
    assert regression.predict_ms(state, [0, 1, 2, 3, 4]).tolist() == [300.0, 300.0, 300.0, 100.0, 30.0]
    state[RSSI] = -10.0
    assert regression.predict_ms(state, [3, 4]).tolist() == [100.0, 130.0]
    policy = RmPolicy(regression, RmPolicyConfig())
    decided = policy.decide(reports({"a": 0.0, "b": -24.5, "c": -25.0, "d": -25.5, "e": -90.0}), 0.0)
    # y = 4 below -25 dBm; at -25 a tie of 3 and 4: the first action, 3
    assert {v: (d.x, d.y) for v, d in decided.items()} == {"a": (1, 3), "b": (1, 3), "c": (1, 3), "d": (1, 4),
                                                           "e": (1, 4)}
    assert policy.decide({}, 0.0) == {}
    logged = LatencyRegression(hand_document("log_latency_ms"))  # the log target: its exponential
    assert logged.predict_ms(np.zeros(len(STATE_NAMES)), [3])[0] == pytest.approx(np.exp(100.0), rel=1e-12)


def test_an_unreported_value_reads_as_the_training_mean():
    document = hand_document()
    document["scaler_mean"][RSSI] = -60.0  # now z = rssi + 60: NaN reads as rssi -60, where y = 4 costs 150
    regression = LatencyRegression(document)
    row = np.full(len(STATE_NAMES), 0.0)
    row[RSSI] = np.nan
    assert regression.best_y(row) == [3] and regression.predict_ms(row, 4)[0] == 150.0


def test_a_bad_regression_file_is_one_line_naming_it(tmp_path):
    path = tmp_path / "rm.json"
    for change, message in (({"kind": "other"}, "not a latency regression"),
                            ({"features": ["y"]}, "refit it"),
                            ({"target": "ms"}, "'target' must be one of"),
                            ({"actions": [5]}, "'actions' must be"),
                            ({"coef": [1.0]}, "must agree"),
                            ({"scaler_scale": [0.0] * N}, "a scale <= 0")):
        path.write_text(json.dumps({**hand_document(), **change}))
        with pytest.raises(ModelError, match=message) as caught:
            LatencyRegression.load(path)
        assert str(caught.value).startswith(f"{path}: ")
    path.write_text("{")
    with pytest.raises(ModelError, match="cannot read it as JSON"):
        LatencyRegression.load(path)
    with pytest.raises(ModelError, match="no such file .fit it with: livemap sim fit-rm"):
        LatencyRegression.load(tmp_path / "none.json")


def test_the_shipped_regression_is_the_documented_fit():
    regression = build_policy(RmPolicyConfig()).regression  # models/rm.json
    t = regression.training
    assert t["seeds"] == training_seeds(0, 10) and t["degree"] == 2 and t["episodes"] == 10
    assert t["command"].startswith("livemap sim fit-rm --out models/rm.json --seed 0 --episodes 10 --seconds 120")
    assert regression.target == "log_latency_ms" and regression.actions == [0, 1, 2, 3, 4]


def test_sim_algo_rm_runs_from_its_file(fcd, tmp_path):  # noqa: F811
    y2 = [0] * N
    y2[FEATURES.index("y=2")] = 1
    document = regression_document(np.zeros(N), np.ones(N), [y2], [-50.0], 100.0, "latency_ms", "y2", {},
                                   actions=[2, 3, 4])  # 50 ms at y = 2, 100 at the others: y = 2
    path = tmp_path / "rm.json"
    path.write_text(json.dumps(document))
    out = tmp_path / "rm-run.json"
    assert main(["sim", "--algo", "rm", "--policy", str(path), "--vehicles", "3", "--seconds", "10", "--fcd",
                 str(fcd), "--seed", "4", "--json", str(out), "--no-progress"]) == 0
    s = json.loads(out.read_text())
    assert s["config"]["policy"] == {**s["config"]["policy"], "type": "rm", "policy": str(path), "edge_servers": 5}
    assert s["scheduled_ratio"] == 1.0 and s["local_tasks"] == 0
    assert s["tasks"] > 0 and s["tasks_per_y"] == {"0": 0, "1": 0, "2": s["tasks"], "3": 0, "4": 0}


def test_sim_fit_rm_writes_a_regression_the_policy_loads(fcd, tmp_path, capsys):  # noqa: F811
    out = tmp_path / "rm.json"
    assert main(["sim", "fit-rm", "--out", str(out), "--seed", "3", "--episodes", "2", "--seconds", "4",
                 "--vehicles", "3", "--fcd", str(fcd), "--no-progress"]) == 0
    regression = LatencyRegression.load(out)
    t = regression.training
    assert t["seeds"] == training_seeds(3, 2) and t["episodes"] == 2 and t["episode_seconds"] == 4.0
    assert t["samples"] >= 2 * 3 and t["held_out"]["seed"] == t["seeds"][-1]  # each vehicle: a task an episode
    assert regression.version == "rm-poly2-seed3-ep2" and len(regression.coef) == 152  # 16 features, degree 2
    assert capsys.readouterr().out.startswith(f"wrote {out}: degree 2 on {t['samples']} tasks of 2 episodes")
    assert main(["sim", "fit-rm", "--out", str(out), "--episodes", "1", "--fcd", str(fcd)]) == 2
    assert capsys.readouterr().err.startswith("livemap: error: --episodes must be at least 2")
