"""The control client: asks the edge's control plane where to split (``x``, ``y``) and acts on the answer.

Every ``control.interval_s`` (and at once when the edge is heard after being down) a ``ControlRequest`` carries
this vehicle's ``VehicleReport``; each ``ControlResponse`` older than one already applied is stale and ignored.
The chooser (``livemap.control.Chooser``) makes the decision from the report and the edge's latest answer: the
vehicle's own (D-HEAD), falling back to the edge's. It is asked at each response and whenever an offloading
completes with nothing else in flight (``offload_done``: D-HEAD reschedules "whenever its last offloading
completes"); a chooser that observes the fleet (D-HEAD) is given each response's fleet records (the connected
vehicles' reported positions and radii; the map's other vehicles are not connected), so its prediction's slot is
the interval. A configured ``partition`` fixes ``y``: nothing is asked, nothing changes. No clock: methods
take ``now_s``.
"""

from __future__ import annotations

import collections
import itertools
import logging
from collections.abc import Callable

import numpy as np

from livemap import wire
from livemap.control import ChannelQuality, Chooser, Decision, Hardware, VehicleReport
from livemap.geometry import camera_ground_pose
from vehicle_agent.link import RETRY_S

log = logging.getLogger("livemap.vehicle")

DEFAULT_Y = 3  # until the edge's control plane answers


class ControlClient:
    def __init__(self, vehicle_id: str, partition: int | None, interval_s: float, coverage_radius_m: float,
                 chooser: Chooser, hardware: Hardware, channel: Callable[[], ChannelQuality],
                 counters: collections.Counter, now_s: float):
        self.vehicle_id, self.partition, self.interval_s = vehicle_id, partition, interval_s
        self.coverage_radius_m, self.chooser, self.hardware, self.channel = coverage_radius_m, chooser, hardware, \
            channel
        self.counters = counters
        self.x, self.y = 1, (partition if partition is not None else DEFAULT_Y)
        self.edge_decision: Decision | None = None  # the edge's latest answer
        self.seq_applied = -1
        self.next_request_s = now_s
        self._seq = itertools.count(1)
        self.pose: tuple[float, np.ndarray] | None = None  # the last frame's (t_s, cam_to_world)

    def report(self, frames: int, in_flight: int, latency_ms_last: float | None, y_last: int | None) -> VehicleReport:
        """This vehicle's state for the control plane (a control request carries it; the chooser reads it)."""
        position = heading = t_s = None
        if self.pose is not None:
            t_s, (position, heading) = self.pose[0], camera_ground_pose(self.pose[1])
        return VehicleReport(self.vehicle_id, self.coverage_radius_m, position, heading, t_s, self.hardware,
                             self.channel(), frames, in_flight, latency_ms_last, y_last)

    def reset(self, now_s: float) -> None:
        """The edge was heard after being down: ask at once."""
        self.next_request_s = now_s

    def due(self, now_s: float, report: Callable[[], VehicleReport]) -> wire.ControlRequest | None:
        if self.partition is not None or now_s < self.next_request_s:
            return None
        return wire.ControlRequest(next(self._seq), report())

    def request_sent(self, ok: bool, now_s: float) -> None:
        self.counters["control_requests"] += int(ok)
        self.next_request_s = now_s + (self.interval_s if ok else RETRY_S)

    def on_response(self, msg: wire.ControlResponse, report: Callable[[], VehicleReport]) -> Decision | None:
        """The decision now in force if it changed (None: unchanged, stale, or a fixed partition)."""
        self.counters["control_responses"] += 1
        if msg.seq < self.seq_applied:
            self.counters["control_stale"] += 1
            return None
        self.seq_applied = msg.seq
        self.edge_decision = msg.decision
        if hasattr(self.chooser, "observe"):
            self.chooser.observe(msg.fleet)
        return self._choose(report())

    def offload_done(self, report: Callable[[], VehicleReport]) -> Decision | None:
        """An offloaded frame's result came and none is in flight: the chooser may decide again (D-HEAD does; the
        edge's chooser repeats the edge's answer). The decision now in force if it changed."""
        if self.partition is not None or self.edge_decision is None:
            return None  # before the edge's first answer the vehicle offloads at DEFAULT_Y, as it did
        return self._choose(report())

    def _choose(self, report: VehicleReport) -> Decision | None:
        decision = self.chooser.choose(report, self.edge_decision)
        if self.partition is not None or decision is None or (decision.x, decision.y) == (self.x, self.y):
            return None
        own = "" if decision == self.edge_decision else f" (own; the edge's x={self.edge_decision.x} " \
                                                        f"y={self.edge_decision.y})"
        log.info("control plane: x=%d y=%d (was x=%d y=%d)%s", decision.x, decision.y, self.x, self.y, own)
        self.counters["control_changes"] += 1
        self.x, self.y = decision.x, decision.y
        return decision
