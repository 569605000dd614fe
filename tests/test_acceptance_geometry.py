"""The foundation's acceptance check on full-size traces (slow: about a minute per scenario).

    .venv/bin/python -m pytest -m slow tests/test_acceptance_geometry.py
"""

import pytest

from livemap.config import GeneratorConfig
from tools.geometry_check import check_projection


@pytest.mark.slow
@pytest.mark.parametrize("scenario, seed", [("intersection", 7001), ("grid", 7002), ("highway", 7003)])
def test_lifted_centres_within_half_a_metre(tmp_path, scenario, seed):
    from tools.citygen.generate import generate_trace

    out = tmp_path / scenario
    generate_trace(GeneratorConfig(scenario=scenario, vehicles=4, seconds=10.0, seed=seed), out, progress=False)
    result = check_projection(out, min_visible_fraction=0.7, max_range_m=50.0, tolerance_m=0.5)
    assert result["objects_checked"] > 200
    assert result["within_tolerance_fraction"] >= 0.95, result
