"""Typed configuration, validated once at start (pydantic).

``load_config(path, Model, overrides)`` reads a YAML file, applies ``key.sub=value`` overrides (values
parsed as YAML scalars) and validates: an unknown key, a wrong type or an out-of-range value is a
``ConfigError`` naming the file and the key.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal, Sequence, TypeVar, Union, get_args

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from livemap.classes import CLASS_NAMES, CONFUSABLE_CLASS_GROUPS, class_group_ids
from livemap.limits import MAX_MESSAGE_BYTES, VEHICLE_ID_PATTERN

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


# the classes SUMO's background traffic is drawn from (tools.citygen.mobility.VEHICLE_TYPES; a test keeps the two
# alike: the config cannot import the generator, which needs SUMO and OpenGL)
# the staged scenes (tools.citygen.staged.STAGED_SCENARIOS; a test keeps the two alike)
STAGED_SCENARIOS = ("crossing", "reentry", "disagreement")
BackgroundClass = Literal["car", "bus", "truck", "motorcycle", "bicycle"]


class GeneratorConfig(StrictModel):
    """``livemap trace generate``: every CLI flag has a key here."""

    # The staged scenes (tools.citygen.staged: crossing, reentry, disagreement) script their own actors and
    # parked cameras on the intersection's roads: vehicles, background_vehicles, pedestrians and warmup_s do
    # not apply to them.
    scenario: Literal["intersection", "highway", "grid", "crossing", "reentry", "disagreement"] = "intersection"
    vehicles: int = Field(4, ge=1, le=64, description="connected vehicles with cameras")
    background_vehicles: int = Field(30, ge=0, le=2000)
    pedestrians: int = Field(40, ge=0, le=2000)
    seconds: float = Field(10.0, gt=0.0, le=3600.0)
    fps: float = Field(10.0, gt=0.0, le=60.0)
    seed: int = Field(0, ge=0, le=2**31 - 1)
    warmup_s: float = Field(20.0, ge=0.0, le=600.0, description="SUMO time simulated before recording")
    sumo_net: Path | None = None
    sumo_routes: Path | None = None
    traffic_mix: dict[BackgroundClass, float] | None = Field(
        None, description="share of the background vehicles per class, e.g. {bus: 0.2, bicycle: 0.2}; the "
        "classes not named share the rest in their default proportions (the default mix when unset)")
    camera: CameraConfig = CameraConfig()
    depth_noise: DepthNoiseConfig = DepthNoiseConfig()
    render_style: Literal["flat", "street"] = Field(
        "flat", description="flat: the low-poly look the shipped detector was trained on; street: smooth "
        "shading, rounded vehicles, human figures, textures, anti-aliasing, shadows, sensor noise and blur")
    antialiasing: Literal["msaa4", "none"] = Field(
        "msaa4", description="the street style's anti-aliasing: msaa4 (4x multisampling, the default) or none "
        "(about 1.3x the rendered frames/s on a CPU's llvmpipe, jagged edges; for bulk generation)")

    @model_validator(mode="after")
    def _routes_need_net(self) -> "GeneratorConfig":
        if self.sumo_routes is not None and self.sumo_net is None:
            raise ValueError("sumo_routes needs sumo_net")
        if self.sumo_net is not None and self.scenario in STAGED_SCENARIOS:
            raise ValueError(f"scenario {self.scenario} is a staged scene on the built-in roads: not with sumo_net")
        return self

    @model_validator(mode="after")
    def _mix_is_shares(self) -> "GeneratorConfig":
        if self.traffic_mix is None:
            return self
        bad = {cls: share for cls, share in self.traffic_mix.items() if not 0.0 <= share <= 1.0}
        if bad:
            raise ValueError(f"traffic_mix: shares must lie in [0, 1], got {bad}")
        total = sum(self.traffic_mix.values())
        every_class_named = set(self.traffic_mix) == set(get_args(BackgroundClass))
        if total > 1.0 + 1e-9 or (every_class_named and abs(total - 1.0) > 1e-9):
            raise ValueError(f"traffic_mix: shares add up to {total:g}; they must add up to at most 1 "
                             "(exactly 1 when every class is named)")
        return self


def _set_path(data: dict, dotted: str, value, origin: str) -> None:
    keys = dotted.split(".")
    node = data
    for key in keys[:-1]:
        child = node.setdefault(key, {})
        if not isinstance(child, dict):
            raise ConfigError(f"{origin}: {key} is not a section")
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


def _key_parts(model: type[BaseModel], loc: Sequence) -> list[str]:
    """A pydantic error location as the configuration's keys: without the tag a discriminated union puts in
    (``source.trace.path`` is the key ``source.path``) and without ``[key]`` (a bad dictionary key)."""
    parts: list[str] = []
    node: object = model
    tag_key: str | None = None  # set: the next item is a discriminated union's tag
    for item in loc:
        if tag_key is not None:
            node, tag_key = _union_member(node, tag_key, item), None
            continue
        if item == "[key]":
            continue
        parts.append(str(item))
        field = node.model_fields.get(item) if isinstance(node, type) and issubclass(node, BaseModel) else None
        node = None if field is None else field.annotation
        if field is not None and isinstance(field.discriminator, str):
            tag_key = field.discriminator
        elif field is not None:  # an optional discriminated union: Optional[Annotated[Union, Field(discriminator)]]
            for arg in get_args(node):
                tagged = [m for m in getattr(arg, "__metadata__", ())
                          if isinstance(getattr(m, "discriminator", None), str)]
                if tagged:
                    node, tag_key = get_args(arg)[0], tagged[0].discriminator
    return parts


def _union_member(union: object, tag_key: str, tag: object) -> object:
    """The member of a discriminated union whose ``tag_key`` literal is ``tag`` (None if none is)."""
    for member in get_args(union):
        if isinstance(member, type) and issubclass(member, BaseModel) and tag_key in member.model_fields \
                and tag in get_args(member.model_fields[tag_key].annotation):
            return member
    return None


def _message(err: dict) -> str:
    kind, value = err["type"], err.get("input")
    if kind == "missing":
        return "required"
    if kind == "union_tag_invalid":
        return f"must be one of {err['ctx']['expected_tags']} (got {err['ctx']['tag']!r})"
    if kind == "union_tag_not_found":
        return "required"
    if kind == "model_attributes_type":
        return f"must be a section of keys and values (got {value!r})"
    text = err["msg"].removeprefix("Value error, ")
    return text if isinstance(value, dict) else f"{text} (got {value!r})"  # a section's own check: no dump


def _format_errors(source: str, exc: ValidationError, model: type[BaseModel],
                   origins: dict[str, str] | None = None) -> str:
    """One line per error: ``ORIGIN: key.sub: what is wrong``. The origin is the ``--set`` (or other
    override, from ``origins``: dotted key -> who set it) that set the key or a section above it, else
    ``source`` (the file, or ``<defaults>``); an error about a whole section that overrides reach into names
    them too."""
    origins = origins or {}
    lines = []
    for err in exc.errors():
        parts = _key_parts(model, err["loc"])
        if err["type"] in ("union_tag_invalid", "union_tag_not_found"):  # the error is the tag's
            parts.append(err["ctx"]["discriminator"].strip("'"))
        key = ".".join(parts) or "(top level)"
        prefixes = [".".join(parts[:n]) for n in range(len(parts), 0, -1)]
        origin = next((origins[p] for p in prefixes if p in origins), None)
        if origin is None:
            inside = [o for k, o in origins.items() if not parts or k.startswith(key + ".")]
            origin = source + (f" (with {', '.join(inside)})" if inside else "")
        if err["type"] == "extra_forbidden":
            lines.append(f"{origin}: unknown key '{key}'")
        elif origin == f"--set {key}":
            lines.append(f"{origin}: {_message(err)}")
        else:
            lines.append(f"{origin}: {key}: {_message(err)}")
    return "\n".join(lines)


def validate_config(model: type[M], data: dict, source: str, origins: dict[str, str] | None = None) -> M:
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format_errors(source, exc, model, origins)) from None


def load_config(path: Path | str | None, model: type[M], overrides: Sequence[str] = (),
                values: dict | None = None) -> M:
    """Read, override and validate. ``values`` (e.g. from CLI flags) apply after the file and before ``--set``.

    An error names where the bad value came from: ``--set KEY`` for an override, ``command line (KEY)`` for
    ``values``, else the file (``<defaults>`` without one)."""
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
    origins: dict[str, str] = {}  # dotted key -> the override that set it last

    def apply(key: str, value, origin: str) -> None:
        _set_path(data, key, value, origin)
        for earlier in [k for k in origins if k.startswith(key + ".")]:  # replaced with the section
            del origins[earlier]
        origins[key] = origin

    for key, value in (values or {}).items():
        apply(key, value, f"command line ({key})")
    for text in overrides:
        key, value = parse_override(text)
        apply(key, value, f"--set {key}")
    return validate_config(model, data, source, origins)


def dump_config(config: BaseModel) -> str:
    """The effective configuration as YAML (for ``--print-config``)."""
    return yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)



def _confusable_groups() -> list[list[str]]:
    return [list(g) for g in CONFUSABLE_CLASS_GROUPS]


def _check_class_groups(key: str, groups: list[list[str]]) -> None:
    try:
        class_group_ids(groups)
    except ValueError as exc:
        raise ValueError(f"{key}: {exc}") from None


class MatchingConfig(StrictModel):
    """The paper's location-aware matching: D = feature term + w * geo distance^2 (eq. 5)."""

    gate_m: float = Field(100.0, gt=0.0, le=1000.0, description="candidates within this of the prediction")
    geo_weight_per_m2: float = Field(1.0, ge=0.0, le=1e3, description="w: cost per squared metre")
    # 0.01: chosen with the shipped models on tuning traces (intersection seeds 114, 115; models/CHANGELOG.md):
    # with positions this good a heavier appearance term splits objects whose views look different (0.05:
    # MOTA 0.60 / 0.44 there, 0.01: 0.63 / 0.48)
    vae_weight: float = Field(0.01, ge=0.0, le=1e3, description="cost per unit squared latent distance")
    orb_weight: float = Field(2.0, ge=0.0, le=1e3, description="cost per unit ORB distance (0..1)")
    new_object_cost: float = Field(4.0, gt=0.0, le=1e6, description="above this a detection is a new object")
    # livemap.map.match_frame, docs/design.md "Matching": where two candidates lie inside the gate the feature
    # cost above the detection's best-looking candidate's weighs this much more in the assignment. 10: on the
    # staged crossing scene it ends the identity switches of two people passing (docs/design.md).
    feature_decides_weight: float = Field(
        10.0, ge=0.0, le=1e3, description="weight of the feature cost (above the row's least) between contested "
                                         "candidates inside the gate; 0: off")
    # livemap.map.match_frame, docs/design.md "Matching": a detection may join an object up to this many times
    # its class's gate away when it looks like it (the re-identification limits, map.reid_max_*): two
    # vehicles' estimates of one object differ by more than the gate when one is mislocalised, and only the
    # look can say it is one object. 2: chosen on the staged disagreement scene (seeds 1, 2).
    beyond_gate_factor: float = Field(
        2.0, ge=1.0, le=10.0, description="how far (x the class's gate) a look-alike may be matched; 1: never "
                                         "beyond the gate")
    # Centre estimates of long vehicles scatter more (their orientation is read off the box): the geo term
    # is measured in units of this scale (1 m where not listed).
    class_scale_m: dict[str, float] = Field(default_factory=lambda: {"truck": 1.5, "bus": 2.0, "train": 2.0})
    class_groups: list[list[str]] = Field(
        default_factory=_confusable_groups,
        description="classes that may match one map object (its class: the best supported); others must agree")

    @model_validator(mode="after")
    def _known_classes(self) -> "MatchingConfig":
        for cls, scale in self.class_scale_m.items():
            if cls not in CLASS_NAMES:
                raise ValueError(f"class_scale_m: unknown class {cls!r}")
            if not 0.1 <= scale <= 50.0:
                raise ValueError(f"class_scale_m.{cls}: must be in [0.1, 50] m, got {scale}")
        _check_class_groups("class_groups", self.class_groups)
        return self

    def group_ids(self) -> np.ndarray:
        """Group index per class index: detections and objects may match only within a group."""
        return np.array(class_group_ids(self.class_groups), np.int32)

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
    # What a consumer sees (livemap.map.reported_view). 3 and 0.1 s: chosen on tuning traces (intersection
    # seeds 114, 115; models/CHANGELOG.md): most false detections last one or two frames.
    report_min_observations: int = Field(
        3, ge=1, le=1000, description="detections combined before an object is reported (confirmed)")
    # 1.0 (overlapping footprints, the rule detection.duplicate_width_fraction applies to one frame): chosen
    # on twelve tuning traces (models/CHANGELOG.md): it cuts the false positives by 30%, most of them cars and
    # traffic lights held twice, for 16 more misses; 1.5 tied, 2.0 hid real neighbours.
    report_duplicate_width_fraction: float = Field(
        1.0, ge=0.0, le=10.0,
        description="confirmed objects of a class group closer than this fraction of the wider class footprint's "
                    "width are reported once (the one with more detections); 0: off")
    report_coast_s: float = Field(
        0.1, ge=0.0, le=60.0, description="an object not seen for longer is not reported (it stays in the map "
                                          "until ttl_s, to be re-associated)")
    matching: MatchingConfig = MatchingConfig()
    # Re-identification (livemap.map.LiveMap, docs/design.md "Matching"): an object that expired unseen (hidden
    # longer than ttl_s) is kept this long by its features; a new detection of its class group that looks like
    # it (within the distance below) and lies where it can have walked to gets its identity back.
    reid_window_s: float = Field(5.0, ge=0.0, le=600.0, description="how long an expired object can be "
                                                                     "re-identified by its features; 0: off")
    reid_speed_mps: float = Field(3.0, ge=0.0, le=60.0, description="how fast an unseen object is taken to "
                                                                     "move at most (plus 2 m)")
    reid_max_latent_sq: float = Field(12.0, gt=0.0, le=1e6, description="VAE: the largest squared latent "
                                                                         "distance that re-identifies")
    reid_max_orb: float = Field(0.2, gt=0.0, le=1.0, description="ORB: the largest ORB distance that re-identifies")
    # Bounds (docs/design.md, "Hardening"): past them the oldest unconfirmed objects are shed first.
    max_objects: int = Field(200_000, ge=1, le=10_000_000, description="objects in the whole map")
    max_objects_per_cell: int = Field(20_000, ge=1, le=10_000_000,
                                      description="objects in one cell_m x cell_m square of the map")
    cell_m: float = Field(100.0, gt=0.0, le=100_000.0, description="the side of the squares max_objects_per_cell counts")
    # A velocity estimate is clamped to what its class can do (people do not run at 60 m/s).
    max_speed_mps: dict[str, float] = Field(
        default_factory=lambda: {"person": 12.0, "bicycle": 25.0, "traffic light": 0.5, "fire hydrant": 0.5,
                                 "stop sign": 0.5},
        description="per class; the classes not listed: 60 m/s")
    # Trust (docs/design.md, "Hardening"): a vehicle's views weigh confidence x trust in the combination; trust
    # follows how often the majority of the vehicles that see the same object side with its views
    # (``livemap.trust``).
    trust_agree_m: float = Field(2.0, gt=0.0, le=100.0, description="two views this close (x class scale) to "
                                                                     "each other agree")
    trust_rate: float = Field(0.05, ge=0.0, le=1.0, description="how fast trust follows (an exponential average)")
    trust_min: float = Field(0.05, ge=0.0, le=1.0, description="the least weight a vehicle's views keep")
    # Consensus and localisation offsets (livemap.map.LiveMap, docs/design.md "Matching"): two or more other
    # vehicles whose views of an object agree say where it is; a view far from them is not combined, and a
    # vehicle whose views lie off such consensuses by more than the gate is mislocalised: the edge learns the
    # shift and moves that vehicle's detections by it before matching.
    consensus_m: float = Field(1.0, gt=0.0, le=100.0, description="other vehicles' views this close (x class "
                                                                  "scale) to each other are a consensus; a view "
                                                                  "further from their mean is not combined")
    offset_rate: float = Field(0.1, ge=0.0, le=1.0, description="how fast a vehicle's learnt offset follows "
                                                                "the consensus once two frames have set it "
                                                                "(an exponential average); 0: off")
    offset_max_m: float = Field(10.0, ge=0.0, le=1000.0, description="the largest offset a vehicle is given")

    @field_validator("max_speed_mps")
    @classmethod
    def _speed_classes(cls, speeds: dict[str, float]) -> dict[str, float]:
        for name, speed in speeds.items():
            if name not in CLASS_NAMES:
                raise ValueError(f"unknown class {name!r}")
            if not 0.0 <= speed <= 60.0:  # 60: livemap.map.MAX_SPEED_MPS, what the spatial index assumes at most
                raise ValueError(f"{name}: must be in [0, 60] m/s, got {speed}")
        return speeds

    def class_max_speed_mps(self) -> np.ndarray:
        return np.array([self.max_speed_mps.get(c, 60.0) for c in CLASS_NAMES])

    @model_validator(mode="after")
    def _coast_within_ttl(self):
        if self.report_coast_s > self.ttl_s:
            raise ValueError(f"report_coast_s ({self.report_coast_s}) must not exceed ttl_s ({self.ttl_s}): "
                             "an expired object cannot be reported")
        return self


# ------------------------------------------------------------------------------------------- runtime


class DetectionConfig(StrictModel):
    """What an ONNX detector keeps of its raw output."""

    # 0.45: the shipped detector's best trade-off of detected ratio against MOTA on tuning traces
    # (intersection seeds 114, 115; models/CHANGELOG.md); lower finds a little more and adds false positives.
    conf_threshold: float = Field(0.45, ge=0.0, le=1.0, description="objectness x class score to keep a box")
    iou_threshold: float = Field(0.45, ge=0.0, le=1.0, description="NMS overlap")
    nms_class_groups: list[list[str]] = Field(
        default_factory=_confusable_groups,
        description="classes NMS suppresses across (one box per object); other classes are suppressed apart")
    # A detector sometimes gives one object two boxes (a person and their upper body) that image NMS keeps;
    # lifted to the world they land a few decimetres apart, closer than two such objects can stand.
    duplicate_width_fraction: float = Field(
        1.0, ge=0.0, le=10.0,
        description="one frame's detections of a class group whose world centres are closer than this "
                    "fraction of the wider class footprint's width are one object (the most confident kept); 0: off")

    @model_validator(mode="after")
    def _known_groups(self) -> "DetectionConfig":
        _check_class_groups("nms_class_groups", self.nms_class_groups)
        return self


# The models shipped with the package: models/ beside livemap/ in a checkout and in site-packages alike
# (pyproject.toml's package data), so ``shipped:detector.onnx`` names the same file either way.
SHIPPED_MODELS_DIR = Path(__file__).resolve().parent.parent / "models"
SHIPPED_PREFIX = "shipped:"


def resolve_model_path(value):
    """``shipped:NAME`` -> the shipped model's absolute path (other values unchanged)."""
    if isinstance(value, (str, Path)) and str(value).startswith(SHIPPED_PREFIX):
        name = str(value)[len(SHIPPED_PREFIX):]
        if not name or Path(name).is_absolute() or ".." in Path(name).parts:
            raise ValueError(f"{SHIPPED_PREFIX}NAME names a file of the shipped models/ folder, got {value!r}")
        return str(SHIPPED_MODELS_DIR / name)
    return value


ExecutionProvider = Literal["tensorrt", "cuda", "cpu"]


class ExecutionConfig(StrictModel):
    """Where the ONNX models run: onnxruntime's execution providers in order of preference (those this
    onnxruntime build lacks are skipped, with one log line at start; the CPU is always the last resort).
    A GPU provider also makes ``systemd/install.sh`` let the unit reach the GPU's device nodes."""

    providers: list[ExecutionProvider] = Field(["tensorrt", "cuda", "cpu"], min_length=1)
    device_id: int = Field(0, ge=0, le=63, description="the CUDA device (TensorRT and CUDA)")
    tensorrt_fp16: bool = Field(True, description="let TensorRT build FP16 kernels (Jetson, recent GPUs)")
    tensorrt_engine_cache: Path | None = Field(
        None, description="folder TensorRT keeps its built engines (and timing cache) in; without it every start "
                          "rebuilds them (minutes on a Jetson)")

    @field_validator("providers")
    @classmethod
    def _no_repeats(cls, providers: list[str]) -> list[str]:
        if len(set(providers)) != len(providers):
            raise ValueError(f"each provider at most once, got {providers}")
        return providers

    @property
    def wants_gpu(self) -> bool:
        return any(p != "cpu" for p in self.providers)


class DataPlaneConfig(StrictModel):
    """The stages' models; a vehicle and its edge must agree on ``features``."""

    detector: str = Field("oracle", description="'oracle' (ground truth; trace sources only), a .onnx path, or "
                                                "shipped:detector.onnx (the package's own)")
    detection: DetectionConfig = DetectionConfig()
    features: Literal["vae", "orb", "none"] = "none"
    vae: Path | None = Field(None, description="VAE encoder .onnx (features: vae), or shipped:vae_encoder.onnx")
    execution: ExecutionConfig = ExecutionConfig()
    oracle_trace: Path | None = Field(None, description="the trace an edge's oracle reads ground truth from (y=0)")
    centre_from_class: bool = True
    onnx_threads: int = Field(0, ge=0, le=256, description="onnxruntime threads per model; 0: its default (all "
                                                            "cores); 1 when processes share a machine's cores")

    @field_validator("detector", "vae", mode="before")
    @classmethod
    def _shipped(cls, value):
        return resolve_model_path(value)


# ------------------------------------------------------------------------------------------- control plane
# A policy (edge) or chooser (vehicle) is one configuration type here, a member of its union, and one class in
# livemap.control (docs/design.md, "Where to add what").


class StaticPolicyConfig(StrictModel):
    """Every vehicle gets the same decision."""

    type: Literal["static"] = "static"
    x: int = Field(1, ge=0, le=1, description="scheduled (1: offloads at y) or not (0: every stage on the vehicle)")
    y: int = Field(3, ge=0, le=4, description="partition point")


class EdgeOffloadingPolicyConfig(StrictModel):
    """EO (the paper's baseline): every vehicle scheduled, every frame offloaded raw (y = 0)."""

    type: Literal["eo"] = "eo"


class LocalProcessingPolicyConfig(StrictModel):
    """LP (the paper's baseline): every vehicle scheduled, every stage it can on the vehicle (y = 4)."""

    type: Literal["lp"] = "lp"


class RandomOffloadingPolicyConfig(StrictModel):
    """RO (the paper's baseline): every vehicle scheduled, a random y at every decision."""

    type: Literal["ro"] = "ro"
    seed: int | None = Field(None, ge=0, le=2**31 - 1, description="None: unseeded (the simulator gives its seed)")
    choices: list[int] = Field([0, 1, 2, 3, 4], min_length=1, description="the partition points drawn from")

    @field_validator("choices")
    @classmethod
    def _partition_points(cls, choices: list[int]) -> list[int]:
        if any(not 0 <= y <= 4 for y in choices):
            raise ValueError("every choice must be a partition point 0..4")
        return choices


class _LearnedPolicyConfig(StrictModel):
    """What the learned inner layer needs: the policy file and the system's part of its state
    (``livemap.control.state.SystemState``) that the reports do not carry."""

    policy: Path = Field(default_factory=lambda: Path(resolve_model_path("shipped:policy.onnx")),
                         description="the learned policy (livemap train-policy), or shipped:policy.onnx (the "
                         "package's own, the default)")
    edge_servers: int = Field(5, ge=1, le=1024, description="the edge's parallel servers (state)")

    @field_validator("policy", mode="before")
    @classmethod
    def _shipped_policy(cls, value):
        return resolve_model_path(value)
    edge_speed: float = Field(1.0, gt=0.0, le=1000.0, description="the edge's speed relative to the profile's (state)")
    uplink_bandwidth_mhz: float = Field(0.1, gt=0.0, le=400.0, description="the base station's total uplink (state)")
    downlink_bandwidth_mhz: float = Field(0.1, gt=0.0, le=400.0, description="its total downlink (state)")


class HeadPolicyConfig(_LearnedPolicyConfig):
    """HEAD: the coverage-constrained schedule every interval_s, the learned y for each scheduled vehicle."""

    type: Literal["head"] = "head"
    interval_s: float = Field(2.0, gt=0.0, le=3600.0, description="the scheduling period (the outer layer)")
    beta: float = Field(0.8, ge=0.0, le=1.0, description="scheduled union >= beta x the union of all circles")
    stop_at_first_keep: bool = Field(False, description="stop pruning at the first vehicle kept (Algorithm 1)")


class LitePolicyConfig(_LearnedPolicyConfig):
    """LiveMap-Lite: every vehicle scheduled, the learned y."""

    type: Literal["lite"] = "lite"


class HeadStrictPolicyConfig(HeadPolicyConfig):
    """HEAD keeping the coverage constraint through its period: a vehicle is unscheduled only if the union stays
    at or above beta now and at the fleet's predicted positions (``livemap.control.strict``)."""

    type: Literal["head-strict"] = "head-strict"
    horizon_s: float | None = Field(None, gt=0.0, le=3600.0, description="how far ahead the constraint is kept "
                                    "(default interval_s, or the time between decisions if that is longer)")
    horizon_step_s: float = Field(0.5, gt=0.0, le=3600.0, description="predicted positions this often ahead")
    margin: float = Field(0.02, ge=0.0, le=1.0, description="at predicted positions the union must reach "
                                                            "beta + margin (the prediction's error)")


class RmPolicyConfig(_LearnedPolicyConfig):
    """RM (the paper's baseline): every vehicle scheduled, the y of the lowest latency a polynomial regression
    predicts from the state (``livemap.control.rm``)."""

    type: Literal["rm"] = "rm"
    policy: Path = Field(Path("models/rm.json"), description="the fitted regression (livemap sim fit-rm)")


class DHeadConfig(_LearnedPolicyConfig):
    """D-HEAD (Algorithm 1) on a vehicle: its own schedule from the edge's fleet records, the learned y."""

    beta: float = Field(0.8, ge=0.0, le=1.0, description="scheduled union >= beta x the union of all circles")
    stop_at_first_keep: bool = Field(False, description="stop pruning at the first vehicle kept (Algorithm 1)")


class DHeadPolicyConfig(DHeadConfig):
    """Every vehicle's D-HEAD chooser run by one process (the simulator: each vehicle receives the fleet's
    records at every decision)."""

    type: Literal["dhead"] = "dhead"


PolicyConfig = Annotated[Union[StaticPolicyConfig, EdgeOffloadingPolicyConfig, LocalProcessingPolicyConfig,
                               RandomOffloadingPolicyConfig, HeadPolicyConfig, HeadStrictPolicyConfig, LitePolicyConfig,
                               DHeadPolicyConfig, RmPolicyConfig],
                         Field(discriminator="type")]


class EdgeControlConfig(StrictModel):
    """The edge's control plane: the policy, and how often it decides for the fleet."""

    policy: PolicyConfig = StaticPolicyConfig()
    interval_s: float = Field(2.0, gt=0.0, le=3600.0, description="the fleet's decisions are remade this often "
                                                                   "(HEAD's outer layer); a new vehicle at once")


class EdgeChooserConfig(StrictModel):
    """The vehicle acts on the edge's decisions."""

    type: Literal["edge"] = "edge"


class DHeadChooserConfig(DHeadConfig):
    """The vehicle decides for itself with D-HEAD (``livemap.control.dhead``)."""

    type: Literal["dhead"] = "dhead"


ChooserConfig = Annotated[Union[EdgeChooserConfig, DHeadChooserConfig], Field(discriminator="type")]


class VehicleControlConfig(StrictModel):
    """What the vehicle reports to the control plane, how often, and who decides."""

    interval_s: float = Field(2.0, gt=0.0, le=3600.0, description="a control request (the vehicle's report) "
                                                                   "this often, while no fixed partition is set")
    coverage_radius_m: float = Field(50.0, gt=0.0, le=10_000.0, description="the circle the camera covers "
                                                                             "(the paper's 50 m perception range)")
    chooser: ChooserConfig = EdgeChooserConfig()
    gpu_model: str | None = Field(None, max_length=128, description="reported hardware: the GPU (not probed)")
    gpu_max_mhz: float | None = Field(None, gt=0.0, le=1e5)
    wireless_interface: str | None = Field(None, max_length=32, pattern=r"^[A-Za-z0-9_.-]+$",
                                           description="read RSSI from /proc/net/wireless for this interface")


class VehicleEndpoints(StrictModel):
    upload: str = Field("tcp://127.0.0.1:5555", description="edge ROUTER: uploads, control, heartbeats")
    deltas: str = Field("tcp://127.0.0.1:5556", description="edge PUB: map deltas")
    snapshots: str = Field("tcp://127.0.0.1:5557", description="edge ROUTER: snapshots")
    metrics_http: str = Field("", description="host:port of this vehicle's Prometheus GET /metrics ('' off)")


class EdgeEndpoints(StrictModel):
    upload: str = "tcp://*:5555"
    deltas: str = "tcp://*:5556"
    snapshots: str = "tcp://*:5557"
    stats_http: str = Field("127.0.0.1:8088", description="host:port of the management endpoint: the live map "
                            "page /, /ws, /stats, /metrics, /map.geojson ('' to disable)")


class TraceSourceConfig(StrictModel):
    """One vehicle of a trace folder (``docs/trace-format.md``), replayed."""

    type: Literal["trace"]
    path: Path = Field(..., description="the trace folder")
    vehicle: str | None = Field(None, min_length=1, description="which vehicle of the trace (default: vehicle_id)")


class RecordingSourceConfig(StrictModel):
    """A RealSense recording (``.db3``, or an older SDK's ``.bag``) with a camera-to-world pose sidecar."""

    type: Literal["recording"]
    path: Path = Field(..., description="the .db3/.bag recording")
    poses: Path | None = Field(None, description="the JSON-lines pose sidecar (default: beside it, "
                                                 "drive.db3 -> drive.poses.jsonl)")


class RealSenseSourceConfig(StrictModel):
    """A connected RealSense camera (it paces itself); where it is in the world comes from the vehicle's ``pose:``."""

    type: Literal["realsense"]
    serial: str | None = Field(None, min_length=1, description="the camera's serial number (default: the only one)")

    @field_validator("serial", mode="before")
    @classmethod
    def _serial_as_text(cls, value):  # YAML reads an unquoted serial number as an integer
        return str(value) if isinstance(value, int) and not isinstance(value, bool) else value


# Where a vehicle's frames come from, chosen by ``type``; each type has its class in livemap.sources' registry.
SourceConfig = Annotated[Union[TraceSourceConfig, RecordingSourceConfig, RealSenseSourceConfig],
                         Field(discriminator="type")]
RECORDING_SUFFIXES = (".db3", ".bag")


def source_shorthand(value):
    """``source: PATH`` (e.g. ``--set source=DIR``) is ``{type: recording, path: PATH}`` for a ``.db3``/``.bag``
    file, else ``{type: trace, path: PATH}``."""
    if isinstance(value, (str, Path)) and str(value).strip():
        kind = "recording" if Path(str(value)).suffix.lower() in RECORDING_SUFFIXES else "trace"
        return {"type": kind, "path": str(value)}
    return value


# ------------------------------------------------------------------------------------------- poses
# Where the camera is in the world (livemap.pose): one type here, a member of PoseConfig, one class in
# livemap.pose's POSE_SOURCES.


class Wgs84Point(StrictModel):
    """A point on the WGS84 ellipsoid."""

    latitude_deg: float = Field(..., ge=-90.0, le=90.0)
    longitude_deg: float = Field(..., ge=-180.0, le=180.0)
    height_m: float = Field(0.0, ge=-1000.0, le=10_000.0, description="ellipsoidal height (not above sea level)")


class MountConfig(StrictModel):
    """Where the camera sits on the vehicle. The vehicle frame: x forward, y left, z up, its origin the point
    the pose is of (the GNSS antenna; a fixed camera's post)."""

    lever_arm_m: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="the camera's optical centre in the vehicle frame (forward, left, up)")
    yaw_deg: float = Field(0.0, ge=-180.0, le=180.0, description="the camera turned left of the vehicle's forward")
    pitch_deg: float = Field(0.0, ge=-90.0, le=90.0, description="the camera tilted up (negative: down)")
    roll_deg: float = Field(0.0, ge=-180.0, le=180.0, description="the camera turned clockwise about its view")


class _GnssPoseConfig(StrictModel):
    """What a GNSS receiver's fixes need to become camera poses."""

    mount: MountConfig = MountConfig()
    antenna_height_m: float | None = Field(
        1.5, ge=-100.0, le=1000.0, description="the antenna's height above the origin's plane (the road); null: "
                                               "the receiver's altitude (GGA; metres of vertical noise)")
    heading: Literal["auto", "hdt", "course"] = Field(
        "auto", description="auto: the receiver's true heading (HDT, a dual-antenna receiver) when it sends one, "
                            "else the course over ground (RMC/VTG)")
    min_course_speed_mps: float = Field(
        1.0, ge=0.0, le=50.0, description="slower than this the course over ground is noise: the last heading holds")
    max_age_s: float = Field(
        0.3, gt=0.0, le=10.0, description="a frame later than the newest fix by more than this is not sent "
                                          "(pose_stale): the receiver is late or unplugged")
    max_gap_s: float = Field(1.0, gt=0.0, le=60.0, description="no pose is interpolated between fixes further apart")
    reconnect_s: float = Field(1.0, gt=0.0, le=60.0, description="a lost receiver is looked for again this often")


class NmeaPoseConfig(_GnssPoseConfig):
    """A GNSS receiver speaking NMEA 0183 (RMC, GGA, VTG, HDT) on a serial port or USB serial device."""

    type: Literal["nmea"]
    port: Path = Field(..., description="the serial device, e.g. /dev/ttyACM0 or a udev symlink /dev/gnss0")
    baud: int = Field(9600, ge=300, le=4_000_000)


class GpsdPoseConfig(_GnssPoseConfig):
    """A GNSS receiver shared through gpsd (its TPV reports; ATT's heading where the receiver gives one)."""

    type: Literal["gpsd"]
    host: str = Field("127.0.0.1", min_length=1, max_length=255)
    port: int = Field(2947, ge=1, le=65535)


class StaticPoseConfig(StrictModel):
    """A fixed camera (a roadside unit): one pose, either a WGS84 position or local east-north-up metres."""

    type: Literal["static"]
    position: Wgs84Point | None = Field(None, description="where the mount's origin is (needs origin)")
    enu_m: tuple[float, float, float] | None = Field(None, description="or: east, north, up from the origin")
    heading_deg: float = Field(0.0, ge=0.0, lt=360.0, description="where the mount faces: degrees clockwise from "
                                                                   "north, like a compass")
    mount: MountConfig = MountConfig()

    @model_validator(mode="after")
    def _one_position(self) -> "StaticPoseConfig":
        if (self.position is None) == (self.enu_m is None):
            raise ValueError("a static pose needs exactly one of position (WGS84) and enu_m")
        return self


class SidecarPoseConfig(StrictModel):
    """A recording's camera-to-world poses: the JSON-lines sidecar (``livemap.pose.PoseTable``)."""

    type: Literal["sidecar"]
    path: Path
    tolerance_s: float = Field(0.05, gt=0.0, le=10.0, description="the nearest pose within this is the frame's")


PoseConfig = Annotated[Union[NmeaPoseConfig, GpsdPoseConfig, StaticPoseConfig, SidecarPoseConfig],
                       Field(discriminator="type")]


class VehicleSecurityConfig(StrictModel):
    """CURVE to the edge (``livemap.security``): this vehicle's key pair and the edge's public key. The vehicle's
    id on the edge is the name its public key is enrolled under there."""

    curve: bool = Field(False, description="authenticate and encrypt every connection to the edge")
    secret_key: Path | None = Field(None, description="this vehicle's key pair: ID.key_secret (livemap keys new)")
    server_public_key: Path | None = Field(None, description="the edge's public key: EDGE.key")

    @model_validator(mode="after")
    def _keys_named(self) -> "VehicleSecurityConfig":
        missing = [k for k in ("secret_key", "server_public_key") if self.curve and getattr(self, k) is None]
        if missing:
            raise ValueError(f"curve: true needs {' and '.join(missing)}")
        return self


class EdgeSecurityConfig(StrictModel):
    """CURVE on every socket the edge binds, a ZAP handler admitting the enrolled keys (``livemap.security``)."""

    curve: bool = Field(False, description="authenticate and encrypt uploads, deltas and snapshots")
    server_secret_key: Path | None = Field(None, description="the edge's key pair: EDGE.key_secret")
    authorized_keys_dir: Path | None = Field(
        None, description="enrolled clients' public keys, one ID.key per vehicle or reader (its id: the file "
                          "name); removing a file revokes it, picked up without a restart")
    reload_s: float = Field(1.0, gt=0.0, le=3600.0, description="the folder is looked at this often for changes")

    @model_validator(mode="after")
    def _keys_named(self) -> "EdgeSecurityConfig":
        missing = [k for k in ("server_secret_key", "authorized_keys_dir") if self.curve and getattr(self, k) is None]
        if missing:
            raise ValueError(f"curve: true needs {' and '.join(missing)}")
        return self


class VehicleConfig(StrictModel):
    """``livemap-vehicle``: one connected vehicle."""

    vehicle_id: str = Field(..., pattern=VEHICLE_ID_PATTERN, description="letters, digits, _.:- (at most 64)")
    source: SourceConfig = Field(..., description="{type: trace, path: DIR, vehicle: ID}, "
                                 "{type: recording, path: FILE, poses: FILE} or {type: realsense, serial: S}; "
                                 "a bare path is a trace folder or (.db3, .bag) a recording")
    origin: Wgs84Point | None = Field(None, description="the map's east-north-up origin: the same point as every "
                                                        "other vehicle's and the edge's web.origin_wgs84 (GNSS and "
                                                        "WGS84 poses need it)")
    pose: PoseConfig | None = Field(None, description="where the camera is: {type: nmea|gpsd|static|sidecar, ...}: "
                                                      "it places a live camera's and a recording's frames (a trace "
                                                      "keeps its ground truth); null: a recording's own sidecar")
    replay: Literal["realtime", "fast"] = "realtime"
    replay_start_unix_s: float | None = Field(None, description="realtime replay: wall-clock time of trace t=0")
    partition: int | None = Field(None, ge=0, le=4, description="fixed y; None: ask the edge")
    max_in_flight: int = Field(4, ge=1, le=256)
    heartbeat_s: float = Field(1.0, gt=0.0, le=60.0)
    edge_timeout_s: float = Field(3.0, gt=0.0, le=300.0, description="silence after which the edge is down")
    max_frames: int | None = Field(None, ge=1)
    records: Path | None = Field(None, description="JSON lines, one record per frame")
    endpoints: VehicleEndpoints = VehicleEndpoints()
    data_plane: DataPlaneConfig = DataPlaneConfig()
    map: MapConfig = MapConfig()
    control: VehicleControlConfig = VehicleControlConfig()
    security: VehicleSecurityConfig = VehicleSecurityConfig()

    @field_validator("source", mode="before")
    @classmethod
    def _source_shorthand(cls, value):
        return source_shorthand(value)

    @property
    def placing_pose(self) -> PoseConfig | None:
        """The pose source that places the frames: ``pose`` for a camera or a recording; None for a trace,
        whose frames keep their ground-truth poses (a synthetic drive has no receiver), so the shipped
        configuration's camera and receiver can be swapped for a trace with ``--set source=DIR`` alone."""
        return None if self.source.type == "trace" else self.pose

    @model_validator(mode="after")
    def _pose_is_placed(self) -> "VehicleConfig":
        if self.source.type == "realsense" and self.pose is None:
            raise ValueError("pose: a live camera needs a pose source ({type: nmea, port: ...}, {type: gpsd}, or "
                             "{type: static, ...} for a fixed camera): without one every object is placed around "
                             "the origin")
        needs_origin = isinstance(self.pose, (NmeaPoseConfig, GpsdPoseConfig)) or \
            (isinstance(self.pose, StaticPoseConfig) and self.pose.position is not None)
        if needs_origin and self.origin is None:
            raise ValueError(f"origin: pose type {self.pose.type!r} gives WGS84 positions; the map's east-north-up "
                             "frame needs its origin {latitude_deg: ..., longitude_deg: ..., height_m: ...} (the "
                             "edge's)")
        return self


class MapAreaConfig(StrictModel):
    """The box every object's world position must lie in (metres)."""

    x_min_m: float = Field(-100_000.0, ge=-1e7, le=1e7)
    x_max_m: float = Field(100_000.0, ge=-1e7, le=1e7)
    y_min_m: float = Field(-100_000.0, ge=-1e7, le=1e7)
    y_max_m: float = Field(100_000.0, ge=-1e7, le=1e7)
    z_min_m: float = Field(-1_000.0, ge=-1e5, le=1e5)
    z_max_m: float = Field(1_000.0, ge=-1e5, le=1e5)

    @model_validator(mode="after")
    def _ordered(self) -> "MapAreaConfig":
        for axis in "xyz":
            lo, hi = getattr(self, f"{axis}_min_m"), getattr(self, f"{axis}_max_m")
            if lo >= hi:
                raise ValueError(f"{axis}_min_m ({lo}) must be below {axis}_max_m ({hi})")
        return self


class PlausibilityConfig(StrictModel):
    """What a frame's objects must satisfy before they reach the map (``edge_server.plausibility``)."""

    area: MapAreaConfig = MapAreaConfig()
    max_range_m: float = Field(80.0, gt=0.0, le=10_000.0,
                               description="an object farther than this from the pose the frame was taken at is "
                                           "rejected (the camera's range, with a margin)")
    future_window_s: float = Field(10.0, gt=0.0, le=3600.0,
                                   description="a frame stamped later than the map's time plus this (plus the time "
                                               "the edge's clock ran since the map's time last moved) is rejected")
    clock_tolerance_s: float = Field(1.0, gt=0.0, le=3600.0,
                                     description="a frame stamped later than the edge's wall clock at its receipt "
                                                 "plus this is rejected (frame_time_future): vehicles and edge keep "
                                                 "their clocks in step (NTP)")


class EdgeLimitsConfig(StrictModel):
    """What one vehicle (or one requester) may make the edge hold or do (docs/design.md, "Hardening")."""

    max_decompressed_bytes: int = Field(48 * 1024 * 1024, ge=1024, le=48 * 1024 * 1024,
                                        description="what one upload may decompress to (arrays, in all)")
    max_queue_bytes: int = Field(256 * 1024 * 1024, ge=1024, le=1 << 34,
                                 description="uploads waiting in the FIFO, in wire (compressed) bytes")
    vehicle_queue_share: float = Field(0.25, gt=0.0, le=1.0,
                                       description="the share of queue_size and max_queue_bytes one vehicle may hold")
    vehicle_max_fps: float = Field(60.0, gt=0.0, le=10_000.0, description="uploads per second per vehicle (average)")
    vehicle_burst_frames: int = Field(60, ge=1, le=100_000, description="uploads one vehicle may send at once")
    worker_timeout_s: float | None = Field(None, gt=0.0, le=600.0,
                                           description="a frame at a worker longer than this is dropped "
                                                       "(worker_timeout; the others' frames go on meanwhile); "
                                                       "None: deadline_s")
    snapshot_chunk_objects: int = Field(2_000, ge=1, le=100_000, description="objects per snapshot message")
    snapshot_min_interval_s: float = Field(0.25, ge=0.0, le=3600.0,
                                           description="one snapshot per requester this often; more are refused")
    stats_forget_s: float = Field(300.0, gt=0.0, le=1e7,
                                  description="a vehicle silent this long leaves /stats (and its rate state)")


class WebConfig(StrictModel):
    """The edge's management endpoint (``endpoints.stats_http``; edge_server.web)."""

    max_connections: int = Field(64, ge=1, le=10_000, description="open HTTP/WebSocket requests; more get 503")
    idle_timeout_s: float = Field(15.0, gt=0.0, le=3600.0, description="idle keep-alive connections closed after")
    origin_wgs84: tuple[float, float, float] | None = Field(
        None, description="[latitude, longitude, altitude_m] of the map's local (east, north, up) origin: "
        "/map.geojson in longitude/latitude; None: local metres")
    tiles_url: str | None = Field(None, max_length=512, description="an optional map tile URL template the page "
                                  "may show under the map (with origin_wgs84); nothing is fetched by the edge")

    @field_validator("origin_wgs84")
    @classmethod
    def _origin_in_range(cls, value):
        if value is not None and not (-90 <= value[0] <= 90 and -180 <= value[1] <= 180 and -1e4 <= value[2] <= 1e5):
            raise ValueError("latitude must be -90..90, longitude -180..180, altitude -1e4..1e5 m")
        return value


class EdgeConfig(StrictModel):
    """``livemap-edge``: the edge server."""

    endpoints: EdgeEndpoints = EdgeEndpoints()
    workers: int = Field(2, ge=1, le=64, description="parallel server queues for the stages vehicles did not run")
    queue_size: int = Field(512, ge=1, le=100_000)
    deadline_s: float = Field(1.0, gt=0.0, le=60.0, description="frames waiting longer are dropped")
    max_message_bytes: int = Field(MAX_MESSAGE_BYTES, ge=1024, le=1 << 30)
    vehicle_timeout_s: float = Field(10.0, gt=0.0)
    control: EdgeControlConfig = EdgeControlConfig()
    data_plane: DataPlaneConfig = DataPlaneConfig()
    map: MapConfig = MapConfig()
    plausibility: PlausibilityConfig = PlausibilityConfig()
    limits: EdgeLimitsConfig = EdgeLimitsConfig()
    web: WebConfig = WebConfig()
    security: EdgeSecurityConfig = EdgeSecurityConfig()
