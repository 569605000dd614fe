"""Fitting RM's latency regression (``livemap sim fit-rm``; the model: ``livemap.control.rm``).

* **Data**: episodes of the simulator's ``OffloadingEnv`` (every vehicle scheduled) on training seeds drawn
  from ``--seed`` (recorded in the file; ``livemap sim evaluate`` refuses them). At each offloading start the
  vehicle's state (``livemap.control.state``) and a ``y`` drawn from the episode's distribution
  (``episode_y_probabilities``: episode k mostly ``y`` = k mod 5, any ``y`` now and then), so that the states of
  a link saturated by raw frames and those of a fleet at ``y`` = 3 or 4, where RM itself runs, are both in the
  data, with every ``y`` tried in each. A sample is that state, that ``y`` and the task's latency; a task still
  running when its episode ends counts at its age (a lower bound, rather than leaving the slowest out).
* **Model**: ``StandardScaler``, ``PolynomialFeatures(degree)`` and ``Ridge(alpha)`` in a scikit-learn
  ``Pipeline``, on the log of the latency by default (latencies span 0.1 s to minutes; a fit of the latency
  itself is dominated by the saturated episodes' minutes and ranks the fast ``y`` badly). The last episode is
  held out to report the fit's quality, then the model is refitted on all of them.

``models/rm.json`` is the result of (about two minutes on the shared 2-core machine)::

    nice -n 10 python -m tools.cli sim fit-rm --out models/rm.json --seed 0 --episodes 8 --seconds 120
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from livemap.control.rm import LatencyRegression, design, regression_document
from livemap.control.state import STATE_NAMES
from livemap.partition import PARTITIONS
from tools.sim.config import SimConfig

EPSILON_MAX = 0.1


def training_seeds(seed: int, episodes: int) -> list[int]:
    """The simulation seeds of the data collection."""
    return [int(s) for s in np.random.default_rng([seed, 13]).integers(2**31 - 1, size=episodes)]


def episode_y_probabilities(episode: int, rng: np.random.Generator) -> np.ndarray:
    """Episode ``episode``'s distribution over the partition points: ``y`` = ``episode`` mod 5 with probability
    ``1 - epsilon``, the rest spread evenly, ``epsilon`` uniform in [0, ``EPSILON_MAX``]."""
    base, epsilon = episode % len(PARTITIONS), float(rng.uniform(0.0, EPSILON_MAX))
    p = np.full(len(PARTITIONS), epsilon / len(PARTITIONS))
    p[base] += 1.0 - epsilon
    return p


def collect_episode(config: SimConfig, episode: int, rng: np.random.Generator, make_simulation=None) -> dict:
    """Episode ``episode`` at ``config`` (its seed the simulation's): states (N, state), ys (N,), latency_ms (N,)."""
    from tools.sim.env import OffloadingEnv

    if make_simulation is None:
        from tools.sim.run import build_simulation as make_simulation
    seed = config.seed

    def make(cfg, external_y=False):  # this seed itself, not one the Env draws from it
        return make_simulation(cfg.model_copy(update={"seed": seed}), external_y=external_y)

    p = episode_y_probabilities(episode, rng)
    env = OffloadingEnv(config, make)
    obs, info = env.reset(seed=0)
    pending: dict[str, tuple[np.ndarray, int]] = {}
    states, ys, latency = [], [], []
    truncated = False
    while not truncated and info["vehicle"] is not None:
        y = int(rng.choice(PARTITIONS, p=p))
        pending[info["vehicle"]] = (obs, y)
        obs, _, _, truncated, info = env.step(y)
        for vehicle, ms in info["completed"]:  # a vehicle's one task: the one decided last for it
            s0, y0 = pending.pop(vehicle)
            states.append(s0), ys.append(y0), latency.append(ms)
    sim = env.sim
    for vehicle, (s0, y0) in pending.items():  # still running: at its age so far
        i = sim.index[vehicle]
        states.append(s0), ys.append(y0), latency.append((sim.now - sim.t_start[i]) * sim.step_ms)
    return {"states": np.asarray(states, np.float64).reshape(-1, len(STATE_NAMES)),
            "ys": np.asarray(ys, np.float64), "latency_ms": np.maximum(np.asarray(latency, np.float64), 1e-3),
            "y_probabilities": [round(float(v), 4) for v in p], "seed": seed}


def fit_pipeline(features: np.ndarray, target: np.ndarray, degree: int = 2, alpha: float = 1.0):
    """The scikit-learn pipeline fitted on (N, features) -> (N,)."""
    from sklearn.linear_model import Ridge
    from sklearn.pipeline import Pipeline
    from sklearn.preprocessing import PolynomialFeatures, StandardScaler

    pipeline = Pipeline([("scale", StandardScaler()), ("poly", PolynomialFeatures(degree, include_bias=False)),
                         ("linear", Ridge(alpha=alpha))])
    return pipeline.fit(features, target)


def pipeline_document(pipeline, target: str, version: str, training: dict) -> dict:
    """The numbers of a fitted ``fit_pipeline`` as ``livemap.control.rm``'s JSON document."""
    scale, poly, linear = (pipeline.named_steps[k] for k in ("scale", "poly", "linear"))
    return regression_document(scale.mean_, scale.scale_, poly.powers_, linear.coef_, float(linear.intercept_),
                               target, version, training)


def _to_target(latency_ms: np.ndarray, target: str) -> np.ndarray:
    return np.log(latency_ms) if target == "log_latency_ms" else latency_ms


def fit_rm(config: SimConfig, seed: int = 0, episodes: int = 8, degree: int = 2, alpha: float = 1.0,
           target: str = "log_latency_ms", progress: bool = False, command: str = "") -> dict:
    """Collect ``episodes`` at ``config`` (``seconds`` each) and fit; returns the document."""
    from tqdm import tqdm

    if episodes < 2:
        raise ValueError("fit-rm needs at least 2 episodes (the last is held out to measure the fit)")
    rng = np.random.default_rng([seed, 17])
    seeds = training_seeds(seed, episodes)
    t0 = time.perf_counter()
    data = [collect_episode(config.model_copy(update={"seed": s}), k, rng)
            for k, s in enumerate(tqdm(seeds, desc="fit-rm episodes", unit="episode", disable=not progress))]
    collect_s = time.perf_counter() - t0

    def stack(part):
        return (np.vstack([d["states"] for d in part]), np.concatenate([d["ys"] for d in part]).astype(int),
                np.concatenate([d["latency_ms"] for d in part]))

    s_fit, y_fit, lat_fit = stack(data[:-1])
    s_held, y_held, lat_held = stack(data[-1:])
    held = LatencyRegression(pipeline_document(fit_pipeline(design(s_fit, y_fit), _to_target(lat_fit, target),
                                                            degree, alpha), target, "held-out", {}))
    predicted = held.predict_ms(s_held, y_held)
    log_error = np.log(np.maximum(predicted, 1e-3)) - np.log(lat_held)
    s_all, y_all, lat_all = stack(data)
    pipeline = fit_pipeline(design(s_all, y_all), _to_target(lat_all, target), degree, alpha)
    training = {"seeds": seeds, "seed": seed, "episodes": episodes, "episode_seconds": config.seconds,
                "degree": degree, "alpha": alpha, "samples": int(len(lat_all)),
                "y_probabilities": [d["y_probabilities"] for d in data],
                "held_out": {"seed": seeds[-1], "samples": int(len(lat_held)),
                             "median_abs_log_error": round(float(np.median(np.abs(log_error))), 4),
                             "r2_log": round(float(1.0 - np.sum(log_error ** 2)
                                                   / np.sum((np.log(lat_held) - np.log(lat_held).mean()) ** 2)), 4)},
                "collect_s": round(collect_s, 1), "command": command,
                "sim": config.model_dump(mode="json", exclude={"seed"})}
    return pipeline_document(pipeline, target, f"rm-poly{degree}-seed{seed}-ep{episodes}", training)


def write_document(document: dict, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp-save")
    tmp.write_text(json.dumps(document, indent=None, separators=(",", ":")) + "\n", encoding="utf-8")
    tmp.replace(path)


def command_line() -> str:
    return " ".join(["livemap", *sys.argv[1:]])
