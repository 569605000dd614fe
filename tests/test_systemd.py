"""The unit files are valid systemd units (``systemd-analyze verify``) that start the real daemons."""

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
@pytest.mark.parametrize("role", ["edge", "vehicle"])
def test_units_verify(tmp_path, role):
    unit = (ROOT / "systemd" / f"livemap-{role}.service").read_text()
    assert "Type=notify" in unit and "WatchdogSec=" in unit and "Restart=on-failure" in unit
    assert f"--config /etc/livemap/{role}.yaml" in unit
    # verify needs the ExecStart binary to exist: point it at this checkout's installed entry point.
    binary = shutil.which(f"livemap-{role}") or str(ROOT / ".venv" / "bin" / f"livemap-{role}")
    local = tmp_path / f"livemap-{role}.service"
    local.write_text(unit.replace(f"/opt/livemap/venv/bin/livemap-{role}", binary))
    result = subprocess.run(["systemd-analyze", "verify", str(local)], capture_output=True, text=True, timeout=60)
    problems = [line for line in result.stderr.splitlines()
                if local.name in line and any(word in line for word in ("Unknown", "Failed", "Invalid"))]
    assert result.returncode == 0 and not problems, result.stderr


def test_example_configs_validate():
    from livemap.config import EdgeConfig, VehicleConfig, load_config

    load_config(ROOT / "config" / "edge.yaml", EdgeConfig)
    load_config(ROOT / "config" / "vehicle.yaml", VehicleConfig)
