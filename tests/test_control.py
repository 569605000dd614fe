"""The control seam: decisions, the static policy, the edge's control plane and what a vehicle reports."""

import pytest

from edge_server.control import FALLBACK_DECISION, ControlPlane
from livemap.config import ConfigError, EdgeConfig, VehicleConfig, validate_config
from livemap.control import Decision, EdgeChooser, StaticPolicy, VehicleReport, build_chooser, build_policy
from vehicle_agent import platform


def report(vehicle_id: str, **kw) -> VehicleReport:
    return VehicleReport(vehicle_id, 50.0, **kw)


@pytest.mark.parametrize("x, y", [(2, 3), (-1, 3), (1, 5), (1, -1), (True, 3), (1, 2.0)])
def test_a_decision_outside_x_and_y_is_refused(x, y):
    with pytest.raises(ValueError, match="a decision needs"):
        Decision(x, y)


def test_the_static_policy_from_its_configuration_answers_every_vehicle_alike():
    config = validate_config(EdgeConfig, {"control": {"policy": {"type": "static", "x": 0, "y": 2}}}, "edge.yaml")
    policy = build_policy(config.control.policy)
    assert isinstance(policy, StaticPolicy)
    assert policy.decide({"a": report("a"), "b": report("b")}, 0.0) == {"a": Decision(0, 2), "b": Decision(0, 2)}
    assert policy.decide({}, 0.0) == {}
    assert isinstance(build_chooser(VehicleConfig(vehicle_id="a", source={"type": "trace", "path": "/t"}).control.chooser), EdgeChooser)
    assert EdgeChooser().choose(report("a"), Decision(1, 4)) == Decision(1, 4)
    assert EdgeChooser().choose(report("a"), None) is None


@pytest.mark.parametrize("section, message", [
    ({"policy": {"type": "nope"}}, "control.policy"),
    ({"policy": {"x": 1}}, "control.policy"),
    ({"policy": {"type": "static", "y": 7}}, "control.policy.y"),
    ({"interval_s": 0}, "control.interval_s"),
    ({"polcy": {}}, "control.polcy"),
])
def test_a_bad_control_section_names_its_key(section, message):
    with pytest.raises(ConfigError) as err:
        validate_config(EdgeConfig, {"control": section}, "edge.yaml")
    assert "edge.yaml" in str(err.value) and message in str(err.value)


class CountingPolicy:
    """Decides x=1 for vehicles whose name sorts first, and counts its calls with the fleet it saw."""

    def __init__(self):
        self.calls: list[tuple[float, list[str]]] = []

    def decide(self, reports, now_s):
        self.calls.append((now_s, sorted(reports)))
        first = min(reports)
        return {v: Decision(1 if v == first else 0, 2) for v in reports}


def test_the_fleet_is_decided_on_the_interval_and_a_new_vehicle_at_once():
    policy = CountingPolicy()
    plane = ControlPlane(policy, interval_s=2.0, vehicle_timeout_s=10.0)
    assert plane.on_request(report("b"), 0.0) == Decision(1, 2)
    assert plane.on_request(report("b"), 1.0) == Decision(1, 2)  # within the interval: no new decision
    assert plane.on_request(report("a"), 1.5) == Decision(1, 2)  # new: decided at once, with the whole fleet
    assert plane.on_request(report("b"), 1.6) == Decision(0, 2)  # ... which changed b's decision
    assert policy.calls == [(0.0, ["b"]), (1.5, ["a", "b"])]
    plane.on_request(report("a"), 3.6)  # the interval since 1.5 has passed
    assert policy.calls[-1] == (3.6, ["a", "b"])
    assert plane.as_dict()["a"]["decision"] == {"x": 1, "y": 2}
    assert plane.counters == {"control_requests": 5, "control_decisions": 3, "control_policy_errors": 0}


def test_a_silent_vehicle_leaves_the_fleet_the_policy_sees():
    policy = CountingPolicy()
    plane = ControlPlane(policy, interval_s=1.0, vehicle_timeout_s=5.0)
    plane.on_request(report("a"), 0.0)
    plane.on_request(report("b"), 4.0)
    plane.on_request(report("b"), 5.5)  # a: last heard 5.5 s ago
    assert policy.calls[-1] == (5.5, ["b"]) and set(plane.as_dict()) == {"b"}


class BrokenPolicy:
    def __init__(self, mode):
        self.mode = mode

    def decide(self, reports, now_s):
        if self.mode == "raise":
            raise RuntimeError("policy bug")
        return {} if self.mode == "omit" else {v: (1, 3) for v in reports}


@pytest.mark.parametrize("mode", ["raise", "omit", "tuple"])
def test_a_failing_policy_is_counted_and_vehicles_process_locally(mode):
    plane = ControlPlane(BrokenPolicy(mode), interval_s=1.0, vehicle_timeout_s=5.0)
    assert plane.on_request(report("a"), 0.0) == FALLBACK_DECISION == Decision(0, 3)
    assert plane.counters["control_policy_errors"] == 1


def test_the_channel_probe_reads_proc_net_wireless(monkeypatch):
    text = ("Inter-| sta-|   Quality        |   Discarded packets               | Missed | WE\n"
            " face | tus | link level noise |  nwid  crypt   frag  retry   misc | beacon | 22\n"
            "wlan0: 0000   54.  -56.  -256        0      0      0      0      0        0\n")
    monkeypatch.setattr(platform, "_read", lambda path: text if path == "/proc/net/wireless" else None)
    assert platform.probe_channel("wlan0").rssi_dbm == -56.0
    assert platform.probe_channel("wlan1").rssi_dbm is None
    assert platform.probe_channel(None).rssi_dbm is None


def test_the_cpu_probe_reads_x86_and_jetson_cpuinfo(monkeypatch):
    files = {"/proc/cpuinfo": "processor\t: 0\nmodel name\t: Intel(R) Xeon(R) CPU @ 2.20GHz\n",
             "/sys/devices/system/cpu/cpu0/cpufreq/cpuinfo_max_freq": "1479000\n"}
    monkeypatch.setattr(platform, "_read", files.get)
    hw = platform.probe_hardware(gpu_model="Maxwell")
    assert (hw.cpu_model, hw.cpu_max_mhz, hw.gpu_model) == ("Intel(R) Xeon(R) CPU @ 2.20GHz", 1479.0, "Maxwell")
    files.clear()
    files["/proc/cpuinfo"] = "processor\t: 0\nBogoMIPS\t: 38.40\n"
    files["/proc/device-tree/model"] = "NVIDIA Jetson Nano Developer Kit\0"
    assert platform.cpu_model() == "NVIDIA Jetson Nano Developer Kit"
    files.clear()
    assert (platform.cpu_model(), platform.cpu_max_mhz()) == (None, None)
