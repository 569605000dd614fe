"""Benchmark: the network simulator's speed, simulated seconds per wall second (and per CPU second), for 50, 500
and 1,000 vehicles at 1 ms steps, side by side in one run. The aim: at least 300 times real time for 50 vehicles
(an hour of 50 vehicles in 12 s).

    .venv/bin/python bench/bench_sim.py [--seconds 60] [--algos lp,ro,eo] [--bandwidth-mhz 0.1] [--json PATH]

Everything but the mobility is the product's: the default profile, the 3GPP UMi channel (``livemap.channel``, one
base station at the origin, refreshed every 100 ms), the policies, coverage every second. The vehicles drive
straight lines at 8 to 15 m/s in a 500 m x 500 m area around the base station (``ArrayMobility``; SUMO's run
happens before a simulation starts and is not its cost, and SUMO's small scenarios have no room for 1,000 cars).
The CPU rate is the one to compare between runs on a shared machine: the wall rate includes the time other
processes held the cores.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from livemap.channel import Channel, ChannelConfig
from livemap.control.policy import build_policy
from tools.sim.config import SimConfig
from tools.sim.engine import Simulation
from tools.sim.mobility import ArrayMobility
from tools.sim.profile import load_profile

AIM_X = 300.0
AREA_M = 500.0


def straight_lines(n: int, seconds: float, seed: int) -> ArrayMobility:
    """Vehicles crossing the area at constant velocity, wrapping around its edges."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, seconds + 0.1, 0.1)
    start = rng.uniform(-AREA_M / 2, AREA_M / 2, (n, 2))
    angle = rng.uniform(0, 2 * np.pi, n)
    speed = rng.uniform(8.0, 15.0, n)
    v = np.stack([np.cos(angle), np.sin(angle)], axis=1) * speed[:, None]
    pos = (start[None] + t[:, None, None] * v[None] + AREA_M / 2) % AREA_M - AREA_M / 2
    return ArrayMobility(t, pos)


def run(n: int, algo: str, seconds: float, bandwidth_mhz: float, seed: int) -> dict:
    config = SimConfig(vehicles=n, seconds=seconds, seed=seed, uplink_bandwidth_mhz=bandwidth_mhz,
                       downlink_bandwidth_mhz=bandwidth_mhz, policy={"type": algo})
    policy_config = config.policy.model_copy(update={"seed": seed}) if algo == "ro" else config.policy
    channel = Channel(ChannelConfig(bandwidth_mhz=bandwidth_mhz), n, np.random.default_rng(seed))
    sim = Simulation(config, load_profile(config.profile_path), build_policy(policy_config), channel,
                     straight_lines(n, seconds, seed))
    cpu0 = time.process_time()
    s = sim.run().summary()
    cpu_s = time.process_time() - cpu0
    return {"vehicles": n, "algo": algo, "sim_s": s["sim_s"], "wall_s": s["wall_s"], "cpu_s": round(cpu_s, 3),
            "x_wall": round(s["sim_s"] / s["wall_s"], 1), "x_cpu": round(s["sim_s"] / cpu_s, 1),
            "tasks": s["tasks"], "macro_steps": s["macro_steps"],
            "latency_ms_mean": s["latency_ms"]["mean"] if s["latency_ms"] else None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--algos", default="lp,ro,eo")
    parser.add_argument("--bandwidth-mhz", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    rows = []
    print(f"{args.seconds:g} simulated s at 1 ms steps, {args.bandwidth_mhz:g} MHz up and down, 5 servers")
    print(f"{'algo':>4} {'vehicles':>8} {'x real time (wall)':>18} {'x (CPU)':>8} {'tasks':>7} {'changes':>8} "
          f"{'mean latency ms':>15}")
    for algo in args.algos.split(","):
        for n in (50, 500, 1000):
            r = run(n, algo, args.seconds, args.bandwidth_mhz, args.seed)
            rows.append(r)
            lat = "n/a" if r["latency_ms_mean"] is None else f"{r['latency_ms_mean']:.0f}"
            print(f"{algo:>4} {n:>8} {r['x_wall']:>18.1f} {r['x_cpu']:>8.1f} {r['tasks']:>7} {r['macro_steps']:>8} "
                  f"{lat:>15}", flush=True)
    for algo in args.algos.split(","):
        mine = {r["vehicles"]: r for r in rows if r["algo"] == algo}
        print(f"{algo}: CPU time per simulated second grows x{mine[50]['x_cpu'] / mine[500]['x_cpu']:.1f} from 50 to "
              f"500 vehicles and x{mine[50]['x_cpu'] / mine[1000]['x_cpu']:.1f} to 1,000; 50 vehicles "
              f"{'meet' if mine[50]['x_cpu'] >= AIM_X else 'miss'} the {AIM_X:g}x aim on CPU time")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
