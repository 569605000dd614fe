"""Shared fixtures. A small real trace is generated once per test session (SUMO + moderngl, a few seconds)."""

from __future__ import annotations

from pathlib import Path

import pytest

from livemap.config import GeneratorConfig

SMALL_TRACE = dict(scenario="intersection", vehicles=2, background_vehicles=25, pedestrians=40, seconds=1.6,
                   fps=5.0, seed=101, warmup_s=15.0)


@pytest.fixture(scope="session")
def small_trace(tmp_path_factory) -> Path:
    from tools.citygen.generate import generate_trace

    out = tmp_path_factory.mktemp("traces") / "small"
    generate_trace(GeneratorConfig(**SMALL_TRACE), out, progress=False)
    return out
