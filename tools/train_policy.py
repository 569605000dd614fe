"""Training the offloading policy (``livemap train-policy``, ``python -m tools.train_policy``): the DQN with
prioritised replay (``models.dqn``) in the simulator's ``OffloadingEnv``, centralised (one agent learns from
every vehicle's decisions), then the greedy policy compared with LP and RO on a seed training never used and
exported as ``models/policy.onnx`` only if it beats both.

* **Transitions** are per vehicle: a vehicle's decision ``(s, y)`` is closed when that vehicle asks again,
  with reward minus the latency (s) of its own offloaded tasks finished in between (the paper's ``-L``) and
  its new state as the next state. A decision still running when an episode ends is closed with minus its
  age so far (a lower bound on its latency) as terminal: a slow ``y`` whose task outlives the episode is not
  left unpunished.
* **Normalisation**: the state mean and std of a random-``y`` rollout before training (its seed is recorded);
  an entry that does not vary there (hardware, servers, bandwidths of one configuration) gets std
  ``max(|mean|, 1)``.
* **Episodes** are seeded from ``--seed`` (the Env draws each episode's simulation seed from it); every
  simulation seed used is written to ``seeds.txt`` and the evaluation refuses one of them.
* **Checkpoints** after every episode (``checkpoint.pt``: the agent, its replay, the curve, the seeds);
  ``--resume RUN`` continues exactly where the run stopped, to ``--episodes`` in all. ``curve.csv`` and
  ``curve.png`` are rewritten after each episode, ``policy.onnx`` every ``--export-every`` episodes.

``models/policy.onnx`` is the policy of (24 episodes of 150 simulated s at the paper's default setting, one torch
thread; 23 minutes on the shared 2-core development machine)::

    nice -n 10 python -m tools.train_policy --out .cache/runs/policy-20261216-b --episodes 24 \
        --episode-seconds 150 --seed 0 --learn-every 4 --dqn epsilon_start=0.3 --dqn epsilon_decay_steps=8000 \
        --dqn learn_start=500 --eval-seed 0 --eval-seconds 300

At seed 0 (300 s; training used none of seed 0's simulations), latency of the offloaded tasks, mean / p95 / p99
ms: HEAD 218.5 / 324 / 389 (18% of the vehicles scheduled, coverage 0.824 on average), LiveMap-Lite 695.2 /
1,127 / 1,366, LP 699.6 / 1,155 / 1,442, RO 29,356 / 148,728 / 257,929.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from livemap.config import ConfigError, load_config, parse_override
from livemap.control.state import STATE_NAMES
from livemap.partition import PARTITIONS
from tools.sim.run import sim_policy_config

CURVE_FIELDS = ("episode", "sim_seed", "decisions", "updates", "epsilon", "loss_mean", "tasks", "latency_ms_mean",
                "latency_ms_p95", "unfinished", "return_s", "y_share", "wall_s")
POLICY_VERSION_PREFIX = "dqn-per"


# models/policy.onnx's training (the command above): its simulation seeds are ``training_sim_seeds(**this)``
SHIPPED_POLICY_TRAINING = {"seed": 0, "episodes": 24}


def training_sim_seeds(seed: int, episodes: int) -> list[int]:
    """The simulation seeds a run with ``--seed seed`` to ``episodes`` uses (its ``seeds.txt``): the normalisation
    rollout's, then each episode's, each drawn by the Env from the seed it is reset with."""
    from gymnasium.utils import seeding

    def env_seed(reset_seed: int) -> int:  # OffloadingEnv.reset: the simulation's seed from its own generator
        return int(seeding.np_random(reset_seed)[0].integers(0, 2**31 - 1))

    norm = np.random.default_rng([seed, 7])
    episode_rng = np.random.default_rng([seed, 11])
    return [env_seed(int(norm.integers(2**31 - 1)))] + [env_seed(int(episode_rng.integers(2**31 - 1)))
                                                         for _ in range(episodes)]


def _agent_config(overrides: list[str], seed: int):
    from dataclasses import fields

    from models.dqn import DqnConfig

    known = {f.name: f for f in fields(DqnConfig)}
    values: dict = {"seed": seed}
    for text in overrides:
        key, value = parse_override(text)
        if key not in known or key == "seed":
            raise ConfigError(f"--dqn {key}: not a DqnConfig key (one of {', '.join(k for k in known if k != 'seed')})")
        if key == "hidden":
            if not isinstance(value, list) or not value or any(type(h) is not int or h < 1 for h in value):
                raise ConfigError(f"--dqn hidden: a list of positive layer widths, got {value!r}")
            value = tuple(value)
        elif not isinstance(value, (int, float)) or isinstance(value, bool) or value < 0:
            raise ConfigError(f"--dqn {key}: a non-negative number, got {value!r}")
        values[key] = value
    return DqnConfig(**values)


def _normalisation(env, seed: int, seconds: float) -> tuple[np.ndarray, np.ndarray, int]:
    """State mean and std over a random-y rollout; returns them and the simulation seed it used."""
    rng = np.random.default_rng([seed, 7])
    short = type(env)(env.config.model_copy(update={"seconds": seconds}), env.make_simulation)
    obs, info = short.reset(seed=int(rng.integers(2**31 - 1)))
    states = [obs]
    truncated = False
    while not truncated and info["vehicle"] is not None:
        obs, _, _, truncated, info = short.step(int(rng.integers(len(PARTITIONS))))
        states.append(obs)
    s = np.asarray(states, np.float64)
    mean, std = s.mean(axis=0), s.std(axis=0)
    flat = std < 1e-6
    std[flat] = np.maximum(np.abs(mean[flat]), 1.0)
    return mean, std, short.sim.config.seed


def run_episode(env, agent, episode_seed: int, learn_every: int = 1) -> dict:
    """One episode: epsilon-greedy decisions, per-vehicle transitions, an update every ``learn_every`` closed
    transitions (0: none)."""
    obs, info = env.reset(seed=episode_seed)
    pending: dict[str, tuple[np.ndarray, int]] = {}
    waited_s: dict[str, float] = defaultdict(float)
    losses, actions = [], np.zeros(len(PARTITIONS), np.int64)
    truncated, closed = False, 0
    t0 = time.perf_counter()
    while not truncated and info["vehicle"] is not None:
        vehicle = info["vehicle"]
        if vehicle in pending:
            s0, a0 = pending.pop(vehicle)
            agent.remember(s0, a0, -waited_s.pop(vehicle, 0.0), obs, False)
            closed += 1
            if learn_every and closed % learn_every == 0:
                loss = agent.learn()
                if loss is not None:
                    losses.append(loss)
        action = agent.act(obs)
        actions[action] += 1
        pending[vehicle] = (obs, action)
        obs, _, _, truncated, info = env.step(action)
        for v, ms in info["completed"]:
            waited_s[v] += ms / 1000.0
    sim = env.sim
    for vehicle, (s0, a0) in pending.items():  # still running: at least its age so far
        i = sim.index[vehicle]
        age_s = (sim.now - sim.t_start[i]) * sim.step_s
        agent.remember(s0, a0, -(waited_s.get(vehicle, 0.0) + age_s), s0, True)
    result = sim.result()
    summary = result.summary()
    lat = summary["latency_ms"] or {}
    return {"sim_seed": sim.config.seed, "decisions": agent.decisions, "updates": agent.updates,
            "epsilon": round(agent.epsilon, 4), "loss_mean": round(float(np.mean(losses)), 5) if losses else None,
            "tasks": summary["tasks"], "latency_ms_mean": lat.get("mean"), "latency_ms_p95": lat.get("p95"),
            "unfinished": summary["unfinished"]["tasks"],
            "return_s": round(-float(result.tasks["latency_ms"][result.tasks["x"] == 1].sum()) / 1000.0, 3),
            "y_share": " ".join(f"{c / max(actions.sum(), 1):.3f}" for c in actions),
            "wall_s": round(time.perf_counter() - t0, 1)}


def evaluate_greedy(config, choose) -> dict:
    """A run of the Env at ``config`` (its seed as the simulation seed) with ``choose(state) -> y`` at every
    offloading start: the simulation's summary."""
    from tools.sim.env import OffloadingEnv
    from tools.sim.run import build_simulation

    seed = config.seed

    def make(cfg, external_y=False):  # the evaluation seed itself, not one drawn from it
        return build_simulation(cfg.model_copy(update={"seed": seed}), external_y=external_y)

    env = OffloadingEnv(config, make)
    obs, info = env.reset(seed=0)
    truncated = False
    while not truncated and info["vehicle"] is not None:
        obs, _, _, truncated, info = env.step(choose(obs))
    return env.sim.result().summary()


def write_curve(rows: list[dict], run: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with (run / "curve.csv").open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=list(CURVE_FIELDS))
        writer.writeheader()
        writer.writerows(rows)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8), dpi=110)
    ep = [r["episode"] for r in rows]
    a1.plot(ep, [r["latency_ms_mean"] if r["latency_ms_mean"] is not None else math.nan for r in rows], "o-",
            label="mean")
    a1.plot(ep, [r["latency_ms_p95"] if r["latency_ms_p95"] is not None else math.nan for r in rows], "s--",
            label="p95")
    a1.set_yscale("log")
    a1.set_xlabel("episode")
    a1.set_ylabel("offloaded task latency (ms)")
    a1.grid(True, which="both", alpha=0.3)
    a1.legend(fontsize=8)
    a2.plot(ep, [r["loss_mean"] if r["loss_mean"] is not None else math.nan for r in rows], "o-")
    a2.set_xlabel("episode")
    a2.set_ylabel("mean TD loss (Huber)")
    a2.set_yscale("log")
    a2.grid(True, which="both", alpha=0.3)
    ax3 = a2.twinx()
    ax3.plot(ep, [r["epsilon"] for r in rows], color="grey", lw=1)
    ax3.set_ylabel("epsilon", color="grey")
    fig.suptitle(f"DQN + PER in OffloadingEnv ({run.name})", fontsize=9)
    fig.tight_layout()
    fig.savefig(run / "curve.png")
    plt.close(fig)


def _sim_config_from(dumped: dict):
    """A ``SimConfig`` from its JSON dump: the channel's carrier is the uplink's, which the dump repeats in
    ``channel.bandwidth_mhz`` and validation refuses to be set."""
    from tools.sim.config import SimConfig

    channel = {k: v for k, v in dumped.get("channel", {}).items() if k != "bandwidth_mhz"}
    return SimConfig.model_validate({**dumped, "channel": channel})


def _save_checkpoint(run: Path, state: dict) -> None:
    import torch

    tmp = run / "checkpoint.pt.tmp-save"
    torch.save(state, tmp)
    tmp.replace(run / "checkpoint.pt")


def train(args: argparse.Namespace) -> dict:
    import torch
    from tqdm import tqdm

    from models.dqn import DqnAgent, DqnConfig, export_policy
    from tools.sim.config import SimConfig
    from tools.sim.env import OffloadingEnv

    torch.set_num_threads(args.threads)
    if args.resume:
        run = Path(args.resume)
        if not (run / "checkpoint.pt").is_file():
            raise ConfigError(f"--resume {run}: no checkpoint.pt there")
        saved = torch.load(run / "checkpoint.pt", weights_only=False)
        settings = saved["settings"]
        sim_config = _sim_config_from(saved["sim_config"])
        agent_config = DqnConfig(**{**saved["agent"]["config"], "hidden": tuple(saved["agent"]["config"]["hidden"])})
    else:
        run = Path(args.out or f".cache/runs/policy-{time.strftime('%Y%m%d-%H%M%S')}")
        if (run / "checkpoint.pt").exists():
            raise ConfigError(f"--out {run}: a run is there already (continue it with --resume {run})")
        sim_config = load_config(args.config, SimConfig, args.set,
                                 values={"seconds": args.episode_seconds} if args.episode_seconds else None)
        agent_config = _agent_config(args.dqn, args.seed)
        run.mkdir(parents=True, exist_ok=True)
        settings = {"seed": args.seed, "norm_seconds": args.norm_seconds, "export_every": args.export_every,
                    "learn_every": args.learn_every,
                    "command": " ".join(sys.argv)}
        saved = None
    env = OffloadingEnv(sim_config)
    if saved is None:
        mean, std, norm_seed = _normalisation(env, args.seed, args.norm_seconds)
        agent = DqnAgent(len(STATE_NAMES), len(PARTITIONS), agent_config, mean, std)
        rows, seeds, episode = [], [norm_seed], 0
        env_rng_state = None
        (run / "settings.json").write_text(json.dumps({**settings, "dqn": agent_config.__dict__ | {
            "hidden": list(agent_config.hidden)}, "sim": sim_config.model_dump(mode="json"),
            "state_names": list(STATE_NAMES)}, indent=1, default=str) + "\n", encoding="utf-8")
    else:
        agent = DqnAgent(len(STATE_NAMES), len(PARTITIONS), agent_config)
        agent.load_state_dict(saved["agent"])
        rows, seeds, episode = saved["curve"], saved["seeds"], saved["episode"]
        env_rng_state = saved["episode_rng"]
    episode_rng = np.random.default_rng([settings["seed"], 11])
    if env_rng_state is not None:
        episode_rng.bit_generator.state = env_rng_state
    bar = tqdm(total=args.episodes, initial=episode, unit="episode", disable=args.no_progress, mininterval=10,
               file=sys.stdout)
    while episode < args.episodes:
        row = {"episode": episode + 1, **run_episode(env, agent, int(episode_rng.integers(2**31 - 1)),
                                                      settings["learn_every"])}
        episode += 1
        rows.append(row)
        seeds.append(row["sim_seed"])
        (run / "seeds.txt").write_text("".join(f"{s}\n" for s in seeds), encoding="utf-8")
        _save_checkpoint(run, {"agent": agent.state_dict(), "curve": rows, "seeds": seeds, "episode": episode,
                               "episode_rng": episode_rng.bit_generator.state, "settings": settings,
                               "sim_config": sim_config.model_dump(mode="json")})
        write_curve(rows, run)
        if episode % settings["export_every"] == 0 or episode == args.episodes:
            export_policy(agent, run / "policy.onnx", state_names=list(STATE_NAMES), action_partitions=list(PARTITIONS),
                          version=f"{POLICY_VERSION_PREFIX}-{run.name}-ep{episode}")
        bar.update(1)
        bar.write(f"episode {episode}: {row['tasks']} tasks, mean {row['latency_ms_mean']} ms, p95 "
                  f"{row['latency_ms_p95']} ms, unfinished {row['unfinished']}, epsilon {row['epsilon']}, loss "
                  f"{row['loss_mean']}, y share {row['y_share']}, {row['wall_s']} s")
    bar.close()
    result = {"run": str(run), "episodes": episode}
    if args.eval_seconds > 0:
        result["evaluation"] = compare(agent, sim_config, seeds, args.eval_seed, args.eval_seconds, run)
        ev = result["evaluation"]
        if ev["beats_lp_and_ro"] and args.export:
            export_policy(agent, args.export, state_names=list(STATE_NAMES), action_partitions=list(PARTITIONS),
                          version=f"{POLICY_VERSION_PREFIX}-{run.name}-ep{episode}")
            result["exported"] = str(args.export)
    return result


def compare(agent, sim_config, used_seeds: list[int], seed: int, seconds: float, run: Path) -> dict:
    """At ``seed``: HEAD with the run's exported policy (``RUN/policy.onnx``, through the ``Policy`` seam as the
    edge runs it), the greedy policy with every vehicle scheduled at every offloading start (LiveMap-Lite, in
    the Env: the condition it was trained in), LP and RO. It beats the baselines if HEAD's mean latency (the
    unfinished counted at their age) is below both."""
    from tools.sim.run import run_config

    if seed in used_seeds:
        raise ConfigError(f"--eval-seed {seed}: training used this simulation seed (seeds.txt)")
    config = sim_config.model_copy(update={"seed": seed, "seconds": seconds})
    out = {"seed": seed, "seconds": seconds, "policy": str(run / "policy.onnx")}
    out["lite"] = evaluate_greedy(config, agent.greedy)
    for algo in ("head", "lp", "ro"):
        out[algo] = run_config(config.model_copy(update={"policy": sim_policy_config(algo, config,
                                                                                      run / "policy.onnx")}))
    keep = ("tasks", "latency_ms", "unfinished", "latency_ms_mean_at_least", "tasks_per_y", "coverage",
            "scheduled_ratio")
    algos = ("head", "lite", "lp", "ro")
    out.update({k: {kk: out[k][kk] for kk in keep} for k in algos})
    mean = {k: out[k]["latency_ms_mean_at_least"] for k in algos}
    out["beats_lp_and_ro"] = bool(mean["head"] is not None and all(
        mean[b] is None or mean["head"] < mean[b] for b in ("lp", "ro")))
    (run / "evaluation.json").write_text(json.dumps(out, indent=1) + "\n", encoding="utf-8")
    for k in algos:
        lat = out[k]["latency_ms"] or {}
        print(f"seed {seed}, {seconds:g} s: {k}: mean {lat.get('mean')} ms, p95 {lat.get('p95')}, p99 "
              f"{lat.get('p99')} over {out[k]['tasks']} tasks; with the unfinished at least "
              f"{out[k]['latency_ms_mean_at_least']} ms; scheduled {out[k]['scheduled_ratio']}, coverage mean "
              f"{out[k]['coverage']['mean']}")
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", help="run folder (default .cache/runs/policy-DATE-TIME)")
    p.add_argument("--resume", metavar="RUN", help="continue the run in this folder (its settings) to --episodes")
    p.add_argument("--episodes", type=int, default=40, help="episodes in all (default 40)")
    p.add_argument("--episode-seconds", type=float, default=120.0, help="simulated seconds per episode (120)")
    p.add_argument("--seed", type=int, default=0, help="training seed (episodes, agent, normalisation)")
    p.add_argument("--config", help="YAML simulator settings for the episodes (tools.sim.config.SimConfig)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a SimConfig override")
    p.add_argument("--dqn", action="append", default=[], metavar="KEY=VALUE",
                   help="a models.dqn.DqnConfig override (default: the paper's settings)")
    p.add_argument("--learn-every", type=int, default=1, help="decisions per DQN update (default 1)")
    p.add_argument("--norm-seconds", type=float, default=30.0, help="the normalisation rollout (simulated s)")
    p.add_argument("--export-every", type=int, default=5, help="episodes between RUN/policy.onnx exports")
    p.add_argument("--eval-seed", type=int, default=0, help="the held-out simulation seed (default 0)")
    p.add_argument("--eval-seconds", type=float, default=300.0, help="simulated seconds of the comparison (0: none)")
    p.add_argument("--export", default="models/policy.onnx",
                   help="written only if the policy beats LP and RO at --eval-seed ('': never)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1: the machine is shared)")
    p.add_argument("--no-progress", action="store_true")


def cmd(args: argparse.Namespace) -> int:
    if args.episodes < 1 or args.episode_seconds <= 0 or args.export_every < 1 or args.threads < 1:
        raise ConfigError("--episodes, --episode-seconds, --export-every and --threads must be positive")
    result = train(args)
    ev = result.get("evaluation")
    if ev is not None:
        print("exported " + result["exported"] if "exported" in result else
              f"not exported: the policy does not beat LP and RO at seed {ev['seed']}" if not ev["beats_lp_and_ro"]
              else "not exported (--export '')")
    return 0


def main(argv: list[str] | None = None) -> int:
    from tools.cli import USER_ERRORS

    p = argparse.ArgumentParser(prog="python -m tools.train_policy", description=__doc__.split("\n\n")[0])
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        return cmd(args)
    except USER_ERRORS as exc:
        print("train-policy: error: " + "; ".join(str(exc).splitlines()), file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
