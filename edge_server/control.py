"""The edge's side of the control seam: every vehicle's latest report, the policy's decisions for the fleet,
and the answer to one control request. No sockets here (the daemon decodes and replies).

``GET /stats`` shows it (``as_dict``, the ``control`` section): per vehicle the decision in force, the report it
was decided on and the latest one, and a tally of every answer sent (``answers``: how many with ``x`` = 1 and
0, and the ``y`` of the scheduled ones), so that each vehicle's decisions can be read off a running edge. The
daemon publishes it after every request, so the view is kept up to date per vehicle (a request rebuilds its own
vehicle's entry, a decision round every entry) rather than rebuilt whole: at 1,000 vehicles a whole rebuild
with ``dataclasses.asdict`` took 0.48 s, per request.
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass

from livemap.control import Decision, Policy, VehicleReport
from livemap.control.policy import FleetRecord
from livemap.wire import MAX_FLEET_RECORDS

log = logging.getLogger("livemap.edge.control")

# What a vehicle is told when the policy fails or leaves it out: process every stage itself (always possible).
FALLBACK_DECISION = Decision(0, 3)


@dataclass
class Reported:
    report: VehicleReport
    received_s: float  # the edge's monotonic clock


class ControlPlane:
    """Reports in, decisions out. The fleet's decisions are remade every ``interval_s`` (HEAD's outer layer) and
    at once for a vehicle the policy has not decided for yet; a vehicle silent for ``vehicle_timeout_s`` leaves
    the fleet the policy sees."""

    def __init__(self, policy: Policy, interval_s: float, vehicle_timeout_s: float):
        self.policy = policy
        self.interval_s = interval_s
        self.vehicle_timeout_s = vehicle_timeout_s
        self.reports: dict[str, Reported] = {}
        self.decisions: dict[str, Decision] = {}
        self.decided_on: dict[str, VehicleReport] = {}  # the fleet's reports the decisions in force were made from
        self.decided_s: float | None = None
        self.answers: dict[str, Counter] = {}  # vehicle -> ("x", 0|1) and ("y", y of an x = 1 answer) -> count
        self._view: dict[str, dict] = {}  # as_dict's entries, each replaced (never changed) when its vehicle's is
        self.next_decide_s = float("-inf")
        self.counters = {"control_requests": 0, "control_decisions": 0, "control_policy_errors": 0}

    def on_request(self, report: VehicleReport, now_s: float) -> Decision:
        """The decision to answer ``report``'s vehicle with."""
        self.counters["control_requests"] += 1
        vehicle_id = report.vehicle_id
        self.reports[vehicle_id] = Reported(report, now_s)
        decided = now_s >= self.next_decide_s or vehicle_id not in self.decisions
        if decided:
            self.decide(now_s)
        decision = self.decisions.get(vehicle_id, FALLBACK_DECISION)
        tally = self.answers.setdefault(vehicle_id, Counter())
        tally["x", decision.x] += 1
        if decision.x == 1:
            tally["y", decision.y] += 1
        if decided:
            self._view = {v: self._entry(v) for v in self.reports}
        else:
            self._view[vehicle_id] = self._entry(vehicle_id)
        return decision

    def decide(self, now_s: float) -> None:
        for vehicle_id in [v for v, r in self.reports.items() if now_s - r.received_s > self.vehicle_timeout_s]:
            del self.reports[vehicle_id]
            self.answers.pop(vehicle_id, None)
        fleet = {vehicle_id: r.report for vehicle_id, r in self.reports.items()}
        self.next_decide_s = now_s + self.interval_s
        try:
            decisions = self.policy.decide(fleet, now_s)
            missing = set(fleet) - set(decisions)
            if missing or not all(isinstance(d, Decision) for d in decisions.values()):
                raise ValueError(f"no decision for {sorted(missing)[:4]}" if missing else "not a Decision")
        except Exception:  # noqa: BLE001 -- a policy bug must not take the map down: vehicles process locally
            self.counters["control_policy_errors"] += 1
            log.exception("the control policy %s failed: every vehicle processes locally until it decides again",
                          type(self.policy).__name__)
            decisions = {vehicle_id: FALLBACK_DECISION for vehicle_id in fleet}
        self.counters["control_decisions"] += 1
        self.decisions = {vehicle_id: decisions[vehicle_id] for vehicle_id in fleet}
        self.decided_on, self.decided_s = fleet, now_s

    def fleet(self, vehicle_id: str, now_s: float) -> tuple[FleetRecord, ...]:
        """The connected vehicles a control response carries (D-HEAD's fleet): each placed vehicle heard within
        ``vehicle_timeout_s``, at its last reported position (the report's ``t_s``, else when the edge received
        it) and radius; beyond ``MAX_FLEET_RECORDS`` the ones nearest ``vehicle_id``."""
        records = [FleetRecord(v, r.report.position_m, r.report.coverage_radius_m,
                               r.received_s if r.report.t_s is None else r.report.t_s)
                   for v, r in self.reports.items()
                   if r.report.position_m is not None and now_s - r.received_s <= self.vehicle_timeout_s]
        own = self.reports.get(vehicle_id)
        if len(records) > MAX_FLEET_RECORDS and own is not None and own.report.position_m is not None:
            x, y = own.report.position_m
            records.sort(key=lambda f: (f.position_m[0] - x) ** 2 + (f.position_m[1] - y) ** 2)
        return tuple(records[:MAX_FLEET_RECORDS])

    def as_dict(self) -> dict:
        """For ``GET /stats``: per vehicle what it reported last, what it was told, the report that decision was
        made from (``decided_on``, at the edge's monotonic ``decided_s``), and the tally of its answers."""
        return dict(self._view)

    def _entry(self, vehicle_id: str) -> dict:
        r, tally = self.reports[vehicle_id], self.answers.get(vehicle_id, Counter())
        report = _report_dict(r.report)
        basis = self.decided_on.get(vehicle_id)
        decision = self.decisions.get(vehicle_id)
        return {"decision": None if decision is None else {"x": decision.x, "y": decision.y},
                "report": report, "received_s": r.received_s,
                "decided_on": report if basis is r.report else None if basis is None else _report_dict(basis),
                "decided_s": self.decided_s,
                "answers": {"x": {str(x): tally["x", x] for x in (0, 1)},
                            "y": {str(y): n for (kind, y), n in sorted(tally.items()) if kind == "y"}}}


def _report_dict(report: VehicleReport) -> dict:
    """``dataclasses.asdict(report)``, without its deep copies (a tenth of the time)."""
    return {**vars(report), "hardware": dict(vars(report.hardware)), "channel": dict(vars(report.channel))}
