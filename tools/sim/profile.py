"""Task profiles: what one offloading costs at each partition point, measured by running the real data plane
(``livemap profile``) and read by the simulator (the paper's "sampled from real-world measurements").

A profile holds, for every ``y``, one row per measured frame: the vehicle's compute time per stage, the bytes it
uploads (the LZ4-compressed ``wire.Upload`` exactly as the daemons ship it), the edge's compute time per stage
(and combination), and the bytes of the delta it publishes. The rows stay aligned, so a sampled task is one real
frame: its times and sizes are as correlated as a real frame's are (a frame with many objects is slow to detect
and big to ship). ``scaled`` derives a slower or faster vehicle or edge for heterogeneous fleets.

A profile measured through the testbed (``livemap profile --testbed``: the running daemons in network namespaces)
states the link it crossed (``link``) and keeps, per frame, what the vehicles measured end to end
(``measured_ms``: ``latency``, frame start to its delta; ``result``, upload sent to its result; ``queue``, the
edge's time not computing), which the simulator does not sample but a reader can compare its output with.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
import yaml
from pydantic import Field, model_validator

from livemap.config import ConfigError, StrictModel, validate_config
from livemap.partition import PARTITIONS

PROFILE_FORMAT = "livemap-profile/1"
EDGE_COMBINE = "combine"  # the map owner's matching (or y = 4's verification) and combination


class HardwareInfo(StrictModel):
    cpu_model: str | None = None
    cpu_cores: int | None = Field(None, ge=1)
    cpu_max_mhz: float | None = Field(None, gt=0.0)
    gpu_model: str | None = None
    onnx_providers: list[str] = Field(default_factory=list)


class LinkInfo(StrictModel):
    """The link a profile was measured over: the testbed's vehicles' links as tc held them."""

    testbed: str = Field(..., description="the livemap-emu testbed's prefix")
    vehicles: int = Field(..., ge=1)
    up_mbit: float | None = Field(..., gt=0.0, description="vehicle -> edge; None: not shaped (the veth's speed)")
    down_mbit: float | None = Field(..., gt=0.0, description="edge -> vehicle; None: not shaped")
    delay_ms: float = Field(0.0, ge=0.0, description="netem's, each direction (0: none, or no netem here)")
    loss_pct: float = Field(0.0, ge=0.0, le=100.0)


class PartitionSamples(StrictModel):
    """One row per frame: ``onboard_ms[stage][k]``, ``uplink_bytes[k]``, ``edge_ms[stage][k]``, ``downlink_bytes[k]``
    (and, measured through the testbed, ``measured_ms[series][k]``)."""

    onboard_ms: dict[str, list[float]]
    uplink_bytes: list[int]
    edge_ms: dict[str, list[float]]
    downlink_bytes: list[int]
    measured_ms: dict[Literal["latency", "result", "queue"], list[float]] | None = None

    @model_validator(mode="after")
    def _aligned(self) -> "PartitionSamples":
        n = len(self.uplink_bytes)
        series = [*self.onboard_ms.values(), *self.edge_ms.values(), self.downlink_bytes,
                  *(self.measured_ms or {}).values()]
        if n == 0 or any(len(s) != n for s in series):
            raise ValueError(f"every series must have one value per frame ({n})")
        if any(not np.all(np.isfinite(s)) or min(s) < 0 for s in series + [self.uplink_bytes]):
            raise ValueError("times and sizes must be finite and non-negative")
        if EDGE_COMBINE not in self.edge_ms:
            raise ValueError(f"edge_ms must include {EDGE_COMBINE!r}")
        return self

    @property
    def frames(self) -> int:
        return len(self.uplink_bytes)

    def totals(self) -> dict[str, np.ndarray]:
        """Per frame: onboard_ms, uplink_bytes, edge_ms, downlink_bytes (the stages summed)."""
        return {"onboard_ms": np.sum([v for v in self.onboard_ms.values()], axis=0) if self.onboard_ms
                else np.zeros(self.frames),
                "uplink_bytes": np.asarray(self.uplink_bytes, np.float64),
                "edge_ms": np.sum([v for v in self.edge_ms.values()], axis=0),
                "downlink_bytes": np.asarray(self.downlink_bytes, np.float64)}


class Profile(StrictModel):
    format: Literal["livemap-profile/1"] = PROFILE_FORMAT
    command: str = Field(..., description="the command that measured it")
    measured_utc: str
    trace: str
    detector: str
    features: str
    vehicle_hardware: HardwareInfo
    edge_hardware: HardwareInfo
    vehicle_scale: float = Field(1.0, gt=0.0, le=100.0, description="onboard times x this (1: as measured)")
    edge_scale: float = Field(1.0, gt=0.0, le=100.0, description="edge times x this (1: as measured)")
    link: LinkInfo | None = Field(None, description="measured through the testbed: the link it crossed")
    partitions: dict[int, PartitionSamples]

    @model_validator(mode="after")
    def _every_partition(self) -> "Profile":
        if sorted(self.partitions) != list(PARTITIONS):
            raise ValueError(f"partitions must be exactly {list(PARTITIONS)}, got {sorted(self.partitions)}")
        return self

    def scaled(self, vehicle_scale: float = 1.0, edge_scale: float = 1.0) -> "Profile":
        """This profile for a vehicle (or edge) ``scale`` times slower (> 1) or faster (< 1): compute times are
        multiplied, sizes kept."""
        return self.model_copy(update={"vehicle_scale": self.vehicle_scale * vehicle_scale,
                                       "edge_scale": self.edge_scale * edge_scale})

    def task_table(self, y: int) -> np.ndarray:
        """(frames, 4) float64: onboard_ms, uplink_bytes, edge_ms, downlink_bytes per measured frame, scaled."""
        t = self.partitions[y].totals()
        return np.stack([t["onboard_ms"] * self.vehicle_scale, t["uplink_bytes"], t["edge_ms"] * self.edge_scale,
                         t["downlink_bytes"]], axis=1)

    def summary(self) -> dict[int, dict[str, float]]:
        """Means per y (what a reader of the profile wants first)."""
        out = {}
        for y in PARTITIONS:
            table = self.task_table(y)
            out[y] = {k: round(float(v), 3) for k, v in zip(("onboard_ms", "uplink_bytes", "edge_ms",
                                                              "downlink_bytes"), table.mean(axis=0))}
        return out


def load_profile(path: Path | str) -> Profile:
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the profile ({exc.strerror})") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not YAML ({exc})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a profile is a mapping")
    return validate_config(Profile, data, str(path))


def save_profile(profile: Profile, path: Path | str) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp-profile")
    # Each series on one line (flow style for the leaves): a profile is read by people too.
    text = yaml.safe_dump(profile.model_dump(mode="json"), sort_keys=False, width=160, default_flow_style=None)
    tmp.write_text(f"# {profile.command}\n" + text, encoding="utf-8")
    tmp.replace(path)
