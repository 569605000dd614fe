"""tools.training_data: which traces train, which select, which only report (no generation here: the
generator and the exports have their own tests; this checks the plan and the dataset files)."""

from __future__ import annotations

import pytest
import yaml

from tools import training_data
from tools.training_data import build, main, plan


def test_plan_keeps_held_out_scenarios_and_seeds_apart():
    specs = plan(("grid", "highway"), ("intersection",), 3, 2, 100, 6, 12.0, 2.0)
    train = [s for s in specs if s.role == "train"]
    held = [s for s in specs if s.role == "heldout"]
    assert [s.name for s in train] == ["grid-s100", "grid-s101", "grid-s102", "highway-s100", "highway-s101",
                                       "highway-s102"]
    assert [s.name for s in held] == ["intersection-s103", "intersection-s104"]
    assert not {s.seed for s in train} & {s.seed for s in held}


def test_build_writes_selection_and_test_splits_and_resumes(tmp_path, monkeypatch):
    calls = []

    def fake(kind):
        def write(src_or_config, out, **kwargs):
            calls.append((kind, out.name))
            (out / "images" / "train").mkdir(parents=True)
        return write

    monkeypatch.setattr(training_data, "generate_trace", lambda config, out, progress: fake("trace")(config, out))
    monkeypatch.setattr(training_data, "export_yolo", fake("yolo"))
    monkeypatch.setattr(training_data, "export_crops", fake("crops"))
    specs = plan(("grid",), ("intersection", "highway"), 2, 2, 10, 1, 1.0, 2.0)
    build(tmp_path, specs, progress=False)
    data = yaml.safe_load((tmp_path / "data.yaml").read_text())
    test = yaml.safe_load((tmp_path / "test.yaml").read_text())
    assert data["train"] == test["train"] == ["grid-s10/images/train", "grid-s11/images/train"]
    assert data["val"] == ["intersection-s12/images/train", "highway-s12/images/train"]
    assert test["val"] == ["intersection-s13/images/train", "highway-s13/images/train"]
    assert len(calls) == 3 * len(specs)
    build(tmp_path, specs, progress=False)  # everything exists: nothing is redone
    assert len(calls) == 3 * len(specs)


def test_command_line_refuses_unknown_scenarios_and_a_single_held_out_seed(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path), "--train-scenarios", "grid,moon"])
    assert "moon is not a scenario" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path), "--heldout-seeds", "1"])
    assert "--heldout-seeds >= 2" in capsys.readouterr().err


def test_mixed_traffic_traces_train_only_in_their_own_dataset_file(tmp_path, monkeypatch):
    configs = []

    def fake_generate(config, out, progress):
        configs.append(config)
        (out / "images" / "train").mkdir(parents=True)

    def fake_export(src, out, **kwargs):
        (out / "images" / "train").mkdir(parents=True)

    monkeypatch.setattr(training_data, "generate_trace", fake_generate)
    monkeypatch.setattr(training_data, "export_yolo", fake_export)
    monkeypatch.setattr(training_data, "export_crops", fake_export)
    specs = plan(("grid",), ("intersection",), 2, 2, 10, 1, 1.0, 2.0,
                 mix_groups=[(2, (("bus", 0.5),)), (1, (("bicycle", 0.3),))])
    assert [s.name for s in specs if s.role == "mix"] == ["grid-mix-s14", "grid-mix-s15", "grid-mix2-s16"]
    assert not {s.seed for s in specs if s.role == "mix"} & {s.seed for s in specs if s.role == "heldout"}
    build(tmp_path, specs, progress=False)
    assert [c.traffic_mix for c in configs] == [None, None, None, None, {"bus": 0.5}, {"bus": 0.5},
                                                {"bicycle": 0.3}]
    data = yaml.safe_load((tmp_path / "data.yaml").read_text())
    mixed = yaml.safe_load((tmp_path / "data-mix.yaml").read_text())
    mixed2 = yaml.safe_load((tmp_path / "data-mix2.yaml").read_text())
    assert data["train"] == ["grid-s10/images/train", "grid-s11/images/train"]  # unchanged by the extra traces
    assert mixed["train"] == data["train"] + ["grid-mix-s14/images/train", "grid-mix-s15/images/train"]
    assert mixed2["train"] == mixed["train"] + ["grid-mix2-s16/images/train"]  # a group adds to the one before
    assert mixed2["val"] == mixed["val"] == data["val"] == ["intersection-s12/images/train"]


@pytest.mark.parametrize("mix, message", [
    ("bus=2", "shares must lie in [0, 1]"),
    ("bus=0.7,car=0.5", "shares add up to 1.2"),
    ("person=0.2", "traffic_mix.person"),
    ("bus0.2", "'bus0.2' is not CLASS=SHARE"),
])
def test_command_line_refuses_a_bad_traffic_mix(tmp_path, capsys, mix, message):
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path / "data"), "--mix-seeds", "1", "--mix", mix])
    err = capsys.readouterr().err
    assert "--mix" in err and message in err
    assert not (tmp_path / "data").exists()


@pytest.mark.parametrize("args, message", [
    (["--mix-seeds", "4,x"], "'4,x' is not a comma-separated list of counts"),
    (["--mix-seeds", "4,0"], "every group needs at least one seed"),
    (["--mix-seeds", "4,4", "--mix", "bus=0.2"], "given 1 times for 2 --mix-seeds groups"),
])
def test_command_line_refuses_bad_mixed_traffic_groups(tmp_path, capsys, args, message):
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path / "data"), *args])
    assert message in capsys.readouterr().err
    assert not (tmp_path / "data").exists()
