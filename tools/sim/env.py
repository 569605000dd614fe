"""A gymnasium ``Env`` over the simulator that exposes one offloading decision at a time (the paper's D-HEAD
inner layer: "the offloading decisions are optimized (if scheduled) locally whenever there is an offloading to
start").

* **When**: a scheduled vehicle's task completes and its next one is to start; the simulation stands still until
  ``step(y)`` answers. The configured policy still decides who is scheduled (``x``; the default schedules every
  vehicle), every ``decision_interval_s``; unscheduled vehicles process locally without asking.
* **Observation**: the policy's state, ``livemap.control.state`` (``STATE_NAMES``; the same layout HEAD and
  D-HEAD build from a vehicle's report): the deciding vehicle's uplink RSSI and hardware (from its
  ``VehicleReport``, as ``Simulation.reports()`` gives it); the system's: the edge's servers and speed relative to
  the profile's, the connected (scheduled) vehicles, the queued ones (a frame in flight), the bandwidths; the
  vehicle's last ``y`` and last latency. Hardware the profile lacks (the default profile has no CPU frequency) is 0.
* **Action**: ``y`` (``Discrete(5)``, the partition table's points).
* **Reward**: minus the latencies, in seconds, of the offloaded tasks that completed since the previous decision.
  An episode's return is therefore minus the sum of every finished task's latency, the paper's objective; since a
  vehicle's decision comes when its previous task completes, the reward at a decision is mostly that vehicle's
  own last latency (the paper's ``-L``). ``info["completed"]`` lists each (vehicle, latency_ms) for per-agent
  credit (centralised training of the shared policy); ``info["rewards"]`` names the component.
* **Episode**: ``seconds`` of simulated time; it is truncated there (never terminated).
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from livemap.control.state import STATE_HIGH, STATE_LOW, STATE_NAMES, SystemState, queued_vehicles, state_vector
from livemap.partition import PARTITIONS
from tools.sim.config import SimConfig
from tools.sim.engine import Simulation

OBSERVATION = STATE_NAMES
_LOW, _HIGH = STATE_LOW, STATE_HIGH


class OffloadingEnv(gym.Env):
    """One decision at a time; ``make_simulation(config, external_y=True)`` builds each episode's simulation
    (default: SUMO mobility and the 3GPP channel, ``tools.sim.run.build_simulation``)."""

    metadata = {"render_modes": []}

    @classmethod
    def default_config(cls) -> SimConfig:
        return SimConfig()

    def __init__(self, config: SimConfig | dict | None = None,
                 make_simulation: Callable[..., Simulation] | None = None):
        if make_simulation is None:
            from tools.sim.run import build_simulation as make_simulation
        self.config = config if isinstance(config, SimConfig) else SimConfig.model_validate(config or {})
        self.make_simulation = make_simulation
        self.action_space = spaces.Discrete(len(PARTITIONS))
        self.observation_space = spaces.Box(_LOW, _HIGH, dtype=np.float32)
        self.sim: Simulation | None = None
        self._last_obs = np.zeros(len(OBSERVATION), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        episode_seed = int(self.np_random.integers(0, 2**31 - 1))
        self.sim = self.make_simulation(self.config.model_copy(update={"seed": episode_seed}), external_y=True)
        self.sim.advance()
        obs, info = self._ask()
        return obs, info

    def step(self, action):
        if self.sim is None:
            raise RuntimeError("call reset() before step()")
        if not self.action_space.contains(action):
            raise ValueError(f"action must be a partition point {PARTITIONS}, got {action!r}")
        sim = self.sim
        vehicle = sim.decide_pending(int(action))
        if not sim.pending:
            sim.advance()
        completed = [(sim.ids[i], ms) for i, x, ms in sim.take_completed() if x == 1]
        latency_s = sum(ms for _, ms in completed) / 1000.0
        truncated = sim.now >= sim.end_step
        if truncated or not sim.pending:
            obs, info = self._last_obs, {"vehicle": None, "t_s": sim.now * sim.step_s}
        else:
            obs, info = self._ask()
        info.update(completed=completed, decided=sim.ids[vehicle], rewards={"latency_s": -latency_s})
        return obs, float(-latency_s), False, bool(truncated), info

    def _ask(self) -> tuple[np.ndarray, dict]:
        """The observation of the first vehicle waiting for its ``y``."""
        sim = self.sim
        if not sim.pending:  # no scheduled vehicle at all: nothing to decide until the end
            return self._last_obs, {"vehicle": None, "t_s": sim.now * sim.step_s}
        i = sim.pending[0]
        cfg = sim.config
        reports = sim.reports()
        system = SystemState(edge_servers=cfg.servers, edge_speed=1.0 / sim.profile.edge_scale,
                             connected_vehicles=int(np.count_nonzero(sim.dec_x)),
                             queued_vehicles=queued_vehicles(reports.values()),
                             uplink_bandwidth_mhz=cfg.uplink_bandwidth_mhz,
                             downlink_bandwidth_mhz=cfg.downlink_bandwidth_mhz)
        obs = np.nan_to_num(state_vector(reports[sim.ids[i]], system), nan=0.0)
        obs = np.clip(obs, _LOW, _HIGH)  # an RSSI beyond the bounds is no different to a policy
        self._last_obs = obs
        return obs, {"vehicle": sim.ids[i], "t_s": sim.now * sim.step_s}
