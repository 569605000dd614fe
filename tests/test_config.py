import pytest

from livemap.config import ConfigError, GeneratorConfig, dump_config, load_config, parse_override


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
