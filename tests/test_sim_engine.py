"""The simulator's engine against hand-computed timelines and a naive millisecond-by-millisecond stepper."""

from __future__ import annotations

import math

import numpy as np
import pytest

from livemap.control import StaticPolicy
from livemap.control.baselines import RandomOffloadingPolicy
from tests.sim_fakes import FixedChannel, PerVehicle, StillMobility, make_profile
from tools.sim.config import SimConfig
from tools.sim.engine import Simulation, coverage_ratio

# y = 3: onboard 10.4 ms, 1234 B up, edge 5.2 ms, 500 B down (one row: every task is this frame)
ROW = (10.4, 1234, 5.2, 500)


def sim(n=1, rows=None, policy=None, se_up=2.0, se_down=3.0, positions=None, **config):
    config = {"vehicles": n, "servers": 1, "uplink_bandwidth_mhz": 0.1, "downlink_bandwidth_mhz": 0.1,
              "seconds": 1.0, **config}
    positions = positions if positions is not None else [[10.0 * i, 0.0] for i in range(n)]
    channel = FixedChannel(np.broadcast_to(se_up, (n,)), np.broadcast_to(se_down, (n,)))
    return Simulation(SimConfig(**config), make_profile(rows or {3: [ROW]}), policy or StaticPolicy(1, 3), channel,
                      StillMobility(positions))


def records(s: Simulation, vehicle: int | None = None) -> np.ndarray:
    tasks = s.result().tasks
    return tasks if vehicle is None else tasks[tasks["vehicle"] == vehicle]


def test_one_vehicle_latency_is_the_stages_summed_to_the_step():
    s = sim(seconds=0.5)
    s.advance()
    first = records(s)[0]
    # onboard ceil(10.4) = 11; uplink 9872 bit at 2 bit/s/Hz x 0.1 MHz = 49.36 ms -> 50; edge ceil(5.2) = 6;
    # downlink 4000 bit at 3 x 0.1 MHz = 13.33 ms -> 14
    assert [first[c] for c in ("onboard_ms", "uplink_ms", "edge_queue_ms", "edge_compute_ms", "downlink_ms")] \
        == [11.0, 50.0, 0.0, 6.0, 14.0]
    assert first["latency_ms"] == 81.0
    exact_ms = 10.4 + 9872 / 2e5 * 1e3 + 5.2 + 4000 / 3e5 * 1e3
    assert 0 <= first["latency_ms"] - exact_ms < 4 * 1.0  # at most one step per stage
    fine = sim(seconds=0.5, step_ms=0.1)
    fine.advance()
    assert records(fine)[0]["latency_ms"] == pytest.approx(10.4 + 49.4 + 5.2 + 13.4)  # ceil at 0.1 ms steps


def test_a_vehicle_starts_its_next_task_when_the_last_completes():
    s = sim(n=3, servers=2, seconds=2.0)
    s.advance()
    for v in range(3):
        r = records(s, v)
        assert len(r) > 5
        assert np.array_equal(r["start_ms"][1:], r["start_ms"][:-1] + r["latency_ms"][:-1])
        assert r["start_ms"][0] == 0.0


def test_two_vehicles_transmitting_at_once_each_get_half_the_bandwidth():
    s = sim(n=2, servers=2, seconds=0.3)
    s.advance()
    a, b = records(s, 0)[0], records(s, 1)[0]
    assert a["uplink_ms"] == b["uplink_ms"] == 99.0  # 9872 bit at 2 x 0.05 MHz = 98.72 ms
    assert a["downlink_ms"] == b["downlink_ms"] == 27.0  # 4000 bit at 3 x 0.05 MHz = 26.67 ms
    # different channels: B (SE 4) ends at 9872 / (4 x 0.05 MHz) = 49.36 -> 50 ms; A (SE 2) sent 50 x 100 bit
    # by then and sends the other 4872 bit alone at 200 kbit/s: 24.36 -> 25 ms more
    s = sim(n=2, servers=2, seconds=0.3, se_up=np.array([2.0, 4.0]))
    s.advance()
    assert records(s, 1)[0]["uplink_ms"] == 50.0
    assert records(s, 0)[0]["uplink_ms"] == 75.0


def test_edge_tasks_join_the_server_with_least_queued_work():
    # arrivals at 10, 20, 30 ms (no uplink bytes) with 100, 50, 10 ms of edge work on 2 servers: the third finds
    # 80 ms queued on server 0 and 40 on server 1 and waits 40 ms there (by task count it would tie and wait 80)
    rows = {1: [(10.0, 0, 100.0, 0)], 2: [(20.0, 0, 50.0, 0)], 3: [(30.0, 0, 10.0, 0)]}
    s = sim(n=3, servers=2, rows=rows, policy=PerVehicle([(1, 1), (1, 2), (1, 3)]), seconds=0.2)
    s.advance()
    firsts = [records(s, v)[0] for v in range(3)]
    assert [f["edge_queue_ms"] for f in firsts] == [0.0, 0.0, 40.0]
    assert [f["latency_ms"] for f in firsts] == [110.0, 70.0, 80.0]


def test_unscheduled_vehicles_process_locally_and_send_nothing():
    # vehicle 1 unscheduled: its tasks are the y = 3 row's onboard time plus its combination (10.4 + 5.2 ms ->
    # 16 steps) and vehicle 0 has the uplink to itself
    s = sim(n=2, servers=2, seconds=0.5, policy=PerVehicle([(1, 3), (0, 3)]))
    s.advance()
    local = records(s, 1)
    assert set(local["x"]) == {0} and set(local["y"]) == {4}
    assert np.all(local["latency_ms"] == 16.0) and np.all(local["uplink_ms"] == 0.0)
    assert len(local) == 500 // 16
    assert np.all(records(s, 0)["uplink_ms"] == 50.0)
    summary = s.result().summary()
    assert summary["tasks"] == len(records(s, 0)) and summary["local_tasks"] == len(local)
    assert summary["scheduled_ratio"] == 0.5


def test_local_tasks_run_on_the_vehicles_hardware():
    profile = make_profile({3: [ROW]}, vehicle_scale=2.0)  # the y = 3 row's onboard already scaled: 20.8 ms
    channel = FixedChannel([2.0], [3.0])
    s = Simulation(SimConfig(vehicles=1, seconds=0.2), profile, PerVehicle([(0, 3)]), channel,
                   StillMobility([[0.0, 0.0]]))
    s.advance()
    assert records(s)[0]["latency_ms"] == math.ceil(20.8 + 2 * 5.2)


def test_a_channel_of_zero_efficiency_stalls_only_its_own_transfer():
    s = sim(n=2, servers=2, seconds=0.3, se_up=np.array([0.0, 2.0]))
    s.advance()
    assert len(records(s, 0)) == 0
    assert records(s, 1)[0]["uplink_ms"] == 99.0  # vehicle 0 holds its share while it sends nothing
    assert s.result().summary()["unfinished"]["tasks"] == 2  # vehicle 0's, and vehicle 1's next


def naive_run(config: SimConfig, profile, policy, channel, mobility) -> list[tuple]:
    """The paper's simulator stepped literally, one step at a time, for one-row profiles."""
    n, dt_ms = config.vehicles, config.step_ms
    steps = lambda ms: max(0, math.ceil(ms / dt_ms - 1e-9))  # noqa: E731
    rows = {y: profile.task_table(y)[0] for y in range(5)}
    local_ms = rows[3][0] + profile.partitions[3].edge_ms["combine"][0] * profile.vehicle_scale
    b_up, b_down = config.uplink_bandwidth_mhz * 1e6, config.downlink_bandwidth_mhz * 1e6
    end = steps(config.seconds * 1000)
    every = lambda ms: max(1, round(ms / dt_ms))  # noqa: E731
    dec_every, ch_every = every(config.decision_interval_s * 1000), every(config.channel_interval_ms)
    ids = [f"v{i}" for i in range(n)]
    stage = [None] * n
    rem = [0.0] * n
    task = [None] * n
    queues = [[] for _ in range(config.servers)]  # per server: [vehicle, steps left]
    decisions = {}
    out = []

    def refresh_channel(k):
        channel.update(mobility.positions_m(k * dt_ms / 1000), k * dt_ms / 1000)
        return channel.uplink_se_bps_hz().copy(), channel.downlink_se_bps_hz().copy()

    def start(i, k):
        d = decisions[ids[i]]
        if d.x:
            o, up, e, down = rows[d.y]
            task[i] = {"x": 1, "y": d.y, "start": k, "up_bits": up * 8, "edge": steps(e), "down_bits": down * 8}
        else:
            o = local_ms
            task[i] = {"x": 0, "y": 4, "start": k}
        stage[i], rem[i] = "onboard", max(1, steps(o))

    def finish(i, k):
        t = task[i]
        out.append((i, t["x"], t["y"], t["start"], k))
        start(i, k)

    se_up, se_down = refresh_channel(0)
    decisions = policy.decide({v: None for v in ids}, 0.0)
    for i in range(n):
        start(i, 0)
    for k in range(end):
        n_up = stage.count("up")
        n_down = stage.count("down")
        for i in range(n):
            if stage[i] == "onboard":
                rem[i] -= 1
            elif stage[i] == "up":
                rem[i] -= se_up[i] * b_up / n_up * dt_ms / 1000
            elif stage[i] == "down":
                rem[i] -= se_down[i] * b_down / n_down * dt_ms / 1000
        for q in queues:
            if q:
                q[0][1] -= 1
        k1 = k + 1
        if k1 % dec_every == 0:
            decisions = policy.decide({v: None for v in ids}, k1 * dt_ms / 1000)
        moved = True
        while moved:  # hand zero-length stages on within the boundary, as the engine does
            moved = False
            for i in range(n):
                if stage[i] == "onboard" and rem[i] <= 0:
                    if task[i]["x"] == 0:
                        finish(i, k1)
                    else:
                        stage[i], rem[i] = "up", task[i]["up_bits"]
                    moved = True
            for i in range(n):
                if stage[i] == "up" and rem[i] <= 1e-6:
                    loads = [sum(t[1] for t in q) for q in queues]
                    s = loads.index(min(loads))
                    queues[s].append([i, task[i]["edge"]])
                    stage[i] = "edge"
                    moved = True
            for q in queues:
                while q and q[0][1] <= 0:
                    i = q.pop(0)[0]
                    stage[i], rem[i] = "down", task[i]["down_bits"]
                    moved = True
            for i in range(n):
                if stage[i] == "down" and rem[i] <= 1e-6:
                    finish(i, k1)
                    moved = True
        if k1 % ch_every == 0:
            se_up, se_down = refresh_channel(k1)
    return sorted((i, x, y, s * dt_ms, (e - s) * dt_ms) for i, x, y, s, e in out)


@pytest.mark.parametrize("step_ms", [1.0, 0.5])
def test_the_engine_equals_a_naive_stepper(step_ms):
    # 7 vehicles on 2 servers, random y (one with x = 0), channels that change every 50 ms: every task's start
    # and latency as the literal stepper has them
    rows = {0: [(3.3, 6011, 41.7, 377)], 1: [(21.9, 2903, 17.1, 377)], 2: [(33.1, 1777, 9.9, 377)],
            3: [(40.7, 97, 2.3, 377)], 4: [(47.9, 111, 1.1, 377)]}
    n = 7
    config = SimConfig(vehicles=n, servers=2, uplink_bandwidth_mhz=0.05, downlink_bandwidth_mhz=0.2, seconds=3.0,
                       step_ms=step_ms, decision_interval_s=0.25, channel_interval_ms=50.0)
    se_up = 1.0 + 0.37 * np.arange(n)
    se_down = 2.9 - 0.21 * np.arange(n)

    class RoWithOneLocal(RandomOffloadingPolicy):
        def decide(self, reports, now_s):
            out = super().decide(reports, now_s)
            out["v3"] = type(out["v3"])(0, 3)
            return out

    mob = StillMobility([[float(i), 0.0] for i in range(n)])
    s = Simulation(config, make_profile(rows), RoWithOneLocal(seed=5), FixedChannel(se_up, se_down, 0.6), mob)
    s.advance()
    got = sorted((int(r["vehicle"]), int(r["x"]), int(r["y"]), float(r["start_ms"]), float(r["latency_ms"]))
                 for r in s.result().tasks)
    want = naive_run(config, make_profile(rows), RoWithOneLocal(seed=5), FixedChannel(se_up, se_down, 0.6), mob)
    assert len(want) > 100
    assert got == want
    assert s.macro_steps < config.seconds * 1000 / step_ms / 3  # most steps change nothing and are skipped


def test_coverage_is_the_scheduled_union_over_the_whole():
    pos = np.array([[0.0, 0.0], [1000.0, 0.0], [2000.0, 0.0]])  # apart: the ratio of the areas scheduled
    r = np.array([10.0, 10.0, 20.0])
    assert coverage_ratio(pos, r, np.array([True, False, True])) == pytest.approx(500 / 600, abs=1e-12)
    # two equal circles a radius apart: the lens is (2 pi / 3 - sqrt(3) / 2) r^2 of each
    lens = 2 * math.pi / 3 - math.sqrt(3) / 2
    ratio = coverage_ratio(np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([1.0, 1.0]), np.array([True, False]))
    assert ratio == pytest.approx(math.pi / (2 * math.pi - lens), rel=1e-12)
    assert coverage_ratio(pos, r, np.array([True] * 3)) == 1.0
    assert coverage_ratio(pos, r, np.array([False] * 3)) == 0.0


def test_coverage_slots_and_beta_fraction():
    policy = PerVehicle([(1, 3), (1, 3), (0, 3)])  # 3 apart, equal radii: 2/3 covered
    s = sim(n=3, servers=3, policy=policy, seconds=2.0, positions=[[0, 0], [500, 0], [1000, 0]], beta=0.6)
    s.advance()
    cov = s.result().summary()["coverage"]
    assert cov["slots"] == 3  # t = 0, 1, 2 s
    assert cov["mean"] == pytest.approx(2 / 3, abs=1e-4) and cov["fraction_at_or_above_beta"] == 1.0


def test_configuration_errors_name_the_key():
    from livemap.config import ConfigError, validate_config

    with pytest.raises(ConfigError, match="radius_m: 2 radii for 3 vehicles"):
        validate_config(SimConfig, {"vehicles": 3, "radius_m": [1.0, 2.0]}, "sim.yaml")
    with pytest.raises(ConfigError, match="unknown key 'bandwidth'"):
        validate_config(SimConfig, {"bandwidth": 1.0}, "sim.yaml")
    with pytest.raises(ConfigError, match="channel_interval_ms: shorter than one step"):
        validate_config(SimConfig, {"step_ms": 10.0, "channel_interval_ms": 5.0}, "sim.yaml")
    with pytest.raises(ConfigError, match="channel.bandwidth_mhz: set uplink_bandwidth_mhz"):
        validate_config(SimConfig, {"channel": {"bandwidth_mhz": 5.0}}, "sim.yaml")
    with pytest.raises(ConfigError, match="unknown key 'channel.carrier'"):
        validate_config(SimConfig, {"channel": {"carrier": 5.0}}, "sim.yaml")
    assert SimConfig() == Simulation.default_config()
    d = SimConfig()
    assert (d.vehicles, d.servers, d.uplink_bandwidth_mhz, d.downlink_bandwidth_mhz, d.radius_m, d.beta,
            d.step_ms) == (50, 5, 0.1, 0.1, 50.0, 0.8, 1.0)


def test_the_policy_sees_each_vehicles_report():
    class Recording(StaticPolicy):
        def __init__(self):
            super().__init__(1, 3)
            self.seen = []

        def decide(self, reports, now_s):
            self.seen.append((now_s, reports["v0"]))
            return super().decide(reports, now_s)

    policy = Recording()
    s = sim(policy=policy, seconds=0.5, decision_interval_s=0.5, positions=[[3.0, 4.0]])
    s.advance()
    (t0, first), (t1, later) = policy.seen
    assert (t0, first.frames, first.y_last, first.latency_ms_last, first.frames_in_flight) == (0.0, 0, None, None, 0)
    assert first.position_m == (3.0, 4.0) and first.coverage_radius_m == 50.0 and first.channel.rssi_dbm == -70.0
    assert first.hardware.cpu_cores == 4 and first.hardware.cpu_max_mhz == 2000.0
    # tasks of 81 ms end at 81, 162, ..., 486; the seventh is in its uplink at 500 ms (onboard to 497)
    assert (t1, later.frames, later.y_last, later.latency_ms_last, later.frames_in_flight) == (0.5, 6, 3, 81.0, 1)


def test_radii_drawn_per_vehicle_repeat_with_the_seed():
    a = sim(n=4, servers=2, radius_range_m=(25.0, 75.0), seed=9)
    assert np.array_equal(a.radii_m, np.random.default_rng(9).uniform(25.0, 75.0, 4))
    b = sim(n=4, servers=2, radius_m=[10.0, 20.0, 30.0, 40.0])
    assert b.radii_m.tolist() == [10.0, 20.0, 30.0, 40.0]
