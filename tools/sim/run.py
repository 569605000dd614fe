"""Building and running simulations from a ``SimConfig`` (``livemap sim``): the profile, the policy, SUMO mobility
and the 3GPP channel put together; sweeps over one parameter to CSV and a plot."""

from __future__ import annotations

import csv
import time
from pathlib import Path

import numpy as np

from livemap.config import ConfigError, validate_config
from livemap.control.policy import build_policy
from tools.sim.config import SimConfig
from tools.sim.engine import Simulation
from tools.sim.profile import load_profile

# `livemap sim sweep --param NAME`: the configuration keys each name sets
SWEEP_PARAMS = {"vehicles": ("vehicles",), "servers": ("servers",),
                "bandwidth-mhz": ("uplink_bandwidth_mhz", "downlink_bandwidth_mhz")}


def sim_policy_config(algo: str, sim_config: SimConfig, policy: Path | None = None):
    """The policy section of the registered algorithm ``algo`` (``livemap.control.POLICIES``) for a simulation at
    ``sim_config``. One with a file (a learned policy, RM's regression) gets ``policy`` (default: its
    configuration's) and the simulation's servers, edge speed, bandwidths and beta as its state's system part;
    the others their defaults (a random one the run's seed, ``build_simulation``)."""
    from pydantic import TypeAdapter, ValidationError

    from livemap.config import PolicyConfig
    from livemap.control import POLICIES

    if algo not in POLICIES:
        raise ConfigError(f"unknown algorithm {algo!r} (one of {', '.join(sorted(POLICIES))})")
    adapter = TypeAdapter(PolicyConfig)
    fields = type(adapter.validate_python({"type": algo})).model_fields
    values: dict = {"type": algo}
    if "edge_servers" in fields:
        values.update(edge_servers=sim_config.servers, uplink_bandwidth_mhz=sim_config.uplink_bandwidth_mhz,
                      downlink_bandwidth_mhz=sim_config.downlink_bandwidth_mhz,
                      edge_speed=1.0 / load_profile(sim_config.profile_path).edge_scale)  # as the Env's state
    if "beta" in fields:
        values["beta"] = sim_config.beta
    if policy is not None:
        if "policy" not in fields:
            with_files = ", ".join(sorted(a for a in POLICIES if has_policy_file(a)))
            raise ConfigError(f"--policy: only for an algorithm with a policy file ({with_files}), not {algo}")
        values["policy"] = policy
    try:
        return adapter.validate_python(values)
    except ValidationError as exc:
        raise ConfigError(f"policy {algo}: {exc.errors()[0]['msg']}") from None


def has_policy_file(algo: str) -> bool:
    """Whether the registered algorithm ``algo`` runs from a file (``--policy``)."""
    from pydantic import TypeAdapter

    from livemap.config import PolicyConfig

    return "policy" in type(TypeAdapter(PolicyConfig).validate_python({"type": algo})).model_fields


def build_simulation(config: SimConfig, *, external_y: bool = False) -> Simulation:
    """The simulation a configuration describes. SUMO runs here, once, for the whole duration (its cost is not
    the simulation's: ``Simulation.wall_s`` counts only the run)."""
    from livemap.channel import Channel
    from tools.sim.mobility import FcdMobility, MobilityError, SumoMobility

    profile = load_profile(config.profile_path)
    policy_config = config.policy
    if "seed" in type(policy_config).model_fields and policy_config.seed is None:
        policy_config = policy_config.model_copy(update={"seed": config.seed})  # a random policy repeats with the run
    policy = build_policy(policy_config)
    m = config.mobility
    try:
        if m.fcd is not None:
            mobility = FcdMobility(m.fcd, n=config.vehicles)
        else:
            mobility = SumoMobility(config.vehicles, config.seconds, config.seed, scenario=m.scenario,
                                    background_vehicles=m.background_vehicles, step_s=m.step_s, warmup_s=m.warmup_s)
    except MobilityError as exc:
        raise ConfigError(f"mobility: {exc}") from None
    if mobility.n < config.vehicles:
        raise ConfigError(f"mobility.fcd: {m.fcd} has {mobility.n} vehicles, the configuration {config.vehicles}")
    # The carrier is the uplink's (its noise and the spread of each transmitter's power); the downlink's SE is
    # computed over the same carrier.
    channel = Channel(config.channel.model_copy(update={"bandwidth_mhz": config.uplink_bandwidth_mhz}),
                      config.vehicles, np.random.default_rng([config.seed, 1]))
    try:
        return Simulation(config, profile, policy, channel, mobility, external_y=external_y,
                          vehicle_ids=list(mobility.vehicle_ids))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def run_config(config: SimConfig, progress: bool = False) -> dict:
    """One run: its summary, with what made it (policy, seed, profile) and the time SUMO took beside it."""
    t0 = time.perf_counter()
    sim = build_simulation(config)
    setup_s = time.perf_counter() - t0
    summary = sim.run(progress=progress).summary()
    summary["setup_s"] = round(setup_s, 3)
    summary["algo"] = config.policy.type
    summary["seed"] = config.seed
    summary["profile"] = str(config.profile_path)
    summary["profile_command"] = sim.profile.command
    summary["config"] = config.model_dump(mode="json")
    return summary


def format_summary(s: dict) -> str:
    lat = s["latency_ms"]
    lines = [f"{s['algo']}: {s['config']['vehicles']} vehicles, {s['config']['servers']} servers, "
             f"{s['config']['uplink_bandwidth_mhz']:g}/{s['config']['downlink_bandwidth_mhz']:g} MHz up/down, "
             f"{s['sim_s']:g} s simulated in {s['wall_s']:.2f} s ({s['speed_x_realtime']}x real time; "
             f"SUMO and setup {s['setup_s']:.1f} s), seed {s['seed']}"]
    if lat:
        c = s["components_ms"]
        lines.append(f"  latency ms: mean {lat['mean']:.1f}  p50 {lat['p50']:.1f}  p95 {lat['p95']:.1f}  "
                     f"p99 {lat['p99']:.1f}  over {s['tasks']} offloaded tasks")
        lines.append(f"  components ms: onboard {c['onboard_ms']:.1f}  uplink {c['uplink_ms']:.1f}  edge queue "
                     f"{c['edge_queue_ms']:.1f}  edge compute {c['edge_compute_ms']:.1f}  downlink "
                     f"{c['downlink_ms']:.1f}")
    else:
        lines.append("  no offloaded task finished")
    u = s["unfinished"]
    if u["tasks"]:
        lines.append(f"  unfinished at the end: {u['tasks']} (running for {u['age_ms_mean']:.0f} ms on average, "
                     f"up to {u['age_ms_max']:.0f}); mean latency at least {s['latency_ms_mean_at_least']:.1f} ms")
    cov = s["coverage"]
    lines.append(f"  coverage: mean {cov['mean']:.3f}  min {cov['min']:.3f}  at or above beta "
                 f"{cov['fraction_at_or_above_beta']:.3f} of {cov['slots']} slots; scheduled {s['scheduled_ratio']:.3f}"
                 f"; local tasks {s['local_tasks']}")
    return "\n".join(lines)


def sweep(base: SimConfig, param: str, values: list[float], algos: list[str], progress: bool = False,
          files: dict[str, Path] | None = None) -> list[dict]:
    """One run per (value, algorithm), everything else as ``base``; each algorithm's policy section as
    ``sim_policy_config`` gives it at that value (``files``: algorithm -> its policy file, else the default)."""
    from tqdm import tqdm

    if param not in SWEEP_PARAMS:
        raise ConfigError(f"--param must be one of {', '.join(SWEEP_PARAMS)}, got {param!r}")
    rows = []
    runs = [(v, a) for v in values for a in algos]
    for value, algo in tqdm(runs, desc=f"sweep {param}", disable=not progress):
        update = {key: (int(value) if key in ("vehicles", "servers") else float(value)) for key in SWEEP_PARAMS[param]}
        data = {**base.model_dump(exclude_unset=True), **update}
        data.pop("policy", None)
        config = validate_config(SimConfig, data, f"--param {param}={value:g}")
        config = config.model_copy(update={"policy": sim_policy_config(algo, config, (files or {}).get(algo))})
        s = run_config(config)
        lat = s["latency_ms"] or {}
        rows.append({"param": param, "value": value, "algo": algo, "seed": base.seed, "tasks": s["tasks"],
                     "latency_mean_ms": lat.get("mean"), "latency_p50_ms": lat.get("p50"),
                     "latency_p95_ms": lat.get("p95"), "latency_p99_ms": lat.get("p99"),
                     "latency_mean_at_least_ms": s["latency_ms_mean_at_least"],
                     "unfinished": s["unfinished"]["tasks"], "coverage_mean": s["coverage"]["mean"],
                     "scheduled_ratio": s["scheduled_ratio"], "sim_s": s["sim_s"], "wall_s": s["wall_s"]})
    return rows


def sweep_title(base: SimConfig, param: str) -> str:
    """What a sweep held fixed."""
    fixed = {"vehicles": f"{base.vehicles} vehicles", "servers": f"{base.servers} servers",
             "bandwidth-mhz": f"{base.uplink_bandwidth_mhz:g}/{base.downlink_bandwidth_mhz:g} MHz up/down"}
    fixed.pop(param)
    return ", ".join([*fixed.values(), f"{base.seconds:g} s simulated", f"seed {base.seed}"])


def write_sweep(rows: list[dict], csv_path: Path, png_path: Path, title: str = "") -> None:
    """The rows as CSV, and mean latency against the swept value per algorithm as a PNG. Where tasks still
    running at the end had run longer than the finished ones took (the finished mean understates), a hollow
    triangle marks the lower bound (``latency_mean_at_least_ms``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    csv_path.parent.mkdir(parents=True, exist_ok=True)
    with csv_path.open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    param = rows[0]["param"]
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    censored = False
    for algo in dict.fromkeys(r["algo"] for r in rows):
        mine = [r for r in rows if r["algo"] == algo]
        done = [r for r in mine if r["latency_mean_ms"] is not None]
        line, = ax.plot([r["value"] for r in done], [r["latency_mean_ms"] for r in done], "o-", label=algo.upper())
        bound = [r for r in mine if r["latency_mean_at_least_ms"] is not None
                 and (r["latency_mean_ms"] is None or r["latency_mean_at_least_ms"] > r["latency_mean_ms"])]
        if bound:
            censored = True
            ax.plot([r["value"] for r in bound], [r["latency_mean_at_least_ms"] for r in bound], "^", ms=8,
                    mfc="none", color=line.get_color())
    values = [r["value"] for r in rows]
    if min(values) > 0 and max(values) / min(values) >= 10:
        ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel({"vehicles": "connected vehicles", "servers": "edge servers",
                   "bandwidth-mhz": "bandwidth (MHz, uplink and downlink each)"}[param])
    ax.set_ylabel("mean latency (ms)")
    ax.grid(True, which="both", alpha=0.3)
    handles, _ = ax.get_legend_handles_labels()
    if censored:
        handles.append(Line2D([], [], marker="^", ms=8, mfc="none", color="grey", ls="none",
                              label="at least (tasks still running)"))
    ax.legend(handles=handles, fontsize=8)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    png_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png_path)
    plt.close(fig)
