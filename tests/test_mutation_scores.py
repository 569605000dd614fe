"""tools.mutation_scores reads mutmut's state (docs/mutation-testing.md) into one row per module."""

import json

from tools.mutation_scores import main


def test_each_module_gets_its_counts_and_score(tmp_path, capsys):
    meta = tmp_path / "mutants" / "livemap" / "x.py.meta"
    meta.parent.mkdir(parents=True)
    codes = {"livemap.x.f__mutmut_1": 1, "livemap.x.f__mutmut_2": 0, "livemap.x.f__mutmut_3": None,
             "livemap.x.f__mutmut_4": -24, "livemap.x.g__mutmut_1": 33}  # killed, survived, pending, timeout, no tests
    meta.write_text(json.dumps({"exit_code_by_key": codes}))
    assert main(["--mutants-dir", str(tmp_path / "mutants"), "--survivors"]) == 0
    lines = capsys.readouterr().out.splitlines()
    # score: (killed + timeout) / tried, where the pending one is not tried yet: 2 / 4
    assert lines[2] == "| livemap/x.py | 5 | 1 | 1 | 1 | 1 | 1 | 50.0% |"
    assert lines[4:] == ["livemap.x.f__mutmut_2", "livemap.x.g__mutmut_1"]


def test_no_results_is_one_line_and_exit_2(tmp_path, capsys):
    assert main(["--mutants-dir", str(tmp_path)]) == 2
    assert capsys.readouterr().err == f"no mutmut results under {tmp_path}/ (run `make mutation` first)\n"


def test_pending_lists_only_the_untried_mutants_of_one_module(tmp_path, capsys):
    meta = tmp_path / "mutants" / "livemap" / "x.py.meta"
    meta.parent.mkdir(parents=True)
    codes = {"livemap.x.f__mutmut_2": None, "livemap.x.f__mutmut_1": 1, "livemap.x.g__mutmut_1": None,
             "livemap.x.g__mutmut_2": 0}
    meta.write_text(json.dumps({"exit_code_by_key": codes}))
    assert main(["--mutants-dir", str(tmp_path / "mutants"), "--pending", "livemap/x.py"]) == 0
    assert capsys.readouterr().out == "livemap.x.f__mutmut_2\nlivemap.x.g__mutmut_1\n"
    assert main(["--mutants-dir", str(tmp_path / "mutants"), "--pending", "livemap/y.py"]) == 2
    assert "no mutants of livemap/y.py under" in capsys.readouterr().err


def test_sample_draws_a_seeded_random_subset_that_a_larger_size_extends(tmp_path, capsys):
    import random

    meta = tmp_path / "mutants" / "livemap" / "x.py.meta"
    meta.parent.mkdir(parents=True)
    names = [f"livemap.x.f__mutmut_{k}" for k in range(1, 21)]
    meta.write_text(json.dumps({"exit_code_by_key": {n: (1 if k % 2 else None) for k, n in enumerate(names)}}))
    expected = sorted(names)
    random.Random(7).shuffle(expected)  # the draw: a seeded shuffle of the names in sorted order
    args = ["--mutants-dir", str(tmp_path / "mutants"), "--pending", "livemap/x.py", "--seed", "7", "--sample"]
    assert main(args + ["5"]) == 0
    assert capsys.readouterr().out.split() == expected[:5]  # tried or not
    assert main(args + ["8"]) == 0
    assert capsys.readouterr().out.split() == expected[:8]
