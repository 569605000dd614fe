"""The control plane live (issue 19, item 8): ``python -m edge_server`` answering control requests with HEAD, vehicles
running D-HEAD themselves on the edge's fleet records, on loopback with the real daemons.

The small trace's two vehicles are about 190 m apart (cav_0 drives north from (1.6, -199), cav_1 east from
(24, -1.6)). With cav_0's coverage radius 300 m and cav_1's 50 m, cav_1's circle lies inside cav_0's
(190 + 50 < 300): HEAD's pruning unschedules cav_1 at any beta and must keep cav_0, once both have reported a
position. cav_0 sees one car, 42-45 m ahead, all along: a background car, in the map but not in the
fleet of connected vehicles the edge sends with each control response, so D-HEAD does not count it.
Every wait is bounded; ``tools.processes`` stops every daemon a test started.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
import zmq

from livemap import wire
from livemap.config import DHeadChooserConfig, HeadPolicyConfig
from edge_server.control import ControlPlane
from livemap.classes import CLASS_INDEX
from livemap.control import ChannelQuality, Decision, Hardware, StaticPolicy, VehicleReport
from livemap.control.dhead import DHeadChooser
from livemap.control.head import HeadPolicy
from livemap.control.learned import LearnedPolicy
from livemap.map import LocalMapReplica
from tools.processes import EDGE, VEHICLE, LoopbackPorts, Supervisor, edge_stats, trace_source, wait_until

POLICY = Path(__file__).parent.parent / "models" / "policy.onnx"
WAIT_S = 60.0
DATA_PLANE = {"detector": "oracle", "features": "none"}  # cheap and exact: the test is about control


def report_from_stats(d: dict) -> VehicleReport:
    """A ``VehicleReport`` back from its ``GET /stats`` form (``dataclasses.asdict``)."""
    fields = {**d, "hardware": Hardware(**d["hardware"]), "channel": ChannelQuality(**d["channel"])}
    fields["position_m"] = None if d["position_m"] is None else tuple(d["position_m"])
    return VehicleReport(**fields)


def read_records(path: Path) -> list[dict]:
    return sorted((json.loads(line) for line in path.read_text().splitlines() if line.strip()),
                  key=lambda r: r["index"])


def start_cav0_then_cav1(supervisor, ports, small_trace, tmp_path, vehicles: list, has_position,
                         control: dict) -> None:
    """cav_0 (a 300 m radius) and then cav_1 (50 m), realtime replay of the small trace, appended to
    ``vehicles``; cav_1 starts once the edge has cav_0's position (``has_position``)."""
    for vid, radius_m in (("cav_0", 300.0), ("cav_1", 50.0)):
        if vehicles:
            wait_until(lambda: has_position("cav_0"), WAIT_S, "the edge to have cav_0's position",
                       context=lambda: vehicles[0].log(2000))
        vehicles.append(supervisor.start(VEHICLE, {"vehicle_id": vid, **trace_source(small_trace, replay="realtime"),
                                                   "endpoints": ports.vehicle_endpoints(), "data_plane": DATA_PLANE,
                                                   "records": str(tmp_path / f"{vid}.jsonl"),
                                                   "control": {"interval_s": 0.1, "coverage_radius_m": radius_m,
                                                               **control}}, name=vid))


def test_the_edge_answers_with_head_and_the_vehicles_act_on_it(small_trace, tmp_path):
    head = {"type": "head", "policy": str(POLICY), "interval_s": 0.3, "beta": 0.8}
    ports = LoopbackPorts.allocate()
    sections = []
    def has_position(vehicle_id: str) -> bool:
        section = (edge_stats(ports.stats_url) or {}).get("control", {})
        return vehicle_id in section and section[vehicle_id]["report"]["position_m"] is not None

    with Supervisor(tmp_path) as supervisor:
        edge = supervisor.start(EDGE, {"endpoints": ports.edge_endpoints(), "workers": 1,
                                       "vehicle_timeout_s": 600.0,  # cav_0's last report stays in the fleet
                                       "control": {"interval_s": 0.3, "policy": head},
                                       "data_plane": {**DATA_PLANE, "oracle_trace": str(small_trace)}})
        edge.wait_ready(WAIT_S)
        vehicles = []
        # cav_0 first, until the edge knows where it is: cav_1's frames (1.6 s of them) all come after that, and
        # the first rounds that place cav_1 unschedule it (started together, a loaded machine can finish cav_1
        # before cav_0 has sent a position).
        start_cav0_then_cav1(supervisor, ports, small_trace, tmp_path, vehicles, has_position, {})
        deadline = time.monotonic() + WAIT_S
        while any(v.running for v in vehicles) and time.monotonic() < deadline:  # the decisions as they are made
            section = (edge_stats(ports.stats_url) or {}).get("control")
            if section and (not sections or section != sections[-1]):
                sections.append(section)
            time.sleep(0.05)  # the sampling period, not a wait for a condition (the loop's is the daemons')
        for v in vehicles:
            assert v.wait(WAIT_S) == 0, v.log(3000)
        sections.append(edge_stats(ports.stats_url)["control"])

    # Every decision the edge made is HEAD's on the reports it was made from (a fresh HeadPolicy schedules on
    # its first call, as the edge's does on each of its rounds: their periods are equal).
    config = HeadPolicyConfig(**head)
    for section in sections:
        basis = {v: report_from_stats(s["decided_on"]) for v, s in section.items() if s["decided_on"] is not None}
        told = {v: Decision(**s["decision"]) for v, s in section.items() if v in basis}
        assert told == HeadPolicy.from_config(config).decide(basis, section[next(iter(basis))]["decided_s"]), section
    placed = [s for s in sections if len(s) == 2 and all(s[v]["decided_on"] and s[v]["decided_on"]["position_m"]
                                                         for v in ("cav_0", "cav_1"))]
    assert placed, sections[-1]
    assert all((s["cav_0"]["decision"]["x"], s["cav_1"]["decision"]["x"]) == (1, 0) for s in placed)

    # The vehicles acted on it: cav_0 always offloaded, at a y the edge gave it; cav_1 offloaded until HEAD
    # placed it inside cav_0's circle, then processed every frame itself.
    final = sections[-1]
    records = {vid: read_records(tmp_path / f"{vid}.jsonl") for vid in ("cav_0", "cav_1")}
    taken = {vid: [r for r in rs if r["status"] != "skipped"] for vid, rs in records.items()}
    assert taken["cav_0"] and all((r["x"], r["mode"]) == (1, "edge") for r in taken["cav_0"]), taken["cav_0"]
    assert {r["y"] for r in taken["cav_0"]} <= {int(y) for y in final["cav_0"]["answers"]["y"]} | {3}
    xs = [r["x"] for r in taken["cav_1"]]
    assert 0 in xs and xs == sorted(xs, reverse=True), taken["cav_1"]  # once unscheduled, it stays so
    assert all((r["mode"], r["reason"]) == ("local", "not_scheduled") for r in taken["cav_1"] if r["x"] == 0)
    assert final["cav_1"]["answers"]["x"]["0"] >= 1 and final["cav_0"]["answers"]["x"]["0"] == 0, final


def snapshot_of(endpoint: str, timeout_s: float = 10.0) -> LocalMapReplica:
    """The edge's map now, through its snapshot socket as a vehicle would load it."""
    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(endpoint)
    try:
        sock.send_multipart(wire.encode(wire.SnapshotRequest("test")))
        assert sock.poll(int(timeout_s * 1000)), f"no snapshot from {endpoint} within {timeout_s} s"
        msg = wire.decode(sock.recv_multipart(), expect=(wire.SnapshotMessage,))
    finally:
        sock.close()
    replica = LocalMapReplica()
    replica.load_snapshot(msg.snapshot)
    return replica


def test_vehicles_run_dhead_on_the_edges_fleet_records(small_trace, tmp_path):
    # Both vehicles run D-HEAD; the edge says x = 1 to both. cav_1 learns cav_0's 300 m radius from the fleet
    # and finds its own 50 m circle inside it: it unschedules itself (with its own radius for cav_0, 190 m away,
    # the circles would not meet and it would stay). cav_0 stays scheduled: the car 42-45 m ahead of it in the
    # map is no connected vehicle (counted as one it had cav_0 leave, 91% of the pair's union >= beta).
    dhead = {"type": "dhead", "policy": str(POLICY), "beta": 0.8}
    ports = LoopbackPorts.allocate()

    def has_position(vehicle_id: str) -> bool:
        section = (edge_stats(ports.stats_url) or {}).get("control", {})
        return vehicle_id in section and section[vehicle_id]["report"]["position_m"] is not None

    with Supervisor(tmp_path) as supervisor:
        edge = supervisor.start(EDGE, {"endpoints": ports.edge_endpoints(), "workers": 1,
                                       "vehicle_timeout_s": 600.0,  # cav_0's last report stays in the fleet
                                       "control": {"policy": {"type": "static", "x": 1, "y": 3}},
                                       "data_plane": {**DATA_PLANE, "oracle_trace": str(small_trace)}})
        edge.wait_ready(WAIT_S)
        vehicles = []
        start_cav0_then_cav1(supervisor, ports, small_trace, tmp_path, vehicles, has_position, {"chooser": dhead})
        for v in vehicles:
            assert v.wait(WAIT_S) == 0, v.log(3000)
        final = wait_until(lambda: edge_stats(ports.stats_url), 10.0, "the edge's GET /stats")
        replica = snapshot_of(ports.vehicle_endpoints()["snapshots"])
    vehicle_classes = {CLASS_INDEX[name] for name in ("car", "motorcycle", "bus", "truck")}
    assert any(o.cls in vehicle_classes for o in replica.states.values()), replica.states  # traffic in the map

    taken = {vid: [r for r in read_records(tmp_path / f"{vid}.jsonl") if r["status"] != "skipped"]
             for vid in ("cav_0", "cav_1")}
    assert taken["cav_0"] and all((r["x"], r["mode"]) == (1, "edge") for r in taken["cav_0"]), taken["cav_0"]
    xs = [r["x"] for r in taken["cav_1"]]
    assert 0 in xs and xs == sorted(xs, reverse=True), taken["cav_1"]  # once it knows cav_0, it stays out
    assert all((r["mode"], r["reason"]) == ("local", "not_scheduled") for r in taken["cav_1"] if r["x"] == 0)
    assert final["control"]["cav_1"]["answers"]["x"]["0"] == 0  # the edge said x = 1 throughout: its own x = 0

    # The same chooser on the fleet the edge last published (both vehicles' last reports) decides the same.
    plane = ControlPlane(StaticPolicy(1, 3), interval_s=2.0, vehicle_timeout_s=600.0)
    for vid in ("cav_0", "cav_1"):
        plane.on_request(report_from_stats(final["control"][vid]["report"]), 0.0)
    for vid, x in (("cav_0", 1), ("cav_1", 0)):
        chooser = DHeadChooser(LearnedPolicy(POLICY), DHeadChooserConfig(**dhead))
        chooser.observe(plane.fleet(vid, 0.0))
        assert chooser.choose(report_from_stats(final["control"][vid]["report"])).x == x


def head_decides(section: dict, config: HeadPolicyConfig) -> bool:
    """Whether the decisions of a ``GET /stats`` control section are HEAD's on the reports they were made from."""
    basis = {v: report_from_stats(s["decided_on"]) for v, s in section.items() if s["decided_on"] is not None}
    told = {v: Decision(**s["decision"]) for v, s in section.items() if v in basis}
    return bool(basis) and told == HeadPolicy.from_config(config).decide(basis, section[next(iter(basis))]["decided_s"])


def test_the_demo_counts_each_vehicles_decisions_from_its_records():
    from tools.demo import decisions, format_summary

    def rec(k, x, y, status="applied"):
        return {"index": k, "x": x, "y": y, "status": status}

    records = [rec(0, None, None, "skipped"), rec(1, 1, 4), rec(2, 1, 3), rec(3, 1, 4), rec(4, 0, 3, "local"),
               rec(5, 1, 4, "lost")]
    assert decisions(records) == {"x": {"1": 4, "0": 1}, "scheduled_share": 0.8, "y": {"3": 1, "4": 3}}
    assert decisions([rec(0, None, None, "skipped")]) == {"x": {"1": 0, "0": 0}, "scheduled_share": None, "y": {}}
    lat = {"p50": 10.0, "p95": 20.0, "p99": 30.0}
    result = {"trace": "T", "partition": None, "control": {"mode": "dhead"},
              "vehicles": [{"id": "cav_0", "frames": 6, **decisions(records), "latency_ms": lat,
                            "bytes_per_frame": 100.0}],
              "edge": {}, "accuracy": {"detected_ratio": None, "mota": None, "idf1": None, "steps": 0}}
    lines = format_summary(result).splitlines()
    assert lines[0].endswith("control dhead (each vehicle runs D-HEAD from its replica), plain sockets"), lines[0]
    assert lines[2].split() == ["cav_0", "6", "80%", "3:1,4:3", "10.0", "20.0", "30.0", "100"], lines[2]


@pytest.mark.slow  # 64 s on the loaded 2-core machine: the common replay start waits for the daemons to load
def test_the_demo_shows_each_vehicles_head_decisions(small_trace, tmp_path, capsys):
    """``livemap demo --control head`` on the small trace: 50 m circles 190 m apart are both needed, so HEAD
    schedules both vehicles for every frame; the summary and the JSON say so, with the y of each frame."""
    from tools.demo import CONTROL_INTERVAL_S, SHIPPED_POLICY, format_summary, run_demo

    result = run_demo(vehicles=2, seconds=1.6, json_path=str(tmp_path / "demo.json"), out_dir=tmp_path / "demo",
                      progress=False, control="head", trace_dir=small_trace, data_plane=DATA_PLANE)
    assert json.loads((tmp_path / "demo.json").read_text()) == json.loads(json.dumps(result))
    assert result["control"] == {"mode": "head", "interval_s": CONTROL_INTERVAL_S, "policy": str(SHIPPED_POLICY)}
    section = result["edge"]["control"]
    assert set(section) == {"cav_0", "cav_1"} and head_decides(section, HeadPolicyConfig(policy=SHIPPED_POLICY,
                                                                                         interval_s=CONTROL_INTERVAL_S))
    for v in result["vehicles"]:
        records = read_records(tmp_path / "demo" / "run" / f"{v['id']}.jsonl")
        taken = [r for r in records if r["status"] != "skipped"]
        assert taken, records
        assert v["x"] == {"1": len(taken), "0": 0} and v["scheduled_share"] == 1.0, v
        assert sum(v["y"].values()) == len(taken) and v["y"] == {str(y): sum(r["y"] == y for r in taken)
                                                                 for y in sorted({r["y"] for r in taken})}
        assert set(v["y"]) <= set(section[v["id"]]["answers"]["y"]) | {"3"}, (v, section[v["id"]])
        assert section[v["id"]]["answers"]["x"]["0"] == 0
    text = format_summary(result)
    assert "control head (the edge runs HEAD)" in text, text
    for v in result["vehicles"]:
        ys = ",".join(f"{k}:{n}" for k, n in v["y"].items())
        assert any(line.split()[:4] == [v["id"], str(v["frames"]), "100%", ys] for line in text.splitlines()), text


def test_the_demo_refuses_a_fixed_partition_with_a_policy(capsys):
    from tools.cli import main

    assert main(["demo", "--control", "head", "--partition", "2"]) == 2
    assert capsys.readouterr().err.strip() == \
        "livemap: error: --partition fixes y: it goes with --control static, not head"


def test_a_missing_policy_file_is_one_line_at_startup(tmp_path, small_trace):
    """Neither daemon starts without its policy file, and each says which key names it."""
    import subprocess
    import sys

    import yaml

    missing = tmp_path / "nowhere.onnx"
    edge_yaml = tmp_path / "edge.yaml"
    edge_yaml.write_text(yaml.safe_dump({"data_plane": {**DATA_PLANE, "oracle_trace": str(small_trace)},
                                         "control": {"policy": {"type": "head", "policy": str(missing)}}}))
    vehicle_yaml = tmp_path / "vehicle.yaml"
    vehicle_yaml.write_text(yaml.safe_dump({"vehicle_id": "cav_0", "data_plane": DATA_PLANE,
                                            **trace_source(small_trace),
                                            "control": {"chooser": {"type": "dhead", "policy": str(missing)}}}))
    for module, path, key in (("edge_server", edge_yaml, "control.policy"),
                              ("vehicle_agent", vehicle_yaml, "control.chooser")):
        run = subprocess.run([sys.executable, "-m", module, "--config", str(path)], capture_output=True, text=True,
                             timeout=WAIT_S)
        lines = [line for line in run.stderr.splitlines() if "error" in line]
        assert run.returncode == 2 and len(lines) == 1, run.stderr
        assert f"{path}: {key}: " in lines[0] and str(missing) in lines[0], lines[0]


class ScriptedChooser:
    """A chooser that answers from a list and records what it was asked with."""

    def __init__(self, *answers: Decision):
        self.answers, self.asked = list(answers), []

    def choose(self, report, edge):
        self.asked.append((report.frames, report.frames_in_flight, edge))
        return self.answers.pop(0)


def test_the_chooser_decides_again_when_the_last_offloading_completes():
    """D-HEAD's "whenever its last offloading completes": a result that leaves nothing in flight asks the
    chooser again, between control responses; a skipped frame's pose still places the vehicle."""
    import numpy as np

    from livemap.config import VehicleConfig
    from livemap.pipeline import Intermediate
    from vehicle_agent.core import UPLOAD, Send, VehicleCore

    ms = 1_000_000
    config = VehicleConfig(vehicle_id="cav_0", source={"type": "trace", "path": "unused"}, max_in_flight=2)
    chooser = ScriptedChooser(Decision(1, 2), Decision(0, 4))
    core = VehicleCore(config, LocalMapReplica(), 0, chooser=chooser)
    core.on_message(wire.ControlResponse(1, Decision(1, 3), "e1"), ms, ms)
    assert (core.control.x, core.control.y) == (1, 2) and chooser.asked == [(0, 0, Decision(1, 3))]
    for k in (0, 1):
        core.begin_frame(0.1 * k, np.eye(4))
        upload = core.upload(Intermediate({"frame_id": f"cav_0:{k}", "vehicle_id": "cav_0", "index": k,
                                           "t_s": 0.1 * k, "y": 2}, {}))
        core.sent(Send(UPLOAD, upload, "upload"), True, (2 + k) * ms)
        core.uploaded(upload, k, 0.1 * k, 100, (2 + k) * ms, (2 + k) * ms)
    core.on_message(wire.Result("cav_0:0", 1, "applied", None, 1, "e1"), 5 * ms, 5 * ms)  # one still in flight
    assert len(chooser.asked) == 1
    core.on_message(wire.Result("cav_0:1", 2, "applied", None, 2, "e1"), 6 * ms, 6 * ms)
    assert chooser.asked[1:] == [(2, 0, Decision(1, 3))] and (core.control.x, core.control.y) == (0, 4)
    assert core.counters["control_changes"] == 2

    pose = np.eye(4)
    pose[:3, 3] = (7.0, -3.0, 1.5)
    core.located(0.3, pose)  # a frame skipped late: not processed, not counted
    report = core.report()
    assert (report.position_m, report.t_s, report.frames) == ((7.0, -3.0), 0.3, 2)


def test_a_replay_running_late_still_runs_its_timers():
    """Every frame of a late replay is due already: the wait before it still takes what arrived and runs the
    timers (heartbeats, control reports) once, or a vehicle that skips frames would fall silent to the edge."""
    import types

    from vehicle_agent.daemon import VehicleAgent

    waits: list[float] = []
    stub = types.SimpleNamespace(stopping=None, _pump=waits.append)
    VehicleAgent._pump_until(stub, time.monotonic() - 1.0)
    assert waits == [0.0]
    deadline = time.monotonic() + 0.02
    VehicleAgent._pump_until(stub, deadline)  # not yet due: receives until it is
    assert time.monotonic() >= deadline and waits[1] > 0.0


def test_the_edge_view_of_each_vehicles_decisions():
    """``GET /stats``' control section: the decision, the report it was made from (not a later one), the tally."""
    import dataclasses

    from edge_server.control import ControlPlane

    class FirstOffloads:
        def decide(self, reports, now_s):
            return {v: Decision(1, 2) if v == min(reports) else Decision(0, 4) for v in reports}

    plane = ControlPlane(FirstOffloads(), interval_s=2.0, vehicle_timeout_s=10.0)
    a0, a1 = VehicleReport("a", 50.0, (0.0, 0.0), frames=0), VehicleReport("a", 50.0, (1.0, 0.0), frames=1)
    b0 = VehicleReport("b", 80.0, None)
    plane.on_request(a0, 0.0)
    plane.on_request(a1, 0.5)  # within the interval: a's decision is still the one made from a0
    view = plane.as_dict()
    assert view["a"]["decided_on"] == dataclasses.asdict(a0) and view["a"]["report"] == dataclasses.asdict(a1)
    plane.on_request(b0, 0.6)  # a new vehicle: a round over a1 and b0
    plane.on_request(b0, 0.7)
    view = plane.as_dict()
    assert view == {
        "a": {"decision": {"x": 1, "y": 2}, "report": dataclasses.asdict(a1), "received_s": 0.5,
              "decided_on": dataclasses.asdict(a1), "decided_s": 0.6,
              "answers": {"x": {"0": 0, "1": 2}, "y": {"2": 2}}},
        "b": {"decision": {"x": 0, "y": 4}, "report": dataclasses.asdict(b0), "received_s": 0.7,
              "decided_on": dataclasses.asdict(b0), "decided_s": 0.6,
              "answers": {"x": {"0": 2, "1": 0}, "y": {}}}}
    json.dumps(view)  # what GET /stats serves
