"""The data plane's acceptance checks on a full-size trace the default tests do not use (slow, minutes).

    .venv/bin/python -m pytest -m slow tests/test_acceptance_dataplane.py

Measured values below: on 2026-12-16 (and by the centre criterion, with the footprint fit, 2026-12-17) with ``evaluate(trace, detector, features, partition)`` on this trace
(the shipped models on the CPU); margins allow another machine's renderer or ONNX runtime, not a different
answer.
"""

import numpy as np
import pytest

from livemap.config import GeneratorConfig
from tests.oracle_expectation import oracle_expectation, updated_track_errors_m
from tools.evaluate import evaluate


@pytest.fixture(scope="module")
def intersection(tmp_path_factory):
    from tools.citygen.generate import generate_trace

    out = tmp_path_factory.mktemp("accept") / "intersection"
    generate_trace(GeneratorConfig(scenario="intersection", vehicles=4, seconds=10.0, seed=7101), out, progress=False)
    return out


@pytest.mark.slow
def test_oracle_map_accuracy(intersection):
    result = evaluate(intersection, detector="oracle", features="none", partition=3)
    ideal = oracle_expectation(intersection)  # every detection joined to its object: 85 misses, 43 objects
    assert result["ground_truth"] == sum(ideal["truth"].values()) == 1336
    # Matching splits a few objects (53 created against the ideal 43), each split costing misses until the
    # new object is confirmed. By the distance to the box: measured 95 misses, 4 false positives, 6 identity
    # switches, MOTA 0.9214, detected 1332 (0.997) (with the footprint fit: 91, 3, 5, 0.9259, 1332).
    box = result["box"]
    assert box["misses"] >= sum(ideal["misses"].values())
    assert result["map_objects_created"] == pytest.approx(53, abs=6), result
    assert box["misses"] == pytest.approx(95, abs=10), result
    assert box["false_positives"] == pytest.approx(4, abs=6) and box["id_switches"] == pytest.approx(6, abs=5)
    assert box["mota"] == pytest.approx(0.9214, abs=0.015), result
    assert box["detected"] == pytest.approx(1332, abs=6), result
    assert box["idf1"] == pytest.approx(0.9198, abs=0.02) and result["rmse_m"] == pytest.approx(0.0265, abs=0.01)
    # By the paper's criterion (ground-plane distance to the centre, the headline), measured 2026-12-17 with
    # vehicles' centres from the footprint fit (livemap.geometry.footprint_centre_m): the oracle's boxes are
    # exact, so what is more than 1 m from its centre is the centre estimate's error: 96 misses, 7 false
    # positives, 4 switches, MOTA 0.9199 (the paper's bar: 0.8), detected 1324 (0.991), RMSE to the centre
    # 0.216 m (before the fit: 107, 20, 5, 0.9012, 1319, 0.373 m; 12 m buses 0.875 detected, now 1.0).
    assert result["criterion"] == "centre"
    assert result["misses"] == pytest.approx(96, abs=10) and result["false_positives"] == pytest.approx(7, abs=8)
    assert result["mota"] == pytest.approx(0.9199, abs=0.015), result
    assert result["detected"] == pytest.approx(1324, abs=8), result
    assert result["rmse_centre_m"] == pytest.approx(0.216, abs=0.05)


# (detector, features) -> measured at y = 3 (every y gives the same map) by the paper's criterion (2026-12-17,
# with the footprint fit): MOTA, detected ratio, map objects created. (By the distance to the box: 0.9192, 0.997
# and 0.746, 0.884: the shipped detector's car centres land more than 1 m off for a fifth of the cars, 0.774
# detected against 0.992 to the box, most of them one car cut by the frame's bottom edge that the detector boxes
# on its right 60%.)
MEASURED = {("oracle", "orb"): (0.9132, 0.991, 53), (None, None): (0.5756, 0.7942, 82)}


@pytest.mark.slow
@pytest.mark.parametrize("detector, features", [("oracle", "orb"), (None, None)])  # None: the shipped models
def test_every_partition_exports_the_same_tracks(intersection, tmp_path, detector, features):
    """With the shipped detector too: its duplicates, class groups and class votes must not depend on y (a
    reused index slot once made y=4 differ there and nowhere with the oracle). Alike is not enough: each y
    must also score what was measured."""
    mota, detected_ratio, created = MEASURED[(detector, features)]
    texts = []
    for y in range(5):
        path = tmp_path / f"{y}.csv"
        result = evaluate(intersection, detector=detector, features=features, partition=y, export_tracks=str(path))
        texts.append(path.read_text())
        assert result["mota"] == pytest.approx(mota, abs=0.03), (y, result)
        assert result["detected_ratio"] == pytest.approx(detected_ratio, abs=0.02), (y, result)
        assert result["map_objects_created"] == pytest.approx(created, rel=0.15), (y, result)
    assert all(t == texts[0] for t in texts[1:])
    if detector == "oracle":
        # Every object updated at a step is on a ground-truth box of its class: measured 98.5% within 5 cm
        # (the rest are objects matching joined with a neighbour).
        errors = np.array(updated_track_errors_m(intersection, texts[0]))
        assert len(errors) == 1336 and (errors < 0.05).mean() == pytest.approx(0.985, abs=0.01)
