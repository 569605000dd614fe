"""A gymnasium ``Env`` over the simulator that exposes one offloading decision at a time (the paper's D-HEAD
inner layer: "the offloading decisions are optimized (if scheduled) locally whenever there is an offloading to
start").

* **When**: a scheduled vehicle's task completes and its next one is to start; the simulation stands still until
  ``step(y)`` answers. The configured policy still decides who is scheduled (``x``; the default schedules every
  vehicle), every ``decision_interval_s``; unscheduled vehicles process locally without asking.
* **Observation** (the paper's state, ``OBSERVATION``): the deciding vehicle's channel (uplink RSSI, uplink and
  downlink spectral efficiency) and hardware (CPU cores and frequency from the profile, its compute speed
  relative to the profile's); the system's: the edge's capability (servers, their speed relative to the
  profile's), the connected (scheduled) and queued (at the edge) vehicles, the total bandwidth; and, as D-HEAD's
  state has them, the vehicle's last ``y`` and last latency.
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

from livemap.partition import PARTITIONS
from tools.sim.config import SimConfig
from tools.sim.engine import Simulation

OBSERVATION = ("uplink_rssi_dbm", "uplink_se_bps_hz", "downlink_se_bps_hz", "cpu_cores", "cpu_max_ghz",
               "vehicle_speed", "edge_servers", "edge_speed", "connected_vehicles", "queued_vehicles",
               "uplink_bandwidth_mhz", "downlink_bandwidth_mhz", "y_last", "latency_last_s")
# bounds wide enough for any configuration SimConfig accepts (y_last -1: none yet)
_LOW = np.array([-300.0] + [0.0] * 11 + [-1.0, 0.0], np.float32)
_HIGH = np.array([100.0, 20.0, 20.0, 4096, 100.0, 1000.0, 1024, 1000.0, 10_000, 10_000, 10_000, 10_000,
                  max(PARTITIONS), 7 * 86_400.0], np.float32)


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
        hw = sim.profile.vehicle_hardware
        cfg = sim.config
        y_last, lat = sim.y_last[i], sim.latency_last_ms[i]
        obs = np.array([sim.rssi_dbm[i], sim.se_up[i], sim.se_down[i], hw.cpu_cores or 0.0,
                        (hw.cpu_max_mhz or 0.0) / 1000.0, 1.0 / sim.profile.vehicle_scale, cfg.servers,
                        1.0 / sim.profile.edge_scale, float(np.count_nonzero(sim.dec_x)), sim.n_edge,
                        cfg.uplink_bandwidth_mhz, cfg.downlink_bandwidth_mhz, -1.0 if y_last is None else y_last,
                        0.0 if lat is None else lat / 1000.0], np.float32)
        obs = np.clip(obs, _LOW, _HIGH)  # an RSSI beyond the bounds is no different to a policy
        self._last_obs = obs
        return obs, {"vehicle": sim.ids[i], "t_s": sim.now * sim.step_s}
