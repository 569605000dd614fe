"""The simulator's configuration (``SimConfig``), validated like the rest of the project's (``livemap.config``):
unknown keys and out-of-range values are errors naming the key. Defaults are the paper's ("Control Plane
Performance": 50 vehicles, 5 edge servers, 0.1 MHz, 50 m coverage radius, beta 0.8, decisions 0..4).

As in HighwayEnv, the simulation step (``step_ms``) is separate from the decision period
(``decision_interval_s``), and units are in the key names.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator

from livemap.channel import ChannelConfig
from livemap.config import PolicyConfig, StaticPolicyConfig, StrictModel

DEFAULT_PROFILE = Path(__file__).parent / "profiles" / "default.yaml"


class SimMobilityConfig(StrictModel):
    """Where the vehicles drive (``tools.sim.mobility``): SUMO traffic on a trace generator's scenario, or a SUMO
    FCD file replayed."""

    scenario: Literal["intersection", "highway", "grid"] = "intersection"
    background_vehicles: int = Field(30, ge=0, le=5000, description="other SUMO traffic among the connected ones")
    step_s: float = Field(0.1, gt=0.0, le=10.0, description="SUMO's step: positions sampled this often")
    warmup_s: float = Field(20.0, ge=0.0, le=3600.0, description="SUMO time before the simulation's t = 0")
    fcd: Path | None = Field(None, description="a SUMO --fcd-output file to replay instead (its first vehicles)")


class SimConfig(StrictModel):
    """One simulated automotive edge network: vehicles, servers, radio, the control policy and the run."""

    vehicles: int = Field(50, ge=1, le=10_000, description="connected vehicles")
    servers: int = Field(5, ge=1, le=1024, description="parallel edge server queues (min-load assignment)")
    uplink_bandwidth_mhz: float = Field(0.1, gt=0.0, le=400.0, description="shared by the transmitting vehicles")
    downlink_bandwidth_mhz: float = Field(0.1, gt=0.0, le=400.0, description="shared by the receiving vehicles")
    radius_m: float | list[float] = Field(
        50.0, description="each vehicle's coverage circle (the paper's C_i): one radius, or one per vehicle")
    radius_range_m: tuple[float, float] | None = Field(
        None, description="radii drawn uniformly per vehicle from [low, high] (seeded); overrides radius_m")
    beta: float = Field(0.8, ge=0.0, le=1.0, description="coverage constraint: scheduled union >= beta x union")
    seconds: float = Field(60.0, gt=0.0, le=7 * 86_400.0, description="simulated time")
    seed: int = Field(0, ge=0, le=2**31 - 1)
    step_ms: float = Field(1.0, ge=0.01, le=1000.0, description="simulation step: every state change happens "
                                                                "on a multiple of it")
    decision_interval_s: float = Field(2.0, gt=0.0, le=3600.0, description="the policy decides for the fleet this "
                                                                            "often (the edge's control.interval_s)")
    channel_interval_ms: float = Field(100.0, gt=0.0, le=60_000.0, description="positions and channel refreshed "
                                                                               "this often")
    coverage_interval_s: float = Field(1.0, gt=0.0, le=3600.0, description="a coverage time slot")
    profile: Path | None = Field(None, description="task profile (livemap profile); default: the committed one")
    mobility: SimMobilityConfig = SimMobilityConfig()
    channel: ChannelConfig = Field(ChannelConfig(), description="the radio (livemap.channel); its bandwidth_mhz is "
                                   "the uplink's, set by uplink_bandwidth_mhz")
    policy: PolicyConfig = StaticPolicyConfig()

    @model_validator(mode="after")
    def _consistent(self) -> "SimConfig":
        if isinstance(self.radius_m, list):
            if len(self.radius_m) != self.vehicles:
                raise ValueError(f"radius_m: {len(self.radius_m)} radii for {self.vehicles} vehicles")
            if any(not 0.0 < r <= 10_000.0 for r in self.radius_m):
                raise ValueError("radius_m: every radius must be in (0, 10000] m")
        elif not 0.0 < self.radius_m <= 10_000.0:
            raise ValueError(f"radius_m: must be in (0, 10000] m, got {self.radius_m}")
        if self.radius_range_m is not None and not 0.0 < self.radius_range_m[0] <= self.radius_range_m[1] <= 10_000.0:
            raise ValueError(f"radius_range_m: need 0 < low <= high <= 10000, got {list(self.radius_range_m)}")
        for key in ("decision_interval_s", "coverage_interval_s"):
            if getattr(self, key) * 1000.0 < self.step_ms:
                raise ValueError(f"{key}: shorter than one step ({self.step_ms} ms)")
        if self.channel_interval_ms < self.step_ms:
            raise ValueError(f"channel_interval_ms: shorter than one step ({self.step_ms} ms)")
        if "bandwidth_mhz" in self.channel.model_fields_set:
            raise ValueError("channel.bandwidth_mhz: set uplink_bandwidth_mhz (and downlink_bandwidth_mhz) instead")
        if self.seconds * 1000.0 < self.step_ms:
            raise ValueError(f"seconds: shorter than one step ({self.step_ms} ms)")
        return self

    @property
    def profile_path(self) -> Path:
        return self.profile or DEFAULT_PROFILE


def default_config() -> SimConfig:
    """The paper's default setting (HighwayEnv's ``default_config``); ``SimConfig(**changes)`` for others."""
    return SimConfig()
