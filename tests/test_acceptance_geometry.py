"""The foundation's acceptance check on full-size traces (slow: about a minute per scenario).

    .venv/bin/python -m pytest -m slow tests/test_acceptance_geometry.py
"""

import pytest

from livemap.config import GeneratorConfig
from tools.geometry_check import check_projection


# Measured on 2026-12-16 with `check_projection(trace, min_visible_fraction=0.7, max_range_m=50.0,
# tolerance_m=0.5)` on traces generated as below: (objects checked, fraction within 0.5 m of the box, 95th
# percentile of the error in metres). The margins allow another renderer's depth, not a different answer.
MEASURED = {"intersection": (1215, 0.9967, 0.00036), "grid": (981, 1.0, 0.0011), "highway": (780, 1.0, 0.00025)}


@pytest.mark.slow
@pytest.mark.parametrize("scenario, seed", [("intersection", 7001), ("grid", 7002), ("highway", 7003)])
def test_lifted_centres_within_half_a_metre(tmp_path, scenario, seed):
    from tools.citygen.generate import generate_trace

    out = tmp_path / scenario
    generate_trace(GeneratorConfig(scenario=scenario, vehicles=4, seconds=10.0, seed=seed), out, progress=False)
    result = check_projection(out, min_visible_fraction=0.7, max_range_m=50.0, tolerance_m=0.5)
    objects, within, p95_m = MEASURED[scenario]
    assert result["objects_checked"] == pytest.approx(objects, rel=0.02), result
    assert result["invalid_depth"] == 0, result
    assert result["within_tolerance_fraction"] == pytest.approx(within, abs=0.005), result  # the paper: >= 0.95
    assert result["error_m_p95"] == pytest.approx(p95_m, abs=0.005), result
