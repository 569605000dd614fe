"""The transmit-power unit is a valid systemd template that runs ``livemap-emu txpower`` on its instance's device."""

import os
import shutil
import subprocess

import pytest

from tests.emu_support import ROOT

UNIT = ROOT / "systemd" / "livemap-txpower@.service"


def test_unit_runs_the_schedule_with_only_the_capability_iw_needs():
    unit = UNIT.read_text()
    assert ("ExecStart=/opt/livemap/venv/bin/livemap-emu txpower --dev %i --schedule /etc/livemap/txpower.yaml"
            in unit.splitlines())
    assert "AmbientCapabilities=CAP_NET_ADMIN" in unit and "CapabilityBoundingSet=CAP_NET_ADMIN" in unit
    assert "User=livemap" in unit


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_unit_verifies(tmp_path):
    binary = shutil.which("livemap-emu") or str(ROOT / ".venv" / "bin" / "livemap-emu")
    if not os.path.exists(binary):  # not installed yet (an old venv): any executable stands in for it
        binary = shutil.which("true")
    local = tmp_path / UNIT.name
    local.write_text(UNIT.read_text().replace("/opt/livemap/venv/bin/livemap-emu", binary))
    instance = tmp_path / "livemap-txpower@wlan0.service"  # verify loads the template for the instance
    result = subprocess.run(["systemd-analyze", "verify", str(instance)], capture_output=True, text=True, timeout=60)
    problems = [line for line in result.stderr.splitlines()
                if "livemap-txpower" in line and any(w in line for w in ("Unknown", "Failed", "Invalid"))]
    assert result.returncode == 0 and not problems, result.stderr
