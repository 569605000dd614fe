"""The gymnasium Env over the simulator: gymnasium's own checks, and its rewards against the simulation's records."""

from __future__ import annotations

import numpy as np
import pytest

from livemap.control import StaticPolicy
from tests.sim_fakes import FixedChannel, PerVehicle, StillMobility, make_profile
from tools.sim.config import SimConfig
from tools.sim.engine import Simulation
from tools.sim.env import OBSERVATION, OffloadingEnv

ROWS = {y: [(10.0 + 10 * y, 4000 - 700 * y, 30.0 - 5 * y, 300), (12.0 + 10 * y, 4100 - 700 * y, 31.0 - 5 * y, 320)]
        for y in range(5)}


def factory(policy=None):
    def make(config: SimConfig, external_y: bool = False) -> Simulation:
        n = config.vehicles
        return Simulation(config, make_profile(ROWS), policy or StaticPolicy(1, 3),
                          FixedChannel(np.linspace(1.0, 3.0, n), np.full(n, 2.0)),
                          StillMobility([[20.0 * i, 0.0] for i in range(n)]), external_y=external_y)
    return make


def env(policy=None, **config):
    return OffloadingEnv(SimConfig(**{"vehicles": 3, "servers": 2, "seconds": 2.0, **config}), factory(policy))


def test_the_env_passes_gymnasiums_checks():
    from gymnasium.utils.env_checker import check_env

    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # gymnasium's warnings too (e.g. unbounded spaces)
        check_env(env(), skip_render_check=True)


def test_rewards_are_the_finished_tasks_latencies_and_sum_to_the_objective():
    e = env()
    obs, info = e.reset(seed=3)
    assert obs.shape == (len(OBSERVATION),) and info["vehicle"] == "v0"
    assert obs[OBSERVATION.index("uplink_rssi_dbm")] == -70.0 and obs[OBSERVATION.index("edge_servers")] == 2
    assert obs[OBSERVATION.index("connected_vehicles")] == 3 and obs[OBSERVATION.index("y_last")] == -1
    total, steps, truncated = 0.0, 0, False
    rng = np.random.default_rng(0)
    while not truncated:
        obs, reward, terminated, truncated, info = e.step(int(rng.integers(5)))
        assert not terminated
        assert reward == pytest.approx(-sum(ms for _, ms in info["completed"]) / 1000.0)
        total += reward
        steps += 1
    tasks = e.sim.result().tasks
    assert steps == len(tasks) + 3  # every finished task was decided, and the three running at the end
    assert total == pytest.approx(-tasks["latency_ms"].sum() / 1000.0)
    assert set(np.unique(tasks["y"])) == {0, 1, 2, 3, 4}  # the actions taken are the tasks' y


def test_the_action_is_the_next_tasks_y():
    e = env(vehicles=1)
    e.reset(seed=1)
    for _ in range(6):
        e.step(2)
    assert set(e.sim.result().tasks["y"]) == {2}
    with pytest.raises(ValueError, match="partition point"):
        e.step(7)


def test_unscheduled_vehicles_do_not_ask():
    e = env(policy=PerVehicle([(1, 3), (0, 3), (1, 3)]))
    _, info = e.reset(seed=0)
    asked = {info["vehicle"]}
    truncated = False
    while not truncated:
        _, _, _, truncated, info = e.step(4)
        if info["vehicle"]:
            asked.add(info["vehicle"])
    assert asked == {"v0", "v2"}
    assert set(e.sim.result().tasks[e.sim.result().tasks["vehicle"] == 1]["x"]) == {0}
