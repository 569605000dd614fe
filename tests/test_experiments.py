"""``livemap experiment NAME --quick``: each figure's CSV holds what it should (the algorithms and x values, a
monotone CDF ending at 1, coverage consistent with beta), its PNG is written, and the runs behind them agree
with each other. Every quick experiment runs once per session (``quick``), whichever tests ask for it."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from livemap.control import POLICIES
from tools.cli import main
from tools.experiments.figures import (BASELINE_PROFILE, COVERAGE_ALGOS, LABELS, LATENCY_ALGOS, LIVEMAP_PROFILE,
                                       QUICK, Context, available, run_experiment)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_RUNS: dict[str, tuple] = {}


@pytest.fixture(scope="session")
def quick_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("experiments")


@pytest.fixture()
def quick(quick_dir, capsys):
    """Run an experiment (once per session) with --quick: its CSV rows, its JSON record and what it printed."""
    def run(name: str):
        if name not in _RUNS:
            assert main(["experiment", name, "--quick", "--out", str(quick_dir), "--no-progress"]) == 0
            printed = capsys.readouterr().out
            rows = list(csv.DictReader((quick_dir / f"{name}.csv").open(encoding="utf-8")))
            record = json.loads((quick_dir / f"{name}.json").read_text(encoding="utf-8"))
            png = (quick_dir / f"{name}.png").read_bytes()
            _RUNS[name] = rows, record, printed, png
        return _RUNS[name]
    return run


def registered(algos):
    return [a for a in algos if a in POLICIES]


def _float(text):
    return None if text == "" else float(text)


def check_png(png: bytes):
    assert png[:8] == PNG_MAGIC and len(png) > 10_000


def check_cdf(rows: list[dict], summaries: dict[str, dict]):
    """Per algorithm: the summary's 101 quantiles, probability 0 to 1, latency non-decreasing, the run's mean,
    p95 and p99 beside every point."""
    for key, s in summaries.items():
        mine = [r for r in rows if r["algo"] == key]
        if s["latency_ms"] is None:  # nothing finished: one row, empty, with the unfinished count
            assert len(mine) == 1 and mine[0]["latency_ms"] == "" and int(mine[0]["unfinished"]) > 0
            continue
        p = np.array([float(r["cumulative_probability"]) for r in mine])
        lat = np.array([float(r["latency_ms"]) for r in mine])
        np.testing.assert_allclose(p, np.round(np.linspace(0.0, 1.0, 101), 4))
        assert p[-1] == 1.0 and np.all(np.diff(lat) >= 0.0)
        assert lat[-1] == s["latency_ms"]["max"]
        assert {(r["latency_mean_ms"], r["latency_p95_ms"], r["latency_p99_ms"]) for r in mine} == {
            (str(s["latency_ms"]["mean"]), str(s["latency_ms"]["p95"]), str(s["latency_ms"]["p99"]))}
        assert lat.min() <= s["latency_ms"]["mean"] <= lat.max()


def test_latency_cdf_has_every_registered_algorithm(quick):
    rows, record, printed, png = quick("latency-cdf")
    algos = registered(LATENCY_ALGOS)
    assert list(dict.fromkeys(r["algo"] for r in rows)) == algos
    assert [s["algo"] for s in record["runs"]] == algos
    assert {r["label"] for r in rows} == {LABELS[a] for a in algos}
    check_cdf(rows, {s["algo"]: s for s in record["runs"]})
    for algo in set(LATENCY_ALGOS) - set(algos):
        assert f"latency-cdf: skipping {algo} ({LABELS[algo]}): not a registered policy" in printed
    # every run at the quick default: same fleet, duration and seed
    assert {(s["config"]["vehicles"], s["config"]["seconds"], s["seed"]) for s in record["runs"]} == {
        (QUICK.base["vehicles"], QUICK.seconds, 0)}
    check_png(png)


@pytest.mark.parametrize("name,param,values", [("vs-vehicles", "vehicles", QUICK.vehicles),
                                               ("vs-bandwidth", "bandwidth-mhz", QUICK.bandwidths_mhz),
                                               ("vs-servers", "servers", QUICK.servers)])
def test_versus_has_every_value_and_algorithm(quick, name, param, values):
    rows, record, _, png = quick(name)
    algos = registered(LATENCY_ALGOS)
    assert [(r["param"], float(r["value"]), r["algo"]) for r in rows] == [
        (param, float(v), a) for v in values for a in algos]
    for r in rows:
        if r["latency_mean_ms"]:
            assert float(r["latency_p50_ms"]) <= float(r["latency_p95_ms"]) <= float(r["latency_p99_ms"])
        else:
            assert int(r["unfinished"]) > 0 and r["latency_p95_ms"] == r["latency_p99_ms"] == ""
    check_png(png)


def test_sweep_gives_learned_policies_the_runs_values(monkeypatch):
    """The swept bandwidth reaches a learned policy's state (sim_policy_config), not only the simulation; the
    algorithms of one value share one mobility."""
    import tools.sim.run as run
    from tools.experiments.figures import base_config

    seen, built = [], []
    monkeypatch.setattr(run, "build_mobility", lambda config: built.append(config.uplink_bandwidth_mhz) or object())
    summary = {"tasks": 0, "latency_ms": None, "latency_ms_mean_at_least": None, "unfinished": {"tasks": 0},
               "coverage": {"mean": 1.0}, "scheduled_ratio": 1.0, "sim_s": 1.0, "wall_s": 0.1}
    monkeypatch.setattr(run, "run_config", lambda config, mobility: seen.append((config, mobility)) or summary)
    base = base_config(Context(QUICK, out=None))
    run.sweep(base, "bandwidth-mhz", [0.1, 0.5], ["head", "lp"])
    assert [(c.uplink_bandwidth_mhz, c.policy.type) for c, _ in seen] == [(0.1, "head"), (0.1, "lp"),
                                                                          (0.5, "head"), (0.5, "lp")]
    head = seen[2][0].policy
    assert (head.uplink_bandwidth_mhz, head.downlink_bandwidth_mhz, head.beta, head.edge_servers) == (0.5, 0.5, 0.8, 5)
    assert built == [0.1, 0.5] and seen[0][1] is seen[1][1] and seen[1][1] is not seen[2][1]


def coverage_checks(rows, record, algo):
    (s,) = record["runs"]
    cov = np.array([float(r["coverage"]) for r in rows])
    flags = np.array([int(r["at_or_above_beta"]) for r in rows])
    beta = s["config"]["beta"]
    assert {r["algo"] for r in rows} == {algo} and s["algo"] == algo
    assert [float(r["t_s"]) for r in rows] == [float(k) for k in range(int(QUICK.seconds) + 1)]
    assert {float(r["beta"]) for r in rows} == {beta} == {0.8}
    np.testing.assert_array_equal(flags, cov >= beta - 1e-12)
    assert s["coverage"]["slots"] == len(rows)
    assert s["coverage"]["fraction_at_or_above_beta"] == pytest.approx(flags.mean(), abs=1e-4)
    assert s["coverage"]["mean"] == pytest.approx(cov.mean(), abs=1e-4)
    assert s["coverage"]["min"] == pytest.approx(cov.min(), abs=1e-4)
    assert s["scheduled_ratio"] < 1.0 and cov.min() < 1.0  # it did leave vehicles out
    return cov, s


def test_coverage_time_holds_beta_at_every_schedule(quick):
    rows, record, _, png = quick("coverage-time")
    cov, s = coverage_checks(rows, record, "head")
    # HEAD prunes on the positions of the decision instant (every 2 s, coverage sampled in the same step):
    # there the scheduled union is at least beta of the whole, up to the pruning's 1e-9 tolerance
    decision_slots = cov[:: round(s["config"]["decision_interval_s"] / s["config"]["coverage_interval_s"])]
    assert len(decision_slots) == int(QUICK.seconds) // 2 + 1
    assert decision_slots.min() >= 0.8 - 1e-8
    assert s["config"]["radius_m"] == 50.0 and s["config"]["radius_range_m"] is None
    check_png(png)


def test_coverage_dist_draws_radii_for_dhead(quick):
    rows, record, _, png = quick("coverage-dist")
    _, s = coverage_checks(rows, record, "dhead")
    assert s["config"]["radius_range_m"] == [25.0, 75.0]
    check_png(png)


def test_fulfilment_agrees_with_the_coverage_runs(quick):
    rows, record, _, png = quick("fulfilment")
    algos = registered(COVERAGE_ALGOS)
    assert [(r["radii"], r["algo"]) for r in rows] == [(radii, a) for radii in ("50 m", "25-75 m") for a in algos]
    for r in rows:
        assert float(r["coverage_min"]) <= float(r["coverage_p1"]) <= float(r["coverage_p5"]) <= float(
            r["coverage_mean"]) <= 1.0
    # the same configuration and seed as coverage-time's (HEAD, 50 m) and coverage-dist's (D-HEAD, 25-75 m)
    for name, algo, radii in (("coverage-time", "head", "50 m"), ("coverage-dist", "dhead", "25-75 m")):
        series, _, _, _ = quick(name)
        cov = np.array([float(r["coverage"]) for r in series])
        (row,) = [r for r in rows if r["algo"] == algo and r["radii"] == radii]
        assert int(row["slots"]) == len(cov)
        assert float(row["coverage_mean"]) == pytest.approx(cov.mean(), abs=1e-4)
        assert float(row["coverage_p5"]) == pytest.approx(np.percentile(cov, 5), abs=1e-4)
        assert float(row["fraction_at_or_above_beta"]) == pytest.approx(np.mean(cov >= 0.8 - 1e-12), abs=1e-4)
    check_png(png)


def test_data_plane_compares_livemap_with_the_baseline_profile(quick):
    rows, record, printed, png = quick("data-plane")
    keys = ["livemap-head", "baseline-head", "baseline-lp"]
    assert list(dict.fromkeys(r["algo"] for r in rows)) == keys
    assert {r["algo"]: r["data_plane"] for r in rows} == {"livemap-head": "livemap", "baseline-head": "baseline",
                                                          "baseline-lp": "baseline"}
    summaries = dict(zip(keys, record["runs"]))
    assert summaries["livemap-head"]["profile"] == str(LIVEMAP_PROFILE)
    assert summaries["baseline-lp"]["profile"] == summaries["baseline-head"]["profile"] == str(BASELINE_PROFILE)
    check_cdf(rows, summaries)
    mine = summaries["livemap-head"]["latency_ms"]["mean"]
    for algo in ("head", "lp"):
        other = summaries[f"baseline-{algo}"]["latency_ms"]["mean"]
        assert record["mean_latency_reduction"][algo] == pytest.approx(1.0 - mine / other, abs=1e-4)
        assert f"below {algo.upper()} on the baseline data plane" in printed
    check_png(png)


def test_an_unregistered_algorithm_is_skipped_with_a_line(monkeypatch, tmp_path):
    lines = []
    ctx = Context(QUICK, out=tmp_path, log=lines.append)
    monkeypatch.delitem(POLICIES, "head")
    assert available(ctx, "fulfilment", ["head", "lp"]) == ["lp"]
    assert lines == [f"fulfilment: skipping head (LiveMap (HEAD)): not a registered policy "
                     f"(livemap.control.POLICIES: {', '.join(sorted(POLICIES))})"]
    lines.clear()
    assert run_experiment("coverage-time", ctx) == ["coverage-time"]  # nothing left to run: no files
    assert lines[-1] == "coverage-time: nothing to run (every algorithm skipped)"
    assert list(tmp_path.iterdir()) == []


def test_bad_arguments_are_one_line(tmp_path, capsys):
    assert main(["experiment", "latency-cdf", "--quick", "--policy", str(tmp_path / "none.onnx"),
                 "--out", str(tmp_path)]) == 2
    assert capsys.readouterr().err == f"livemap: error: --policy: {tmp_path / 'none.onnx'}: no such file\n"
    with pytest.raises(SystemExit) as exc:
        main(["experiment", "nope"])
    assert exc.value.code == 2 and "invalid choice: 'nope'" in capsys.readouterr().err
    not_a_policy = tmp_path / "p.onnx"
    not_a_policy.write_bytes(b"not onnx")
    assert main(["experiment", "coverage-time", "--quick", "--policy", str(not_a_policy), "--out",
                 str(tmp_path), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("livemap: error: policy: ") and err.count("\n") == 1
