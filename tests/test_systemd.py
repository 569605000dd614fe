"""The unit files are valid systemd units (``systemd-analyze verify``) that start the real daemons, with and
without the GPU drop-in that ``systemd/install.sh`` writes; the install script's dry run for each role; the
shipped configurations run as shipped."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
INSTALL = ROOT / "systemd" / "install.sh"


@pytest.fixture(scope="module")
def dry_runs(tmp_path_factory) -> dict[str, str]:
    """Each dry run the tests read, made once (each reads its configuration through the daemon: seconds)."""
    tmp = tmp_path_factory.mktemp("install")
    dev = fake_gpu_nodes(tmp)
    runs = {"jetson": dry_run(tmp, "jetson", dev_root=dev)}
    for role in ("edge", "vehicle"):
        runs[f"{role}-cpu"] = dry_run(tmp, role, "--config", str(cpu_config(tmp, role)), dev_root=dev)
        runs[f"{role}-gpu"] = dry_run(tmp, role, "--config", str(gpu_config(tmp, role)), dev_root=dev)
    runs["edge-gpu-no-nodes"] = dry_run(tmp, "edge", "--config", str(gpu_config(tmp, "edge")), dev_root=tmp / "empty")
    return runs


def dry_run(tmp_path: Path, role: str, *args: str, dev_root: Path | None = None) -> str:
    env = {**os.environ, "PYTHON": sys.executable, "PYTHONPATH": str(ROOT),
           "LIVEMAP_DEV_ROOT": str(dev_root or tmp_path / "no-dev")}
    result = subprocess.run(["bash", str(INSTALL), "--dry-run", *args, role], capture_output=True, text=True,
                            env=env, timeout=120)
    assert result.returncode == 0, result.stderr
    return result.stdout


def written(output: str) -> dict[str, str]:
    """The files a dry run would write: path -> content."""
    return {m.group(1): m.group(2) for m in re.finditer(r"^--- write (\S+) \(mode \d+\)\n(.*?)^--- end \1\n",
                                                         output, re.S | re.M)}


def commands(output: str) -> list[str]:
    return [line[2:] for line in output.splitlines() if line.startswith("+ ")]


def fake_gpu_nodes(tmp_path: Path) -> Path:
    """A device folder with a discrete GPU's and a Jetson's nodes (plain files stand in for the devices)."""
    dev = tmp_path / "dev"
    for name in ("nvidia0", "nvidiactl", "nvidia-uvm", "nvhost-ctrl", "nvhost-ctrl-gpu", "nvmap", "null", "sda"):
        (dev / name).parent.mkdir(parents=True, exist_ok=True)
        (dev / name).write_text("")
    return dev


def cpu_config(tmp_path: Path, role: str) -> Path:
    text = (ROOT / "config" / f"{role}.yaml").read_text()
    text, n = re.subn(r"providers: \[[a-z, ]+\]", "providers: [cpu]", text)
    assert n == 1
    path = tmp_path / f"{role}-cpu.yaml"
    path.write_text(text)
    return path


def gpu_config(tmp_path: Path, role: str) -> Path:
    path = tmp_path / f"{role}-gpu.yaml"
    path.write_text(cpu_config(tmp_path, role).read_text().replace("providers: [cpu]", "providers: [cuda, cpu]"))
    return path


# ---------------------------------------------------------------------------------------------- the script


def test_jetson_installs_without_pypi_onnxruntime_and_sees_the_systems_packages(dry_runs):
    out = dry_runs["jetson"]
    cmds = commands(out)
    assert f"{sys.executable} -m venv --system-site-packages /opt/livemap/venv" in cmds
    assert f"/opt/livemap/venv/bin/pip install --quiet {ROOT}[jetson]" in cmds
    assert any("import onnxruntime, pyrealsense2" in c for c in cmds)  # the system's, checked after the venv
    files = written(out)
    assert set(files) == {"/etc/livemap/vehicle.yaml", "/etc/systemd/system/livemap-vehicle.service",
                          "/etc/systemd/system/livemap-vehicle.service.d/gpu.conf"}
    shipped = (ROOT / "config" / "vehicle.yaml").read_text()
    curve_off = "  curve: false               # systemd/install.sh turns it on in the configuration it installs\n"
    assert files["/etc/livemap/vehicle.yaml"] == shipped.replace(curve_off, "  curve: true\n")  # CURVE on installed
    allowed = re.findall(r"^DeviceAllow=(\S+) rw$", files["/etc/systemd/system/livemap-vehicle.service.d/gpu.conf"],
                         re.M)
    assert allowed == ["/dev/nvidia-uvm", "/dev/nvidia0", "/dev/nvidiactl", "/dev/nvhost-ctrl", "/dev/nvhost-ctrl-gpu",
                       "/dev/nvmap"]  # the GPU's nodes only: not /dev/null's or a disk's
    assert cmds[-2:] == ["systemctl daemon-reload", "systemctl enable livemap-vehicle.service"]
    # the jetson extra is the vehicle's without the PyPI packages that would shadow the system's
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    names = {re.split(r"[<>=;\[ ]", req)[0] for req in extras["jetson"]}
    assert not names & {"onnxruntime", "onnxruntime-gpu", "pyrealsense2", "livemap"}
    assert set(extras["vehicle"]) == {"livemap[jetson]", "onnxruntime>=1.16",
                                      "pyrealsense2>=2.55; platform_machine == 'x86_64'"}


@pytest.mark.parametrize("role", ["edge", "vehicle"])
def test_the_gpu_drop_in_only_where_the_configuration_asks(dry_runs, role):
    cpu = dry_runs[f"{role}-cpu"]
    assert f"/etc/systemd/system/livemap-{role}.service.d/gpu.conf" not in written(cpu)
    assert "no GPU in" in cpu and "keeps its devices closed" in cpu
    assert f"{sys.executable} -m venv /opt/livemap/venv" in commands(cpu)  # its own packages, no system ones
    assert f"/opt/livemap/venv/bin/pip install --quiet {ROOT}[{role}]" in commands(cpu)
    dropin = written(dry_runs[f"{role}-gpu"])[f"/etc/systemd/system/livemap-{role}.service.d/gpu.conf"]
    assert dropin.splitlines()[1:] == ["[Service]", "PrivateDevices=no", "DevicePolicy=closed",
                                       "DeviceAllow=/dev/nvidia-uvm rw", "DeviceAllow=/dev/nvidia0 rw",
                                       "DeviceAllow=/dev/nvidiactl rw", "DeviceAllow=/dev/nvhost-ctrl rw",
                                       "DeviceAllow=/dev/nvhost-ctrl-gpu rw", "DeviceAllow=/dev/nvmap rw"]
    if role == "edge":
        nowhere = dry_runs["edge-gpu-no-nodes"]
        assert "asks for a GPU but no GPU device nodes" in nowhere
        assert not any("gpu.conf" in f for f in written(nowhere))


def test_the_script_refuses_what_it_cannot_do(tmp_path):
    for args, message in ((["moon"], "usage:"), (["--config", str(tmp_path / "none.yaml"), "edge"], "not found")):
        result = subprocess.run(["bash", str(INSTALL), "--dry-run", *args], capture_output=True, text=True, timeout=60)
        assert result.returncode != 0 and message in result.stderr, result.stderr
    bad = tmp_path / "bad.yaml"
    bad.write_text("workers: 0\n")
    result = subprocess.run(["bash", str(INSTALL), "--dry-run", "--config", str(bad), "edge"], capture_output=True,
                            text=True, timeout=60, env={**os.environ, "PYTHON": sys.executable})
    assert result.returncode != 0 and "workers" in result.stderr and "refuses it" in result.stderr, result.stderr


# ---------------------------------------------------------------------------------------------- the units


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
@pytest.mark.parametrize("gpu", [False, True], ids=["cpu", "gpu"])
@pytest.mark.parametrize("role", ["edge", "vehicle"])
def test_units_verify(tmp_path, dry_runs, role, gpu):
    unit = (ROOT / "systemd" / f"livemap-{role}.service").read_text()
    assert "Type=notify" in unit and "WatchdogSec=" in unit and "Restart=on-failure" in unit
    assert f"--config /etc/livemap/{role}.yaml" in unit
    # verify needs the ExecStart binary to exist: point it at this checkout's installed entry point.
    binary = shutil.which(f"livemap-{role}") or str(Path(sys.executable).parent / f"livemap-{role}")
    local = tmp_path / "units" / f"livemap-{role}.service"
    local.parent.mkdir()
    local.write_text(unit.replace(f"/opt/livemap/venv/bin/livemap-{role}", binary))
    names = [local.name]
    if gpu:  # the drop-in install.sh writes for a GPU configuration, beside the unit (verify reads it there)
        out = dry_runs[f"{role}-gpu"]
        dropin = local.parent / f"{local.name}.d" / "gpu.conf"
        dropin.parent.mkdir()
        dropin.write_text(written(out)[f"/etc/systemd/system/livemap-{role}.service.d/gpu.conf"])
        names.append(dropin.name)
    result = subprocess.run(["systemd-analyze", "verify", str(local)], capture_output=True, text=True, timeout=60)
    problems = [line for line in result.stderr.splitlines()
                if any(n in line for n in names) and any(w in line for w in ("Unknown", "Failed", "Invalid"))]
    assert result.returncode == 0 and not problems, result.stderr


# ---------------------------------------------------------------------------------------------- as shipped


def test_example_configs_validate():
    from livemap.config import EdgeConfig, VehicleConfig, load_config

    edge = load_config(ROOT / "config" / "edge.yaml", EdgeConfig)
    vehicle = load_config(ROOT / "config" / "vehicle.yaml", VehicleConfig)
    for plane in (edge.data_plane, vehicle.data_plane):  # the package's own models, found from this checkout
        assert Path(plane.detector) == ROOT / "models" / "detector-real.onnx"  # real cameras
        assert plane.vae == ROOT / "models" / "vae_encoder.onnx"
    o = vehicle.origin  # one map frame: the edge's and the vehicle's
    assert edge.web.origin_wgs84 == (o.latitude_deg, o.longitude_deg, o.height_m)
    assert vehicle.placing_pose is vehicle.pose and vehicle.pose.type == "nmea"
    assert load_config(ROOT / "config" / "vehicle.yaml", VehicleConfig, ["source=/some/trace"]).placing_pose is None


def run_daemon(module: str, *args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, env=env,
                          timeout=timeout_s, cwd=ROOT.parent)  # not from the checkout: paths must not be relative


def test_shipped_vehicle_config_without_its_devices_is_one_line_and_exit_2():
    """No camera here (and no receiver): each is named in one line, exit 2, before any model loads."""
    pytest.importorskip("pyrealsense2")
    config = str(ROOT / "config" / "vehicle.yaml")
    result = run_daemon("vehicle_agent.daemon", "--config", config)
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2 and lines == [f"livemap-vehicle: error: {config}: source (realsense): no RealSense "
                                                "camera connected (check the USB cable and the udev rules)"], \
        result.stderr
    static = "pose={type: static, enu_m: [0, 0, 1.5]}"
    result = run_daemon("vehicle_agent.daemon", "--config", config, "--set", "source={type: realsense, serial: X1}",
                        "--set", static)
    last = result.stderr.strip().splitlines()[-1]
    assert result.returncode == 2 and "source (realsense): no RealSense camera" in last, result.stderr


def test_shipped_vehicle_config_names_a_missing_receiver_or_recording(small_trace, tmp_path):
    pytest.importorskip("pyrealsense2")
    from livemap.realsense import record_frames_to_file
    from livemap.trace import open_trace

    recording = tmp_path / "drive.db3"
    record_frames_to_file(recording, list(open_trace(small_trace).frames("cav_0"))[:2])
    config = str(ROOT / "config" / "vehicle.yaml")
    tty = tmp_path / "ttyNONE"
    result = run_daemon("vehicle_agent.daemon", "--config", config, "--set", f"source={recording}",
                        "--set", f"pose.port={tty}")
    assert result.returncode == 2 and result.stderr.strip().splitlines() == [
        f"livemap-vehicle: error: {config}: pose (nmea): GNSS receiver at {tty}: [Errno 2] could not open port "
        f"{tty}: [Errno 2] No such file or directory: '{tty}'"], result.stderr
    result = run_daemon("vehicle_agent.daemon", "--config", config, "--set", f"source={tmp_path / 'none.db3'}")
    assert result.returncode == 2 and result.stderr.strip().splitlines() == [
        f"livemap-vehicle: error: {config}: source (recording): {tmp_path / 'none.db3'}: missing (no such "
        "recording)"], result.stderr


def test_shipped_vehicle_config_runs_a_trace(small_trace, tmp_path):
    """``--set source=DIR``: the camera and the receiver give way to a trace with its own poses; the edge is not
    there, so every frame runs locally with the shipped models."""
    records = tmp_path / "records.jsonl"
    result = run_daemon("vehicle_agent.daemon", "--config", str(ROOT / "config" / "vehicle.yaml"),
                        "--set", f"source={small_trace}", "--set", "max_frames=2", "--set", "replay=fast",
                        "--set", "edge_timeout_s=0.5", "--set", "heartbeat_s=0.1", "--set", f"records={records}",
                        "--set", "data_plane.onnx_threads=1")
    assert result.returncode == 0, result.stderr
    assert "pose (nmea) not used: a trace's frames keep their own poses" in result.stderr
    assert "livemap-vehicle cav_0: 2 frames (edge 0, local 2, skipped 0)" in result.stderr, result.stderr
    assert len(records.read_text().splitlines()) == 2
