"""``livemap sim`` and ``livemap sim sweep`` end to end (a small SUMO FCD file as the mobility, the real channel)."""

from __future__ import annotations

import csv
import json

import pytest

from tools.cli import main

FCD = """<?xml version="1.0" encoding="UTF-8"?>
<fcd-export>
{steps}
</fcd-export>
"""


@pytest.fixture()
def fcd(tmp_path):
    """Three vehicles driving east at 10 m/s, 30 to 60 m from the base station at the origin, for 12 s."""
    steps = []
    for k in range(121):
        t = k * 0.1
        rows = "".join(f'<vehicle id="car{j}" x="{-30.0 + 10.0 * t:.2f}" y="{30.0 + 15.0 * j:.2f}" angle="90.00"/>'
                       for j in range(3))
        steps.append(f'<timestep time="{t:.2f}">{rows}</timestep>')
    path = tmp_path / "fcd.xml"
    path.write_text(FCD.format(steps="\n".join(steps)))
    return path


def test_sim_prints_and_writes_the_run(fcd, tmp_path, capsys):
    out = tmp_path / "lp.json"
    assert main(["sim", "--algo", "lp", "--vehicles", "3", "--seconds", "10", "--fcd", str(fcd), "--seed", "4",
                 "--json", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    s = json.loads(out.read_text())
    assert printed.startswith("lp: 3 vehicles, 5 servers, 0.1/0.1 MHz up/down, 10 s simulated")
    assert f"mean {s['latency_ms']['mean']:.1f}" in printed
    assert s["sim_s"] == 10.0 and s["seed"] == 4 and s["algo"] == "lp"
    assert s["tasks"] > 10 and s["tasks_per_y"] == {"0": 0, "1": 0, "2": 0, "3": 0, "4": s["tasks"]}
    assert s["coverage"] == {"mean": 1.0, "min": 1.0, "fraction_at_or_above_beta": 1.0, "slots": 11}
    assert s["scheduled_ratio"] == 1.0 and s["local_tasks"] == 0
    assert sum(s["components_ms"].values()) == pytest.approx(s["latency_ms"]["mean"], abs=0.01)
    assert s["latency_cdf"][0][1] == 0.0 and s["latency_cdf"][-1] == [s["latency_ms"]["max"], 1.0]
    assert s["profile"].endswith("tools/sim/profiles/default.yaml")


def test_sim_errors_are_one_line(fcd, capsys):
    assert main(["sim", "--vehicles", "0", "--fcd", str(fcd)]) == 2
    assert capsys.readouterr().err.startswith("livemap: error: command line (vehicles): vehicles: ")
    assert main(["sim", "--vehicles", "4", "--seconds", "5", "--fcd", str(fcd), "--no-progress"]) == 2
    assert "mobility" in capsys.readouterr().err
    assert main(["sim", "--seconds", "20", "--vehicles", "3", "--fcd", str(fcd), "--no-progress"]) == 2
    assert "shorter than seconds=20" in capsys.readouterr().err
    assert main(["sim", "--profile", "/nonexistent/p.yaml", "--vehicles", "3", "--fcd", str(fcd)]) == 2
    assert "cannot read the profile" in capsys.readouterr().err


def test_sweep_writes_a_row_per_run_and_a_plot(fcd, tmp_path, capsys):
    assert main(["sim", "sweep", "--param", "servers", "--values", "1", "2", "--algos", "lp,ro", "--vehicles", "3",
                 "--seconds", "4", "--fcd", str(fcd), "--out", str(tmp_path), "--no-progress"]) == 0
    rows = list(csv.DictReader((tmp_path / "sweep-servers.csv").open()))
    assert [(r["value"], r["algo"]) for r in rows] == [("1.0", "lp"), ("1.0", "ro"), ("2.0", "lp"), ("2.0", "ro")]
    assert (tmp_path / "sweep-servers.png").stat().st_size > 10_000
    assert main(["sim", "sweep", "--param", "servers", "--values", "1", "--algos", "lp,nope", "--fcd", str(fcd)]) == 2
    assert "--algos" in capsys.readouterr().err
