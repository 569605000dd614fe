from pathlib import Path

import pytest

from livemap.config import (
    ConfigError,
    GeneratorConfig,
    RealSenseSourceConfig,
    RecordingSourceConfig,
    TraceSourceConfig,
    VehicleConfig,
    dump_config,
    load_config,
    parse_override,
)


def write(tmp_path, text):
    path = tmp_path / "gen.yaml"
    path.write_text(text)
    return path


def test_defaults_are_the_papers_camera():
    config = load_config(None, GeneratorConfig)
    assert (config.camera.width_px, config.camera.height_px, config.camera.hfov_deg) == (741, 540, 54.04)
    assert config.camera.range_m == 50.0


def test_file_values_and_overrides(tmp_path):
    path = write(tmp_path, "scenario: grid\nvehicles: 3\ncamera:\n  height_m: 1.7\n")
    config = load_config(path, GeneratorConfig, ["camera.pitch_deg=-2.5", "seed=9"], values={"vehicles": 5})
    assert config.scenario == "grid" and config.vehicles == 5 and config.seed == 9
    assert config.camera.height_m == 1.7 and config.camera.pitch_deg == -2.5
    assert "scenario: grid" in dump_config(config)


def test_unknown_key_names_key_and_file(tmp_path):
    path = write(tmp_path, "scenario: grid\ncamera:\n  heigth_m: 1.7\n")
    with pytest.raises(ConfigError) as err:
        load_config(path, GeneratorConfig)
    assert str(path) in str(err.value) and "camera.heigth_m" in str(err.value) and "unknown key" in str(err.value)


@pytest.mark.parametrize("text, key", [("vehicles: many\n", "vehicles"), ("fps: -1\n", "fps"),
                                       ("scenario: moon\n", "scenario"), ("vehicles: 1000\n", "vehicles"),
                                       ("depth_noise:\n  invalid_fraction: 2\n", "depth_noise.invalid_fraction")])
def test_wrong_type_or_out_of_range(tmp_path, text, key):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_config(path, GeneratorConfig)
    assert str(path) in str(err.value) and key in str(err.value)


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.yaml", GeneratorConfig)
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(write(tmp_path, "a: [1, 2\n"), GeneratorConfig)
    with pytest.raises(ConfigError, match="mapping"):
        load_config(write(tmp_path, "- 1\n- 2\n"), GeneratorConfig)


def test_override_syntax():
    assert parse_override("camera.height_m=1.6") == ("camera.height_m", 1.6)
    with pytest.raises(ConfigError, match="key=value"):
        parse_override("camera.height_m")
    with pytest.raises(ConfigError, match="empty key"):
        parse_override("camera..x=1")
    with pytest.raises(ConfigError, match="not a section"):
        load_config(None, GeneratorConfig, ["seed=1", "seed.x=2"])


def test_routes_need_a_network():
    with pytest.raises(ConfigError, match="sumo_routes needs sumo_net"):
        load_config(None, GeneratorConfig, ["sumo_routes=/tmp/r.rou.xml"])


# ------------------------------------------------------------------------------------------- blame and keys


def test_a_bad_set_value_is_blamed_on_the_set(tmp_path):
    path = write(tmp_path, "seed: 3\n")
    with pytest.raises(ConfigError) as err:
        load_config(path, GeneratorConfig, ["camera.height_m=-1"])
    assert str(err.value) == "--set camera.height_m: Input should be greater than 0 (got -1)"
    with pytest.raises(ConfigError) as err:
        load_config(None, GeneratorConfig, ["camera={height_m: -1}"])  # a whole section from --set
    assert str(err.value) == "--set camera: camera.height_m: Input should be greater than 0 (got -1)"
    with pytest.raises(ConfigError) as err:
        load_config(path, GeneratorConfig, ["camera.zoom=2"])
    assert str(err.value) == "--set camera.zoom: unknown key 'camera.zoom'"
    with pytest.raises(ConfigError) as err:  # a later --set of the section replaces an earlier key's blame
        load_config(path, GeneratorConfig, ["camera.height_m=-1", "camera={pitch_deg: 90}"])
    assert str(err.value) == "--set camera: camera.pitch_deg: Input should be less than or equal to 45 (got 90)"
    with pytest.raises(ConfigError) as err:  # the file's value is the file's
        load_config(write(tmp_path, "camera:\n  height_m: -1\n"), GeneratorConfig, ["seed=1"])
    assert str(err.value) == f"{tmp_path / 'gen.yaml'}: camera.height_m: Input should be greater than 0 (got -1)"
    with pytest.raises(ConfigError) as err:
        load_config(None, GeneratorConfig, values={"vehicles": 100})
    assert str(err.value) == "command line (vehicles): vehicles: Input should be less than or equal to 64 (got 100)"


def test_a_section_check_names_the_sets_inside_it(tmp_path):
    with pytest.raises(ConfigError) as err:
        load_config(None, GeneratorConfig, ["traffic_mix.bus=0.8", "traffic_mix.car=0.5"])
    assert str(err.value) == ("<defaults> (with --set traffic_mix.bus, --set traffic_mix.car): (top level): "
                              "traffic_mix: shares add up to 1.3; they must add up to at most 1 (exactly 1 when "
                              "every class is named)")


def test_a_dictionary_key_reads_as_a_dotted_key():
    with pytest.raises(ConfigError) as err:
        load_config(None, GeneratorConfig, ["traffic_mix.tram=0.1"])
    message = str(err.value)
    assert "[key]" not in message
    assert message == ("--set traffic_mix.tram: Input should be 'car', 'bus', 'truck', 'motorcycle' or 'bicycle' "
                       "(got 'tram')")


# ------------------------------------------------------------------------------------------- vehicle source


def vehicle(tmp_path, text):
    path = tmp_path / "vehicle.yaml"
    path.write_text("vehicle_id: cav_0\n" + text)
    return path


def test_source_variants(tmp_path):
    trace = load_config(vehicle(tmp_path, "source: {type: trace, path: /data/t, vehicle: cav_2}\n"), VehicleConfig)
    assert isinstance(trace.source, TraceSourceConfig)
    assert (trace.source.path, trace.source.vehicle) == (Path("/data/t"), "cav_2")
    rec = load_config(vehicle(tmp_path, "source:\n  type: recording\n  path: d.db3\n  poses: p.jsonl\n"), VehicleConfig)
    assert isinstance(rec.source, RecordingSourceConfig) and (rec.source.path, rec.source.poses) == \
        (Path("d.db3"), Path("p.jsonl"))
    assert load_config(vehicle(tmp_path, "source: {type: recording, path: d.db3}\n"), VehicleConfig).source.poses is None
    fixed = "pose: {type: static, enu_m: [1, 2, 3]}\n"  # a live camera needs a pose
    cam = load_config(vehicle(tmp_path, "source: {type: realsense, serial: 844212070123}\n" + fixed), VehicleConfig)
    assert isinstance(cam.source, RealSenseSourceConfig) and cam.source.serial == "844212070123"
    assert load_config(vehicle(tmp_path, "source: {type: realsense}\n" + fixed), VehicleConfig).source.serial is None
    assert "type: realsense" in dump_config(cam)
    over = load_config(vehicle(tmp_path, "source: {type: trace, path: /t}\n"), VehicleConfig,
                       ["source.vehicle=cav_1"])
    assert over.source.vehicle == "cav_1"


@pytest.mark.parametrize("text, override, message", [
    ("source: {type: trace, path: /t, poses: p.jsonl}\n", None, "{file}: unknown key 'source.poses'"),
    ("source: {type: realsense, path: /t}\n", None, "{file}: unknown key 'source.path'"),
    ("source: {type: recording}\n", None, "{file}: source.path: required"),
    ("source: {path: /t}\n", None, "{file}: source.type: required"),
    ("source: {type: lidar}\n", None,
     "{file}: source.type: must be one of 'trace', 'recording', 'realsense' (got 'lidar')"),
    ("source: 3\n", None, "{file}: source: must be a section of keys and values (got 3)"),
    ("source: {type: trace, path: [1]}\n", None, "{file}: source.path: Input is not a valid path for <class 'pathlib.Path'> (got [1])"),
    ("source: {type: trace, path: /t}\n", "source.vehicle=[1]", "--set source.vehicle: Input should be a valid "
                                                                "string (got [1])"),
    ("source: {type: trace, path: /t}\n", "source.type=moon",
     "--set source.type: must be one of 'trace', 'recording', 'realsense' (got 'moon')"),
    ("source: {type: trace, path: /t}\n", "source_vehicle=cav_1", "--set source_vehicle: unknown key 'source_vehicle'"),
    ("", None, "{file}: source: required"),
])
def test_bad_source_sections_name_the_key(tmp_path, text, override, message):
    path = vehicle(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_config(path, VehicleConfig, [override] if override else [])
    assert str(err.value) == message.format(file=path)



def test_a_bare_source_path_is_a_trace_or_a_recording(tmp_path):
    """``--set source=PATH`` (the shipped vehicle.yaml's camera replaced by a trace or a recording)."""
    path = vehicle(tmp_path, "source: {type: realsense}\npose: {type: static, enu_m: [0, 0, 1]}\n")
    trace = load_config(path, VehicleConfig, ["source=/data/trace"]).source
    assert isinstance(trace, TraceSourceConfig) and (trace.path, trace.vehicle) == (Path("/data/trace"), None)
    for name in ("drive.db3", "old.BAG"):
        rec = load_config(path, VehicleConfig, [f"source=/data/{name}"]).source
        assert isinstance(rec, RecordingSourceConfig) and rec.path == Path(f"/data/{name}") and rec.poses is None


# ------------------------------------------------------------------------------------------- poses, models


def test_a_live_camera_without_a_pose_is_refused(tmp_path):
    with pytest.raises(ConfigError) as err:
        load_config(vehicle(tmp_path, "source: {type: realsense}\n"), VehicleConfig)
    assert str(err.value).startswith(f"{tmp_path / 'vehicle.yaml'}: (top level): pose: a live camera needs a pose "
                                     "source")


def test_pose_variants_and_the_origin_they_need(tmp_path):
    from livemap.config import GpsdPoseConfig, NmeaPoseConfig, SidecarPoseConfig, StaticPoseConfig

    origin = "origin: {latitude_deg: 48.1, longitude_deg: 11.5, height_m: 520}\n"
    trace = "source: {type: trace, path: /t}\n"
    nmea = load_config(vehicle(tmp_path, trace + origin + "pose: {type: nmea, port: /dev/gnss0, baud: 115200, "
                                                          "mount: {lever_arm_m: [1.2, 0, -0.3], pitch_deg: -5}}\n"),
                       VehicleConfig)
    assert isinstance(nmea.pose, NmeaPoseConfig) and (nmea.pose.port, nmea.pose.baud) == (Path("/dev/gnss0"), 115200)
    assert nmea.pose.mount.lever_arm_m == (1.2, 0.0, -0.3) and nmea.pose.mount.pitch_deg == -5.0
    assert (nmea.pose.max_age_s, nmea.pose.max_gap_s, nmea.pose.heading) == (0.3, 1.0, "auto")
    assert (nmea.origin.latitude_deg, nmea.origin.longitude_deg, nmea.origin.height_m) == (48.1, 11.5, 520.0)
    gpsd = load_config(vehicle(tmp_path, trace + origin + "pose: {type: gpsd}\n"), VehicleConfig).pose
    assert isinstance(gpsd, GpsdPoseConfig) and (gpsd.host, gpsd.port) == ("127.0.0.1", 2947)
    side = load_config(vehicle(tmp_path, trace + "pose: {type: sidecar, path: p.jsonl}\n"), VehicleConfig).pose
    assert isinstance(side, SidecarPoseConfig) and side.tolerance_s == 0.05
    fixed = load_config(vehicle(tmp_path, trace + "pose: {type: static, enu_m: [1, 2, 3], heading_deg: 90}\n"),
                        VehicleConfig).pose
    assert isinstance(fixed, StaticPoseConfig) and fixed.enu_m == (1.0, 2.0, 3.0) and fixed.position is None


@pytest.mark.parametrize("text, message", [
    ("pose: {type: nmea, port: /dev/gnss0}\n", "{file}: (top level): origin: pose type 'nmea' gives WGS84 "
                                                "positions; the map's east-north-up frame needs its origin"),
    ("pose: {type: static, position: {latitude_deg: 1, longitude_deg: 2}}\n",
     "{file}: (top level): origin: pose type 'static' gives WGS84 positions"),
    ("pose: {type: static}\n", "{file}: pose: a static pose needs exactly one of position (WGS84) and enu_m"),
    ("pose: {type: nmea}\n", "{file}: pose.port: required"),
    ("pose: {type: compass}\n", "{file}: pose.type: must be one of 'nmea', 'gpsd', 'static', 'sidecar' (got "
                                 "'compass')"),
    ("origin: {latitude_deg: 91, longitude_deg: 0}\npose: {type: gpsd}\n",
     "{file}: origin.latitude_deg: Input should be less than or equal to 90 (got 91)"),
    ("pose: {type: gpsd, max_age_s: 0}\n", "{file}: pose.max_age_s: Input should be greater than 0 (got 0)"),
])
def test_bad_pose_sections_name_the_key(tmp_path, text, message):
    path = vehicle(tmp_path, "source: {type: trace, path: /t}\n" + text)
    with pytest.raises(ConfigError) as err:
        load_config(path, VehicleConfig)
    assert str(err.value).startswith(message.format(file=path)), str(err.value)


def test_shipped_model_paths_resolve_to_the_packages_models():
    from livemap.config import SHIPPED_MODELS_DIR, DataPlaneConfig

    root = Path(__file__).resolve().parent.parent
    assert SHIPPED_MODELS_DIR == root / "models"  # a checkout; an installed package has models/ beside livemap/
    plane = DataPlaneConfig(detector="shipped:detector.onnx", vae="shipped:vae_encoder.onnx")
    assert plane.detector == str(root / "models" / "detector.onnx")
    assert plane.vae == root / "models" / "vae_encoder.onnx"
    assert DataPlaneConfig(detector="/opt/d.onnx").detector == "/opt/d.onnx"  # other paths are left alone
    for bad in ("shipped:", "shipped:../secret.onnx", "shipped:/etc/passwd"):
        with pytest.raises(ConfigError, match="shipped:NAME names a file of the shipped models/ folder"):
            load_config(None, VehicleConfig, ["vehicle_id=a", "source=/t", f"data_plane.detector='{bad}'"])


def test_execution_providers():
    from livemap.config import DataPlaneConfig

    default = DataPlaneConfig().execution
    assert (default.providers, default.device_id, default.tensorrt_fp16, default.tensorrt_engine_cache) == \
        (["tensorrt", "cuda", "cpu"], 0, True, None)
    assert default.wants_gpu and not DataPlaneConfig(execution={"providers": ["cpu"]}).execution.wants_gpu
    with pytest.raises(ConfigError) as err:
        load_config(None, VehicleConfig, ["vehicle_id=a", "source=/t", "data_plane.execution.providers=[cuda, cuda]"])
    assert str(err.value) == ("--set data_plane.execution.providers: each provider at most once, got ['cuda', 'cuda'] "
                              "(got ['cuda', 'cuda'])")
    with pytest.raises(ConfigError) as err:
        load_config(None, VehicleConfig, ["vehicle_id=a", "source=/t", "data_plane.execution.providers=[rocm]"])
    assert "data_plane.execution.providers.0" in str(err.value) and "'tensorrt', 'cuda' or 'cpu'" in str(err.value)
