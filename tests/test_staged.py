"""The staged scenes (tools.citygen.staged): deterministic, and they contain what they claim."""

import math
from typing import get_args

import numpy as np
import pytest

from livemap.config import STAGED_SCENARIOS as CONFIG_STAGED, ConfigError, GeneratorConfig, load_config
from livemap.trace import observable, open_trace
from livemap.geometry import camera_pose
from tools.citygen.staged import POSE_ERRORS, STAGED_SCENARIOS, PoseError, StagedMobility, staged_actors

STEP_S = 0.1


def track(scenario: str, seed: int, seconds: float) -> dict[str, dict[float, tuple]]:
    """sumo id -> {t_s: MobileObject} over a scene's steps."""
    mobility = StagedMobility(scenario, STEP_S, seed, seconds)
    out: dict[str, dict] = {}
    for step in range(int(round(seconds / STEP_S))):
        for o in mobility.step():
            out.setdefault(o.sumo_id, {})[round(step * STEP_S, 3)] = o
    return out


def closest(a: dict, b: dict) -> tuple[float, float]:
    """(least ground distance, its time) of two tracks over the steps both are present."""
    return min((math.dist(a[t].center_m[:2], b[t].center_m[:2]), t) for t in a if t in b)


def test_config_and_generator_agree_on_the_staged_names():
    assert CONFIG_STAGED == STAGED_SCENARIOS
    assert set(STAGED_SCENARIOS) <= set(get_args(GeneratorConfig.model_fields["scenario"].annotation))
    with pytest.raises(ConfigError, match="staged scene on the built-in roads: not with sumo_net"):
        load_config(None, GeneratorConfig, [], values={"scenario": "crossing", "sumo_net": "/tmp/x.net.xml"})
    with pytest.raises(ValueError, match="unknown staged scenario 'moon'"):
        staged_actors("moon", 0, 1.0)


@pytest.mark.parametrize("scenario", STAGED_SCENARIOS)
def test_scenes_are_deterministic_per_seed(scenario):
    assert staged_actors(scenario, 4, 8.0) == staged_actors(scenario, 4, 8.0)
    assert staged_actors(scenario, 4, 8.0) != staged_actors(scenario, 5, 8.0)  # the seed shifts the timing


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_crossing_pedestrians_meet_inside_the_gate(seed):
    tracks = track("crossing", seed, 8.0)
    # Pair 1 passes 0.6 m apart (x 42.0 and 42.6, at the same walking speed from mirrored starts) ...
    d, t = closest(tracks["ped_a"], tracks["ped_b"])
    assert 0.6 - 1e-9 <= d <= math.hypot(0.6, 2 * 1.3 * STEP_S / 2)  # between steps they close 2.6 m/s
    a, b = tracks["ped_a"], tracks["ped_b"]
    t_after = round(t + 1.0, 3)  # ... and goes on: a northwards, b southwards
    assert a[t_after].center_m[1] > 0.5 and b[t_after].center_m[1] < -0.5
    # Pair 2 meets 0.5 m apart, stands 0.5 s, and both walk back where they came from.
    c, e = tracks["ped_c"], tracks["ped_d"]
    d, t = closest(c, e)
    assert d == pytest.approx(0.5, abs=1e-6)
    assert 3.3 + 2.25 / 1.2 - 0.05 <= t <= 3.9 + 2.25 / 1.2 + 0.55
    late = round(t + 1.5, 3)
    assert c[late].center_m[1] < -0.5 and e[late].center_m[1] > 0.5
    assert all(o.speed_mps == 0.0 for o in tracks["cav_0"].values())  # the cameras are parked


@pytest.mark.parametrize("seed", [0, 3])
def test_reentry_pedestrians_pass_each_other_in_the_truck_shadow(seed):
    tracks = track("reentry", seed, 7.0)
    d, t = closest(tracks["ped_n"], tracks["ped_s"])
    assert 0.6 - 1e-9 <= d <= math.hypot(0.6, 2 * 1.2 * STEP_S / 2)
    # They meet at y = -1 (4.5 m from both starts at 1.2 m/s), in the band the truck hides.
    assert tracks["ped_n"][t].center_m[1] == pytest.approx(-1.0, abs=0.13)
    assert 0.2 - 0.3 + 4.5 / 1.2 - 0.06 <= t <= 0.2 + 0.3 + 4.5 / 1.2 + 0.06


def test_a_pose_error_moves_and_turns_the_recorded_pose_by_exactly_its_amounts():
    # A camera at (60, 1.6, 1.5) heading west (yaw pi): 3 m ahead of it is 3 m further west, 1 m to its left is
    # 1 m further south; the heading turns 1.5 degrees counter-clockwise about the vertical.
    true = camera_pose((60.0, 1.6, 1.5), math.pi)
    believed = PoseError(3.0, 1.0, 1.5).believed(true, math.pi)
    assert believed[:3, 3] == pytest.approx([57.0, 0.6, 1.5], abs=1e-12)
    assert math.atan2(believed[1, 2], believed[0, 2]) == pytest.approx(-math.pi + math.radians(1.5), abs=1e-12)
    np.testing.assert_allclose(believed[:3, :3], camera_pose((0, 0, 0), math.pi + math.radians(1.5))[:3, :3],
                               atol=1e-12)
    assert PoseError(0.0, 0.0, 0.0).believed(true, math.pi) == pytest.approx(true)


def test_disagreement_the_mislocalised_camera_puts_each_truck_beyond_the_gate():
    """cav_1 reports the pose POSE_ERRORS says (3 m along, 1 m across, 1.5 degrees); a point it sees where it
    really is lands where its reported pose puts it: at 2 s the parked trucks 3.48 and 3.37 m from where they
    are, the one driving away 3.36 m (3.27 m at 10 m ahead, 3.61 m at 40 m: the heading error grows with range),
    beyond a truck's gate (3 m: scale 1.5 x sqrt(new-object cost 4 / geo weight 1))."""
    from livemap.config import MatchingConfig
    from livemap.map import effective_gate_m

    assert POSE_ERRORS == {"disagreement": {"cav_1": PoseError(3.0, 1.0, 1.5)}}
    assert StagedMobility("disagreement", STEP_S, 0, 5.0).pose_errors == {"cav_1": PoseError(3.0, 1.0, 1.5)}
    assert StagedMobility("crossing", STEP_S, 0, 5.0).pose_errors == {}
    actors = {a.sumo_id: a for a in staged_actors("disagreement", 0, 5.0)}
    assert [k for k in actors if k.startswith("cav_")] == ["cav_0", "cav_1", "cav_2"]
    assert {actors[k].cls for k in actors if k.startswith("bg_")} == {"truck"}  # only trucks are seen twice
    gate = effective_gate_m(MatchingConfig(), 1.5)
    assert gate == pytest.approx(3.0)
    cam = actors["cav_1"]
    x, y = cam.position(2.0)
    true = camera_pose((x, y, 1.5), cam.yaw_rad)
    reported = POSE_ERRORS["disagreement"]["cav_1"].believed(true, cam.yaw_rad)
    misplaced = []
    for k in ("bg_truck", "bg_truck2", "bg_truck3"):
        p = np.array([*actors[k].position(2.0), 1.5, 1.0])
        seen = reported @ np.linalg.inv(true) @ p
        misplaced.append(float(np.hypot(*(seen[:2] - p[:2]))))
    assert misplaced == pytest.approx([3.480, 3.370, 3.358], abs=0.005)
    assert min(misplaced) > gate


@pytest.mark.slow
def test_a_generated_disagreement_trace_records_the_believed_pose(tmp_path):
    """The trace holds cav_1's reported pose (the images are from where it is) and says so in its meta."""
    from tools.citygen.generate import generate_trace

    generate_trace(GeneratorConfig(scenario="disagreement", seconds=0.2, seed=1), tmp_path / "t", progress=False)
    trace = open_trace(tmp_path / "t")
    assert trace.meta["pose_errors"] == {"cav_1": {"along_m": 3.0, "across_m": 1.0, "yaw_deg": 1.5}}
    actors = {a.sumo_id: a for a in staged_actors("disagreement", 1, 0.2)}
    for vid, shift in (("cav_0", (0.0, 0.0)), ("cav_1", (-3.0, -1.0)), ("cav_2", (0.0, 0.0))):
        frame = next(iter(trace.frames(vid, load_images=False)))
        x, y = actors[vid].position(0.0)
        length = actors[vid].size_m[0]
        # the camera sits 0.2 m behind the vehicle's front; heading west, ahead is -x
        assert frame.cam_to_world[:2, 3] == pytest.approx([x - (length / 2 - 0.2) + shift[0], y + shift[1]], abs=1e-6)


@pytest.mark.slow
def test_generated_reentry_trace_hides_both_pedestrians_longer_than_the_ttl(tmp_path):
    """The rendered truth: each pedestrian is observable by no camera for > 1 s (map.ttl_s), then seen again."""
    from tools.citygen.generate import generate_trace
    from tools.evaluate import EvalConfig

    config = GeneratorConfig(scenario="reentry", seconds=7.0, seed=1)
    generate_trace(config, tmp_path / "t", progress=False)
    trace = open_trace(tmp_path / "t")
    ev = EvalConfig()
    seen: dict[int, set[float]] = {}
    for vid in trace.vehicles:
        for fr in trace.frames(vid):
            for o in fr.objects:
                if o.cls == "person":
                    seen.setdefault(o.id, set())
                    if observable(o, fr.cam_to_world[:3, 3], ev.min_visible_fraction, ev.min_box_px, ev.range_m):
                        seen[o.id].add(round(fr.t_s, 3))
    assert len(seen) == 2
    for times in seen.values():
        ts = np.array(sorted(times))
        gaps = np.diff(ts)
        assert gaps.max() > 2.0 and ts[0] < 1.0 and ts[-1] > 6.0


@pytest.mark.slow
@pytest.mark.parametrize("scenario, seconds", [("crossing", 8.0), ("reentry", 7.0)])
def test_appearance_pays_on_the_staged_scenes(tmp_path, scenario, seconds):
    """End to end (oracle detector, the shipped VAE): the VAE keeps the identities that location alone
    loses. Measured on seed 1 (docs/design.md, "Matching"): crossing: none 2 identity switches, IDF1
    0.898, VAE 0 and 0.975; reentry: none 2 and 0.823, VAE 0 and 0.978."""
    from tools.citygen.generate import generate_trace
    from tools.evaluate import SHIPPED_VAE, evaluate

    if not SHIPPED_VAE.exists():
        pytest.skip("no shipped VAE encoder")
    generate_trace(GeneratorConfig(scenario=scenario, seconds=seconds, seed=1), tmp_path / "t", progress=False)
    none = evaluate(tmp_path / "t", detector="oracle", features="none")
    vae = evaluate(tmp_path / "t", detector="oracle", features="vae")
    assert none["id_switches"] >= 2 and vae["id_switches"] == 0
    assert vae["idf1"] >= none["idf1"] + 0.07
    assert vae["detected_ratio"] >= none["detected_ratio"] - 0.005
