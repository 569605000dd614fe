"""The control seam: what a vehicle reports, what a policy decides, and the vehicle's own chooser.

* ``VehicleReport``: the paper's state of one vehicle (section "Offloading Decision": its channel quality and
  hardware; its position, heading and coverage for scheduling; frames in flight, its last latency and its last
  ``y``). A vehicle sends it in every control request (``livemap.wire.ControlRequest``).
* ``Policy`` (the edge, HEAD's place): given the latest report of every vehicle and the time, the decisions
  ``{vehicle_id: Decision(x, y)}`` for the fleet. ``StaticPolicy`` answers every vehicle the same.
* ``Chooser`` (the vehicle, D-HEAD's place): given its own report and the edge's latest decision (or none),
  the decision it acts on; ``EdgeChooser`` follows the edge.
* ``FleetRecord``: one connected vehicle as the edge publishes it to the fleet (its last reported position,
  coverage radius and time; ``livemap.wire.ControlResponse.fleet``): what D-HEAD knows of the others.

A new policy is one class here (or in a module of this package) with ``from_config``, one configuration type in
``livemap.config`` (a member of ``PolicyConfig``) and one line in ``POLICIES``; likewise a chooser.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol

from livemap.partition import PARTITIONS


@dataclass(frozen=True)
class Hardware:
    """A vehicle's compute (what the platform reports; None where it does not)."""

    cpu_model: str | None = None
    cpu_cores: int | None = None
    cpu_max_mhz: float | None = None
    gpu_model: str | None = None
    gpu_max_mhz: float | None = None


@dataclass(frozen=True)
class ChannelQuality:
    """A vehicle's wireless link where the platform reports it (``/proc/net/wireless``, ``iw``); None otherwise."""

    rssi_dbm: float | None = None
    tx_power_dbm: float | None = None
    link_rate_mbps: float | None = None


@dataclass(frozen=True)
class VehicleReport:
    """One vehicle's state as a control request carries it."""

    vehicle_id: str
    coverage_radius_m: float  # the circle the vehicle's sensing covers (the paper's C_i)
    position_m: tuple[float, float] | None = None  # world x, y of the camera (its pose); None before a frame
    heading_rad: float | None = None  # where the camera looks: from world +x towards +y
    t_s: float | None = None  # the world time of that pose (its frame's t_s)
    hardware: Hardware = field(default_factory=Hardware)
    channel: ChannelQuality = field(default_factory=ChannelQuality)
    frames: int = 0  # frames processed so far
    frames_in_flight: int = 0  # uploaded, result not yet back
    latency_ms_last: float | None = None  # the last edge frame's latency (the paper's L)
    y_last: int | None = None  # the partition point the last frame used


@dataclass(frozen=True)
class FleetRecord:
    """One connected vehicle (a CAV) as the edge last heard of it: the map's other vehicles (background traffic)
    are not in the fleet."""

    vehicle_id: str
    position_m: tuple[float, float]  # world x, y of its last report
    radius_m: float  # its coverage circle
    t_s: float  # the time of that position (the report's ``t_s``)


@dataclass(frozen=True)
class Decision:
    """``x``: 1 scheduled (offloads at ``y``), 0 not (every stage runs on the vehicle); ``y``: 0..4."""

    x: int
    y: int

    def __post_init__(self) -> None:
        if self.x not in (0, 1) or type(self.x) is not int or type(self.y) is not int or self.y not in PARTITIONS:
            raise ValueError(f"a decision needs x in (0, 1) and y in {PARTITIONS}, got x={self.x!r} y={self.y!r}")


class Policy(Protocol):
    """The edge's control plane: decisions for the fleet from every vehicle's latest report."""

    def decide(self, reports: Mapping[str, VehicleReport], now_s: float) -> dict[str, Decision]:
        """``reports``: vehicle id -> its latest report (vehicles gone silent are left out); ``now_s``: the edge's
        monotonic clock. Returns a decision for (at least) every vehicle in ``reports``."""
        ...


class Chooser(Protocol):
    """A vehicle's own decision (D-HEAD runs here); None: act on the edge's."""

    def choose(self, report: VehicleReport, edge: Decision | None) -> Decision | None: ...


class StaticPolicy:
    """Every vehicle gets the same ``(x, y)``."""

    def __init__(self, x: int = 1, y: int = 3):
        self.decision = Decision(int(x), int(y))

    @classmethod
    def from_config(cls, config) -> "StaticPolicy":
        return cls(config.x, config.y)

    def decide(self, reports: Mapping[str, VehicleReport], now_s: float) -> dict[str, Decision]:
        return {vehicle_id: self.decision for vehicle_id in reports}


class EdgeChooser:
    """The vehicle acts on the edge's decision."""

    @classmethod
    def from_config(cls, config) -> "EdgeChooser":
        return cls()

    def choose(self, report: VehicleReport, edge: Decision | None) -> Decision | None:
        return edge


# PolicyConfig's `type` -> the class. The paper's baselines (livemap.control.baselines: eo, lp, ro) are added by
# the package's __init__: they import Decision from here, so this module cannot import them.
POLICIES = {"static": StaticPolicy}
CHOOSERS = {"edge": EdgeChooser}  # ChooserConfig's `type` -> the class


def build_policy(config) -> Policy:
    """The policy a ``livemap.config`` policy section describes."""
    return POLICIES[config.type].from_config(config)


def build_chooser(config) -> Chooser:
    return CHOOSERS[config.type].from_config(config)
