"""The learned policy's state (the paper's "Offloading Decision": ``s_t = [s_t^v, s_t^s]``, with D-HEAD's
``y_{t-1}`` and ``L^{(t-1)}``), defined once: the simulator's ``OffloadingEnv`` (training), the edge's HEAD and a
vehicle's D-HEAD (execution) all build it with ``state_vector``.

* the vehicle's (``s^v``), from its ``VehicleReport``: its uplink RSSI and its hardware (CPU cores and maximum
  frequency; the GPU is left out: the simulator's profiles do not vary it, so a policy could learn nothing of it);
* the system's (``s^s``, ``SystemState``): the edge's capability (servers, their speed relative to the profile
  the policy was trained on), the connected (scheduled) vehicles, the queued vehicles (those with a frame in
  flight: uploaded or uploading, result not yet back), the total uplink and downlink bandwidth;
* the vehicle's last ``y`` (-1 before its first frame) and last latency in seconds (0 before its first).

RSSI is the channel's only entry: in the simulator's channel a vehicle's uplink and downlink spectral
efficiencies are functions of its uplink RSSI and the bandwidth (the same path loss both ways), and a vehicle
reports RSSI, not an SE. A value the platform does not report (None: no wireless interface, no CPU frequency) is
NaN here; the Env gives 0 for what its profile lacks (the default profile has no CPU frequency), and
``LearnedPolicy`` replaces a NaN by the policy's training mean (a neutral input to the network).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from livemap.control.policy import VehicleReport
from livemap.partition import PARTITIONS

STATE_NAMES = ("uplink_rssi_dbm", "cpu_cores", "cpu_max_ghz", "edge_servers", "edge_speed",
               "connected_vehicles", "queued_vehicles", "uplink_bandwidth_mhz", "downlink_bandwidth_mhz",
               "y_last", "latency_last_s")
# bounds wide enough for any configuration the simulator accepts (the Env's observation space)
STATE_LOW = np.array([-300.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0], np.float32)
STATE_HIGH = np.array([100.0, 4096.0, 100.0, 1024.0, 1000.0, 10_000.0, 10_000.0, 10_000.0, 10_000.0,
                       float(max(PARTITIONS)), 7 * 86_400.0], np.float32)


@dataclass(frozen=True)
class SystemState:
    """The system's part of the state (``s^s``)."""

    edge_servers: int
    edge_speed: float  # the edge's compute speed relative to the profile's (1: as measured)
    connected_vehicles: int  # scheduled (x = 1)
    queued_vehicles: int  # with a frame in flight
    uplink_bandwidth_mhz: float
    downlink_bandwidth_mhz: float


def queued_vehicles(reports: Iterable[VehicleReport]) -> int:
    """The vehicles with a frame in flight (the system state's queued vehicles)."""
    return sum(1 for r in reports if r.frames_in_flight > 0)


def _or_nan(value) -> float:
    return math.nan if value is None else float(value)


def state_vector(report: VehicleReport, system: SystemState) -> np.ndarray:
    """The state in ``STATE_NAMES`` order (float32); unreported values NaN."""
    hw = report.hardware
    return np.array([_or_nan(report.channel.rssi_dbm), _or_nan(hw.cpu_cores),
                     _or_nan(None if hw.cpu_max_mhz is None else hw.cpu_max_mhz / 1000.0),
                     system.edge_servers, system.edge_speed, system.connected_vehicles, system.queued_vehicles,
                     system.uplink_bandwidth_mhz, system.downlink_bandwidth_mhz,
                     -1.0 if report.y_last is None else report.y_last,
                     0.0 if report.latency_ms_last is None else report.latency_ms_last / 1000.0], np.float32)
