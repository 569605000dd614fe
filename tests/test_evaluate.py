import json
import subprocess
import sys

import numpy as np
import pytest

from tests.oracle_expectation import oracle_expectation, updated_track_errors_m
from tools.evaluate import evaluate


def livemap(*args):
    return subprocess.run([sys.executable, "-m", "tools.cli", *args], capture_output=True, text=True, timeout=300)


def test_oracle_map_scores(small_trace, tmp_path):
    result = evaluate(small_trace, detector="oracle", features="none", partition=3,
                      export_tracks=str(tmp_path / "tracks.csv"))
    expected = oracle_expectation(small_trace)
    truth, misses = sum(expected["truth"].values()), sum(expected["misses"].values())
    assert (truth, misses, expected["objects"]) == (39, 11, 6)  # the small trace, as measured once
    assert (result["frames"], result["steps"]) == (16, 8)  # 2 vehicles, 1.6 s at 5 fps
    assert (result["ground_truth"], result["detected"], result["detected_ratio"]) == (truth, truth, 1.0)
    assert (result["misses"], result["false_positives"], result["id_switches"]) == (misses, 0, 0)
    assert result["mota"] == round(1.0 - misses / truth, 4)
    # IDF1 with every identity right: 2 IDTP / (2 IDTP + IDFP + IDFN), IDTP the hits and IDFN the misses.
    assert result["idf1"] == round(2 * (truth - misses) / (2 * (truth - misses) + misses), 4)
    assert result["map_objects_created"] == expected["objects"]
    assert {c: (r["ground_truth"], r["misses"], r["detected_ratio"]) for c, r in result["per_class"].items()} == \
        {c: (n, expected["misses"][c], 1.0) for c, n in expected["truth"].items()}
    # Position errors, measured (this trace, this machine: RMSE to the box 0.0024 m, MOTP 0.158 m to the centre
    # (the headline, the paper's criterion) and 0.0005 m to the box, RMSE to the centre 0.234 m: a 6.5 m truck
    # seen end-on is placed half the truck class's 7.5 m behind its face, 0.5 m off), with a margin for another
    # renderer's depth. Without robust_depth's trim the RMSE to the box was 0.159 m.
    assert result["criterion"] == "centre"
    assert result["rmse_m"] == pytest.approx(0.0024, abs=0.005)
    assert result["motp_m"] == pytest.approx(0.158, abs=0.03)
    assert result["box"]["motp_m"] == pytest.approx(0.0005, abs=0.005)
    assert result["rmse_centre_m"] == pytest.approx(0.234, abs=0.03)
    # every oracle object is within 1 m of its centre as well as of its box: both criteria count all of them
    assert (result["box"]["detected"], result["box"]["mota"]) == (truth, result["mota"])
    text = (tmp_path / "tracks.csv").read_text()
    rows = text.splitlines()
    assert rows[0] == "t_s,id,cls,x_m,y_m,z_m,last_seen_s" and len(rows) == 1 + expected["track_rows"]
    errors = updated_track_errors_m(small_trace, text)
    assert len(errors) == truth and max(errors) < 0.05  # measured: at most 0.0146 m


def test_partitions_export_identical_tracks(small_trace, tmp_path):
    exported = []
    for y in range(5):
        out = tmp_path / f"tracks{y}.csv"
        result = livemap("eval", "--trace", str(small_trace), "--detector", "oracle", "--features", "orb",
                         "--partition", str(y), "--export-tracks", str(out), "--json", str(tmp_path / f"{y}.json"),
                         "--no-progress")
        assert result.returncode == 0, result.stderr
        assert "detected ratio" in result.stdout
        exported.append(out.read_text())
    assert all(text == exported[0] for text in exported[1:])
    # ...and what they all export is right, not only alike: every updated row on its object's box.
    errors = updated_track_errors_m(small_trace, exported[0])
    assert len(errors) == 39 and max(errors) < 0.05  # 39: the trace's visible objects over its steps
    results = [json.loads((tmp_path / f"{y}.json").read_text()) for y in range(5)]
    sizes = [r["bytes_per_frame"] for r in results]
    assert sizes[0] > 50 * sizes[3]  # raw images against features
    # raw: the same messages uncompressed, header included; the codec keeps an array raw where lz4 does not
    # shrink it, so raw is never below shipped
    for r in results:
        assert r["raw_bytes_per_frame"] >= r["bytes_per_frame"] > 0, r


@pytest.mark.parametrize("args, message", [
    (["--trace", "/nonexistent/trace"], "/nonexistent/trace"),
    (["--partition", "7"], "--partition must be 0..4"),
    (["--set", "map.ttl_s=-1"], "map.ttl_s"),
    (["--detector", "/nonexistent/model.onnx"], "/nonexistent/model.onnx: model file does not exist"),
])
def test_eval_bad_input(small_trace, args, message):
    base = ["--trace", str(small_trace)] if args[0] != "--trace" else []
    result = livemap("eval", *base, *args, "--no-progress")
    assert result.returncode == 2 and message in result.stderr, result.stderr


def test_hypotheses_on_objects_outside_the_ground_truth_set_are_ignored_not_false_positives():
    """A map object on a real object the ground-truth set leaves out (too far, hidden) is neither a hit nor a
    false positive; one on nothing is a false positive; one on a counted object is a hit."""
    from types import SimpleNamespace

    from tools.evaluate import EvalConfig, make_step, score_steps

    def obj(i, x):
        return SimpleNamespace(id=i, cls="car", center_m=(x, 0.0, 0.75), size_m=(4.0, 1.8, 1.5), yaw_rad=0.0)

    def state(i, x, t):
        return SimpleNamespace(id=i, cls=2, position_m=np.array([x, 0.0, 0.75]), velocity_mps=(0.0, 0.0, 0.0),
                               last_seen_s=t, observations=5)

    def states(t):  # one on the counted object, one on the far one, one on nothing
        return [state(10, 0.5, t), state(11, 80.0, t), state(12, 40.0, t)]

    counted, far = obj(1, 0.0), obj(2, 80.0)
    world = {1: counted, 2: far}
    steps = []
    for t in (0.0, 0.1, 0.2):
        steps.append(make_step(t, [counted], states(t), world))
    result = score_steps(steps, EvalConfig())
    assert result["detected_ratio"] == 1.0 and result["ignored_hypotheses"] == 3
    assert result["mota"] == pytest.approx(1.0 - 3 / 3)  # only the three on nothing count as false positives
    without_world = score_steps([make_step(s.t_s, [counted], states(s.t_s)) for s in steps], EvalConfig())
    assert without_world["ignored_hypotheses"] == 0 and without_world["mota"] == pytest.approx(1.0 - 6 / 3)


def test_mota_scores_the_reported_view_and_the_detected_ratio_what_the_map_holds():
    """An object seen once is in the map but not reported: a miss for MOTA, yet detected (the paper's
    criterion); a confirmed object the cameras missed for one step is reported where its velocity takes it."""
    from types import SimpleNamespace

    from livemap.config import MapConfig
    from livemap.map import ObjectState
    from tools.evaluate import EvalConfig, make_step, score_steps

    truth = SimpleNamespace(id=1, cls="car", center_m=(0.0, 0.0, 0.75), size_m=(4.0, 1.8, 1.5), yaw_rad=0.0)

    def car(t, observations, seen_s, x):
        return ObjectState(7, 2, (x, 0.0, 0.75), (10.0, 0.0, 0.0), 0.9, 0.0, seen_s, ("v0",), observations)

    def moved(t):
        return SimpleNamespace(**{**vars(truth), "center_m": (10.0 * t, 0.0, 0.75)})

    config = EvalConfig(map=MapConfig(report_min_observations=3, report_coast_s=0.1))
    once = score_steps([make_step(0.0, [truth], [car(0.0, 1, 0.0, 0.0)], None, config.map)], config)
    assert once["detected_ratio"] == 1.0 and once["misses"] == 1 and once["mota"] == 0.0
    # seen at 0.0 s and 0.1 s, missed at 0.2 s: the map still holds it at 1.0 m, 3 m short of the truth's box
    steps = [make_step(0.1, [moved(0.1)], [car(0.1, 3, 0.1, 1.0)], None, config.map),
             make_step(0.2, [moved(0.2)], [car(0.2, 3, 0.1, 1.0)], None, config.map)]
    coasted = score_steps(steps, config)
    assert coasted["misses"] == 0 and coasted["false_positives"] == 0 and coasted["mota"] == 1.0
    late = score_steps([make_step(0.3, [moved(0.3)], [car(0.3, 3, 0.1, 1.0)], None, config.map)], config)
    assert late["misses"] == 1  # beyond report_coast_s: not reported


def test_the_headline_is_the_distance_to_the_centre_and_the_box_distance_is_reported_beside_it():
    """A bus 12 m x 2.5 m at the origin: a map object on its front bumper (0.5 m beyond the box, 6.5 m from the
    centre) is detected by the box distance and not by the paper's centre criterion; one 0.9 m from the centre
    is detected by both."""
    from types import SimpleNamespace

    from tools.evaluate import EvalConfig, make_step, scores

    bus = SimpleNamespace(id=1, cls="bus", center_m=(0.0, 0.0, 1.5), size_m=(12.0, 2.5, 3.0), yaw_rad=0.0)

    def state(x):
        return SimpleNamespace(id=5, cls=4, position_m=np.array([x, 0.0, 1.5]), velocity_mps=(0.0, 0.0, 0.0),
                               last_seen_s=0.0, observations=5)

    bumper = scores([make_step(0.0, [bus], [state(6.5)])], EvalConfig())
    assert (bumper["criterion"], bumper["detected"], bumper["misses"], bumper["false_positives"]) == ("centre", 0, 1, 1)
    assert (bumper["box"]["detected"], bumper["box"]["misses"], bumper["box"]["mota"]) == (1, 0, 1.0)
    near = scores([make_step(0.0, [bus], [state(0.9)])], EvalConfig())
    assert (near["detected"], near["mota"], near["box"]["detected"]) == (1, 1.0, 1)
    assert near["motp_m"] == pytest.approx(0.9) and near["box"]["motp_m"] == 0.0  # inside the box
    by_box = scores([make_step(0.0, [bus], [state(6.5)])], EvalConfig(criterion="box"))
    assert (by_box["detected"], by_box["centre"]["detected"]) == (1, 0)


def test_a_class_with_false_positives_and_no_ground_truth_has_no_mota():
    """A person seen and a bus reported where there is none: the bus's MOTA is undefined (None, not motmetrics'
    -inf, which JSON cannot carry); its false positive still counts in the whole map's MOTA (1 - 1/1 = 0)."""
    from types import SimpleNamespace

    from tools.evaluate import EvalConfig, make_step, scores

    person = SimpleNamespace(id=1, cls="person", center_m=(0.0, 0.0, 0.9), size_m=(0.5, 0.5, 1.8), yaw_rad=0.0)
    seen = SimpleNamespace(id=5, cls=0, position_m=np.array([0.0, 0.0, 0.9]), velocity_mps=(0.0, 0.0, 0.0),
                           last_seen_s=0.0, observations=5)
    ghost = SimpleNamespace(id=6, cls=4, position_m=np.array([30.0, 0.0, 1.5]), velocity_mps=(0.0, 0.0, 0.0),
                            last_seen_s=0.0, observations=5)
    r = scores([make_step(0.0, [person], [seen, ghost])], EvalConfig())
    assert (r["mota"], r["false_positives"], r["detected"]) == (0.0, 1, 1)
    bus = r["per_class"]["bus"]
    assert (bus["ground_truth"], bus["detected_ratio"], bus["mota"], bus["false_positives"]) == (0, None, None, 1)
    assert r["per_class"]["person"]["mota"] == 1.0
    json.dumps(r, allow_nan=False)  # every number is JSON
