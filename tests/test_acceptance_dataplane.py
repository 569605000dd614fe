"""The data plane's acceptance checks on a full-size trace the default tests do not use (slow, minutes).

    .venv/bin/python -m pytest -m slow tests/test_acceptance_dataplane.py
"""

import pytest

from livemap.config import GeneratorConfig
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
    assert result["detected_ratio"] >= 0.9 and result["mota"] >= 0.8, result


@pytest.mark.slow
@pytest.mark.parametrize("detector, features", [("oracle", "orb"), (None, None)])  # None: the shipped models
def test_every_partition_exports_the_same_tracks(intersection, tmp_path, detector, features):
    """With the shipped detector too: its duplicates, class groups and class votes must not depend on y (a
    reused index slot once made y=4 differ there and nowhere with the oracle)."""
    texts = []
    for y in range(5):
        path = tmp_path / f"{y}.csv"
        evaluate(intersection, detector=detector, features=features, partition=y, export_tracks=str(path))
        texts.append(path.read_text())
    assert all(t == texts[0] for t in texts[1:])
