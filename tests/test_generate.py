"""The synthetic city generator, run for real (SUMO through libsumo, moderngl on EGL/llvmpipe)."""

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from livemap.classes import CLASS_NAMES
from livemap.config import GeneratorConfig
from livemap.geometry import box_corners_m, camera_to_pixel, world_to_camera
from livemap.trace import open_trace
from tests.conftest import SMALL_TRACE
from tools.geometry_check import check_projection


def livemap(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "tools.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_small_trace_is_complete(small_trace):
    trace = open_trace(small_trace)
    assert trace.vehicles == ["cav_0", "cav_1"]
    steps = trace.steps()
    assert len(steps) == round(SMALL_TRACE["seconds"] * SMALL_TRACE["fps"])
    classes = {o.cls for s in steps for o in s["objects"].values()}
    assert {"car", "person", "traffic light", "fire hydrant"} <= classes <= set(CLASS_NAMES)
    for vid in trace.vehicles:
        frames = list(trace.frames(vid))
        assert len(frames) == len(steps)
        f = frames[0]
        assert f.color.shape == (540, 741, 3) and f.depth_m.shape == (540, 741)
        assert 0.3 < (f.depth_m > 0).mean() <= 1.0
        # The camera's own car is ground truth but never in its own view.
        own = trace.vehicle_object_ids[vid]
        assert own in steps[0]["objects"]
        assert all(o.bbox is None for fr in frames for o in fr.objects if o.id == own)


def test_boxes_are_inside_the_projected_ground_truth(small_trace):
    """The id pass and the geometry module agree: every visible box lies within the box's projection."""
    trace = open_trace(small_trace)
    checked = 0
    for vid in trace.vehicles:
        for frame in trace.frames(vid, load_images=False):
            for obj in frame.objects:
                if obj.bbox is None:
                    continue
                p = world_to_camera(box_corners_m(obj.center_m, obj.size_m, obj.yaw_rad), frame.cam_to_world)
                if (p[:, 2] < 0.2).any():
                    continue  # partly behind the camera: projection of the corners is not a bound
                u, v, _ = camera_to_pixel(p, frame.intrinsics)
                u0, v0, u1, v1 = obj.bbox
                assert u0 >= u.min() - 1.0 and u1 <= u.max() + 1.0, (obj, u.min(), u.max())
                assert v0 >= v.min() - 1.0 and v1 <= v.max() + 1.0, (obj, v.min(), v.max())
                assert 0.0 < obj.visible_fraction <= 1.0
                checked += 1
    assert checked > 50


def test_lifted_box_centres_land_on_their_objects(small_trace):
    result = check_projection(small_trace)
    assert result["objects_checked"] > 30
    assert result["within_tolerance_fraction"] >= 0.95, result


def test_same_seed_same_trace(small_trace, tmp_path):
    from tools.citygen.generate import generate_trace

    config = GeneratorConfig(**{**SMALL_TRACE, "seconds": 0.6})
    generate_trace(config, tmp_path / "again", progress=False)

    def digest(root: Path, names):
        return {n: hashlib.sha256((root / n).read_bytes()).hexdigest() for n in names}

    names = ["vehicles/cav_0/color/000000.png", "vehicles/cav_1/depth/000002.png"]
    assert digest(tmp_path / "again", names) == digest(small_trace, names)
    first = (small_trace / "objects.jsonl").read_text().splitlines()[:3]
    assert (tmp_path / "again" / "objects.jsonl").read_text().splitlines() == first


def test_depth_noise_model(tmp_path):
    from tools.citygen.generate import apply_depth_noise
    from livemap.config import DepthNoiseConfig

    depth = np.full((200, 200), 20.0, np.float32)
    depth[:10] = 0.0
    noisy = apply_depth_noise(depth, DepthNoiseConfig(enabled=True, sigma_per_m2=0.001, invalid_fraction=0.05),
                              np.random.default_rng(0))
    valid = noisy[10:] > 0
    assert (noisy[:10] == 0).all()
    assert 0.93 < valid.mean() < 0.97
    assert np.std(noisy[10:][valid]) == pytest.approx(0.001 * 20.0 ** 2, rel=0.05)
    far = apply_depth_noise(np.full((4, 4), 70.0, np.float32), DepthNoiseConfig(enabled=True), np.random.default_rng(0))
    assert (far == 0).all()


def test_cli_generate_info_and_json(tmp_path):
    out = tmp_path / "hw"
    result = livemap("trace", "generate", "--scenario", "highway", "--vehicles", "1", "--background-vehicles", "8",
                     "--pedestrians", "4", "--seconds", "0.4", "--fps", "5", "--seed", "3", "--set", "warmup_s=5",
                     "--out", str(out), "--no-progress", "--json", str(tmp_path / "gen.json"))
    assert result.returncode == 0, result.stderr
    assert json.loads((tmp_path / "gen.json").read_text())["frames"] == 2
    info = livemap("trace", "info", str(out), "--check-images", "--json", str(tmp_path / "info.json"))
    assert info.returncode == 0, info.stderr
    assert "scenario highway" in info.stdout
    summary = json.loads((tmp_path / "info.json").read_text())
    assert summary["vehicles"]["cav_0"]["frames"] == 2 and summary["images_checked"]


@pytest.mark.parametrize("args, message", [
    (["--scenario", "moon"], "invalid choice: 'moon'"),
    (["--sumo-net", "/nonexistent/city.net.xml"], "/nonexistent/city.net.xml: SUMO file does not exist"),
    (["--set", "camera.zoom=2"], "unknown key 'camera.zoom'"),
    (["--fps", "0"], "fps"),
])
def test_cli_bad_input(tmp_path, args, message):
    out = tmp_path / "never"
    result = livemap("trace", "generate", *args, "--out", str(out), "--no-progress")
    assert result.returncode != 0
    assert message in result.stderr
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_cli_not_a_sumo_network(tmp_path):
    net = tmp_path / "city.net.xml"
    net.write_text("hello")
    result = livemap("trace", "generate", "--sumo-net", str(net), "--out", str(tmp_path / "t"), "--no-progress")
    assert result.returncode == 2 and f"{net}: not a SUMO network file" in result.stderr
    assert not (tmp_path / "t").exists()


def test_cli_refuses_to_overwrite(small_trace):
    result = livemap("trace", "generate", "--out", str(small_trace), "--seconds", "0.2", "--no-progress")
    assert result.returncode == 2 and "already exists" in result.stderr
    assert open_trace(small_trace).steps()  # untouched


def test_users_own_sumo_scenario(tmp_path):
    from tools.citygen.network import build_network

    net = build_network("grid", tmp_path / "mine")
    routes = tmp_path / "mine" / "extra.rou.xml"
    routes.write_text('<routes><vType id="van" vClass="delivery" length="5.5" width="2" height="2.4"/>'
                      '<vehicle id="my_van" type="van" depart="0"><route edges="J00_J10 J10_J20"/></vehicle>'
                      '</routes>')
    out = tmp_path / "t"
    result = livemap("trace", "generate", "--sumo-net", str(net), "--sumo-routes", str(routes), "--vehicles", "1",
                     "--background-vehicles", "3", "--pedestrians", "2", "--seconds", "0.4", "--fps", "5",
                     "--set", "warmup_s=1", "--out", str(out), "--no-progress")
    assert result.returncode == 0, result.stderr
    trace = open_trace(out)
    assert trace.meta["scenario"] == "user"
    classes = [o.cls for o in trace.steps()[0]["objects"].values()]
    assert "truck" in classes  # the user's delivery van, mapped from its vClass


def test_background_classes_in_config_are_the_generators():
    from typing import get_args

    from livemap.config import BackgroundClass
    from tools.citygen.mobility import VEHICLE_TYPES

    assert set(get_args(BackgroundClass)) == {t[2] for t in VEHICLE_TYPES}


def test_traffic_mix_shares():
    from tools.citygen.mobility import VEHICLE_TYPES, background_type_shares

    classes = np.array([t[2] for t in VEHICLE_TYPES])
    default = background_type_shares()
    assert default.sum() == pytest.approx(1.0)
    mixed = background_type_shares({"bus": 0.2, "bicycle": 0.3})
    assert mixed[classes == "bus"].sum() == pytest.approx(0.2)
    assert mixed[classes == "bicycle"].sum() == pytest.approx(0.3)
    rest = ~np.isin(classes, ["bus", "bicycle"])
    assert mixed[rest].sum() == pytest.approx(0.5)
    # the classes not named, and the types within a class, keep their default proportions
    np.testing.assert_allclose(mixed[rest] / mixed[rest].sum(), default[rest] / default[rest].sum())
    only_trucks = background_type_shares({"truck": 1.0})
    assert only_trucks[classes == "truck"].sum() == pytest.approx(1.0) and (only_trucks[classes != "truck"] == 0).all()
    with pytest.raises(ValueError, match="person"):
        background_type_shares({"person": 0.1})


def test_cli_traffic_mix_changes_the_background_traffic(tmp_path):
    out = tmp_path / "buses"
    result = livemap("trace", "generate", "--scenario", "grid", "--vehicles", "1", "--background-vehicles", "12",
                     "--pedestrians", "0", "--seconds", "0.2", "--fps", "5", "--seed", "4", "--set", "warmup_s=3",
                     "--set", "traffic_mix.bus=1.0", "--out", str(out), "--no-progress")
    assert result.returncode == 0, result.stderr
    trace = open_trace(out)
    assert trace.meta["generator"]["traffic_mix"] == {"bus": 1.0}
    road_users = [o.cls for step in trace.steps() for o in step["objects"].values()
                  if o.cls in ("car", "bus", "truck", "motorcycle", "bicycle")]
    assert road_users.count("bus") >= 10
    assert set(road_users) <= {"bus", "car"} and road_users.count("car") <= len(trace.steps())  # the camera car
    bad = livemap("trace", "generate", "--set", "traffic_mix.bus=0.8", "--set", "traffic_mix.car=0.5",
                  "--out", str(tmp_path / "never"))
    assert bad.returncode == 2 and "traffic_mix: shares add up to 1.3" in bad.stderr
    assert not (tmp_path / "never").exists()


def test_cli_output_into_a_closed_pipe_ends_quietly(small_trace):
    reader = subprocess.Popen([sys.executable, "-m", "tools.cli", "trace", "info", str(small_trace)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    reader.stdout.close()  # like `| head` that has read its lines and gone
    _, err = reader.communicate(timeout=60)
    assert reader.returncode == 141 and b"Traceback" not in err, err.decode()
