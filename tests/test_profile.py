"""Task profiles: measured through the real data plane, saved and loaded exactly, scaled for other hardware."""

import subprocess
import sys

import numpy as np
import pytest
import yaml

from livemap.config import ConfigError
from livemap.partition import PARTITIONS, partition
from livemap.trace import open_trace
from tools.profile import WARMUP_FRAMES, profile_trace
from tools.sim.profile import EDGE_COMBINE, load_profile, save_profile


@pytest.fixture(scope="module")
def profile(small_trace):
    return profile_trace(small_trace, detector="oracle", features="none", command="test")


def test_a_profile_has_one_aligned_row_per_frame_and_the_tables_stages(profile, small_trace):
    trace = open_trace(small_trace)
    frames = sum(len(trace.frame_records(v)) for v in trace.vehicles) - WARMUP_FRAMES
    for y in PARTITIONS:
        samples, row = profile.partitions[y], partition(y)
        assert samples.frames == frames
        assert list(samples.onboard_ms) == ["acquire", *row.vehicle_stages]
        assert list(samples.edge_ms) == ["decode", *row.edge_plane_stages, EDGE_COMBINE]
        assert profile.task_table(y).shape == (frames, 4)
    # Partition invariance: the edge publishes the same deltas whatever y was, so the downlink is the same.
    assert all(profile.partitions[y].downlink_bytes == profile.partitions[0].downlink_bytes for y in PARTITIONS)
    # What the table is for: raw images dwarf everything; from y = 3 on a frame is a few hundred bytes.
    up = {y: np.mean(profile.partitions[y].uplink_bytes) for y in PARTITIONS}
    assert up[0] > 100 * up[1] and up[1] > up[2] and up[3] < 2000 and up[4] > up[3]
    assert profile.vehicle_hardware.cpu_cores >= 1 and profile.features == "none"


def test_scaling_multiplies_compute_and_keeps_sizes(profile):
    slow = profile.scaled(vehicle_scale=3.0, edge_scale=0.5)
    for y in PARTITIONS:
        a, b = profile.task_table(y), slow.task_table(y)
        np.testing.assert_allclose(b[:, 0], 3.0 * a[:, 0])
        np.testing.assert_allclose(b[:, 2], 0.5 * a[:, 2])
        np.testing.assert_array_equal(b[:, [1, 3]], a[:, [1, 3]])
    assert slow.scaled(vehicle_scale=2.0).vehicle_scale == 6.0


def test_save_and_load_round_trip_and_bad_files_name_the_key(profile, tmp_path):
    path = tmp_path / "p.yaml"
    save_profile(profile, path)
    assert path.read_text().startswith("# test\n")
    assert load_profile(path) == profile
    data = yaml.safe_load(path.read_text())
    data["partitions"]["2"]["uplink_bytes"] = data["partitions"]["2"]["uplink_bytes"][:-1]
    del data["partitions"]["4"]
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError) as err:
        load_profile(path)
    message = str(err.value)
    assert str(path) in message and "partitions.2" in message and "one value per frame" in message
    with pytest.raises(ConfigError, match="cannot read the profile"):
        load_profile(tmp_path / "missing.yaml")


def test_the_cli_needs_a_trace_or_a_profile(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "tools.cli", "profile", "--out", str(tmp_path / "p.yaml")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip() == ("livemap: error: --trace DIR (measure a profile) or --from PROFILE (derive one) "
                                   "is required")
