"""Typed configuration, validated once at start (pydantic).

``load_config(path, Model, overrides)`` reads a YAML file, applies ``key.sub=value`` overrides (values
parsed as YAML scalars) and validates: an unknown key, a wrong type or an out-of-range value is a
``ConfigError`` naming the file and the key.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal, Sequence, TypeVar

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from livemap.classes import CLASS_NAMES

M = TypeVar("M", bound=BaseModel)


class ConfigError(ValueError):
    """A configuration file or override is invalid; the message names the file and key."""


class StrictModel(BaseModel):
    """Base of every configuration section: unknown keys are errors, values are not coerced loosely."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class CameraConfig(StrictModel):
    """The paper's front RGB-D camera (741x540, 54.04 degree horizontal FOV, 50 m perception range)."""

    width_px: int = Field(741, ge=16, le=4096)
    height_px: int = Field(540, ge=16, le=4096)
    hfov_deg: float = Field(54.04, gt=1.0, lt=170.0)
    range_m: float = Field(50.0, gt=0.0, le=500.0)
    height_m: float = Field(1.5, gt=0.0, le=10.0, description="mounting height above the road")
    pitch_deg: float = Field(0.0, ge=-45.0, le=45.0)


class DepthNoiseConfig(StrictModel):
    """A RealSense-like depth error: sigma = k * z^2, plus randomly invalid pixels and a maximum range."""

    enabled: bool = False
    sigma_per_m2: float = Field(0.001, ge=0.0, le=0.1, description="sigma_m = sigma_per_m2 * depth_m^2")
    invalid_fraction: float = Field(0.01, ge=0.0, le=0.9)
    max_depth_m: float = Field(65.0, gt=0.0, le=65.535)


class GeneratorConfig(StrictModel):
    """``livemap trace generate``: every CLI flag has a key here."""

    scenario: Literal["intersection", "highway", "grid"] = "intersection"
    vehicles: int = Field(4, ge=1, le=64, description="connected vehicles with cameras")
    background_vehicles: int = Field(30, ge=0, le=2000)
    pedestrians: int = Field(40, ge=0, le=2000)
    seconds: float = Field(10.0, gt=0.0, le=3600.0)
    fps: float = Field(10.0, gt=0.0, le=60.0)
    seed: int = Field(0, ge=0, le=2**31 - 1)
    warmup_s: float = Field(20.0, ge=0.0, le=600.0, description="SUMO time simulated before recording")
    sumo_net: Path | None = None
    sumo_routes: Path | None = None
    camera: CameraConfig = CameraConfig()
    depth_noise: DepthNoiseConfig = DepthNoiseConfig()

    @model_validator(mode="after")
    def _routes_need_net(self) -> "GeneratorConfig":
        if self.sumo_routes is not None and self.sumo_net is None:
            raise ValueError("sumo_routes needs sumo_net")
        return self


def _set_path(data: dict, dotted: str, value, source: str) -> None:
    keys = dotted.split(".")
    node = data
    for key in keys[:-1]:
        child = node.setdefault(key, {})
        if not isinstance(child, dict):
            raise ConfigError(f"{source}: {dotted}: {key} is not a section")
        node = child
    node[keys[-1]] = value


def parse_override(text: str) -> tuple[str, object]:
    """``key.sub=value`` with the value read as a YAML scalar (so ``3``, ``true``, ``[1, 2]`` work)."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected key=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set {text!r}: empty key")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as exc:
        raise ConfigError(f"--set {text!r}: value is not valid YAML ({exc})") from None
    return key, value


def _format_errors(source: str, exc: ValidationError) -> str:
    lines = []
    for err in exc.errors():
        key = ".".join(str(p) for p in err["loc"]) or "(top level)"
        if err["type"] == "extra_forbidden":
            lines.append(f"{source}: unknown key '{key}'")
        else:
            lines.append(f"{source}: {key}: {err['msg']} (got {err.get('input')!r})")
    return "\n".join(lines)


def validate_config(model: type[M], data: dict, source: str) -> M:
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format_errors(source, exc)) from None


def load_config(path: Path | str | None, model: type[M], overrides: Sequence[str] = (),
                values: dict | None = None) -> M:
    """Read, override and validate. ``values`` (e.g. from CLI flags) apply after the file and before ``--set``."""
    data: dict = {}
    source = "<defaults>"
    if path is not None:
        path = Path(path)
        source = str(path)
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ConfigError(f"{path}: configuration file not found") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{path}: unreadable ({exc})") from None
        try:
            loaded = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML ({exc})") from None
        if loaded is None:
            loaded = {}
        if not isinstance(loaded, dict):
            raise ConfigError(f"{path}: the top level must be a mapping of keys to values")
        data = loaded
    for key, value in (values or {}).items():
        _set_path(data, key, value, source)
    for text in overrides:
        key, value = parse_override(text)
        _set_path(data, key, value, f"{source} (--set {key})")
    return validate_config(model, data, source)


def dump_config(config: BaseModel) -> str:
    """The effective configuration as YAML (for ``--print-config``)."""
    return yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)



class MatchingConfig(StrictModel):
    """The paper's location-aware matching: D = feature term + w * geo distance^2 (eq. 5)."""

    gate_m: float = Field(100.0, gt=0.0, le=1000.0, description="candidates within this of the prediction")
    geo_weight_per_m2: float = Field(1.0, ge=0.0, le=1e3, description="w: cost per squared metre")
    vae_weight: float = Field(0.05, ge=0.0, le=1e3, description="cost per unit squared latent distance")
    orb_weight: float = Field(2.0, ge=0.0, le=1e3, description="cost per unit ORB distance (0..1)")
    new_object_cost: float = Field(4.0, gt=0.0, le=1e6, description="above this a detection is a new object")
    # Centre estimates of long vehicles scatter more (their orientation is read off the box): the geo term
    # is measured in units of this scale (1 m where not listed).
    class_scale_m: dict[str, float] = Field(default_factory=lambda: {"truck": 1.5, "bus": 2.0, "train": 2.0})

    @model_validator(mode="after")
    def _known_classes(self) -> "MatchingConfig":
        for cls, scale in self.class_scale_m.items():
            if cls not in CLASS_NAMES:
                raise ValueError(f"class_scale_m: unknown class {cls!r}")
            if not 0.1 <= scale <= 50.0:
                raise ValueError(f"class_scale_m.{cls}: must be in [0.1, 50] m, got {scale}")
        return self

    def scales_m(self) -> np.ndarray:
        """Geo scale per class index."""
        return np.array([self.class_scale_m.get(c, 1.0) for c in CLASS_NAMES])


class MapConfig(StrictModel):
    """The edge's map: combination, expiry and what each object remembers."""

    ttl_s: float = Field(1.0, gt=0.0, le=60.0, description="objects not seen for this long expire")
    combine_window_s: float = Field(0.3, ge=0.0, le=10.0, description="views combined into one position")
    trajectory_window_s: float = Field(1.0, gt=0.0, le=30.0, description="history the velocity is fitted to")
    trajectory_min_span_s: float = Field(0.15, ge=0.0, le=30.0, description="no velocity from a shorter history")
    history_len: int = Field(10, ge=2, le=100)
    max_features_per_object: int = Field(8, ge=1, le=64, description="bounded multi-view feature set")
    index_slack_m: float = Field(5.0, gt=0.0, le=100.0, description="movement before the spatial index is rebuilt")
    matching: MatchingConfig = MatchingConfig()
