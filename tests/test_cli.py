"""The ``livemap`` command line's own output: numbers formatted, errors as one line (``tools.cli.main``)."""

from __future__ import annotations

from tools.cli import main
from tools.geometry_check import check_projection


def test_check_geometry_prints_errors_in_millimetres(small_trace, capsys):
    assert main(["trace", "check-geometry", str(small_trace)]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    result = check_projection(small_trace)
    assert first == (f"{result['objects_checked']} mostly visible objects within 50 m: "
                     f"{100 * result['within_tolerance_fraction']:.1f}% lifted within 0.5 m of their box "
                     f"(median error {result['error_m_median']:.3f} m, p95 {result['error_m_p95']:.3f} m, "
                     f"{result['invalid_depth']} without valid depth)")
    assert result["objects_checked"] > 0 and result["error_m_p95"] is not None


def test_every_configuration_error_is_on_one_line(capsys):
    assert main(["trace", "generate", "--set", "camera.zoom=2", "--set", "fps=0", "--print-config"]) == 2
    assert capsys.readouterr().err == ("livemap: error: --set fps: Input should be greater than 0 (got 0); "
                                       "--set camera.zoom: unknown key 'camera.zoom'\n")


def test_trace_generate_flags_reach_the_configuration(capsys):
    assert main(["trace", "generate", "--render-style", "street", "--antialiasing", "none", "--print-config"]) == 0
    printed = capsys.readouterr().out
    assert "render_style: street" in printed and "antialiasing: none" in printed
