"""The control-plane figures of the paper's evaluation ("Control Plane Performance" and figure (c) of "Data Plane
Performance"), each from simulator runs (``tools.sim.run``) at the paper's default setting (50 vehicles, 5
servers, 0.1 MHz, 50 m, beta 0.8) unless the figure varies it:

* ``latency-cdf``: the latency CDF of the offloaded tasks per algorithm;
* ``vs-vehicles``, ``vs-bandwidth``, ``vs-servers``: mean latency against one parameter per algorithm
  (``tools.sim.run.sweep``, its CSV and plot);
* ``coverage-time``: HEAD's instant coverage per slot over time, beta marked;
* ``coverage-dist``: the same for D-HEAD with each vehicle's radius drawn from 25-75 m;
* ``fulfilment``: per scheduling algorithm, the share of slots at or above beta and the mean coverage, with
  50 m radii and with 25-75 m;
* ``data-plane``: LiveMap (HEAD on the LiveMap data plane's profile) against HEAD and LP on the paper's
  baseline data plane (ORB features, brute-force matching), as latency CDFs (``profiles/``).

The algorithms are the paper's (``LABELS``) and ``head-strict``, each run only if ``livemap.control.POLICIES``
registers it (otherwise one line says it is skipped). A learned one gets its policy file and the run's servers,
bandwidths and beta as the simulator's command does (``tools.train_policy.sim_policy_config``).
"""

from __future__ import annotations

import csv
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from livemap.config import ConfigError, validate_config
from tools.sim.config import SimConfig

# The paper's names ("Comparison Algorithms"); head-strict goes beyond it (coverage at every instant).
LABELS = {"head": "LiveMap (HEAD)", "dhead": "LiveMap-Dist (D-HEAD)", "head-strict": "HEAD-strict",
          "lite": "LiveMap-Lite", "rm": "RM", "lp": "LP", "ro": "RO", "eo": "EO"}
LATENCY_ALGOS = ("head", "dhead", "head-strict", "lite", "rm", "lp", "ro", "eo")
COVERAGE_ALGOS = ("head", "dhead", "head-strict")  # the ones that schedule: the rest cover everything
RANDOM_RADII_M = (25.0, 75.0)  # the paper's "random coverage ranges of vehicles between 25m to 75m radius"

PROFILES = Path(__file__).parent / "profiles"
LIVEMAP_PROFILE = PROFILES / "livemap-vae.yaml"  # measured beside the baseline's, on the same trace (README)
BASELINE_PROFILE = PROFILES / "baseline-orb.yaml"
# What the paper reports for figure (c): LiveMap's mean latency below HEAD's and LP's on the baseline
PAPER_DATA_PLANE_REDUCTION = {"head": 0.201, "lp": 0.341}


@dataclass(frozen=True)
class Scale:
    """How big the runs are: simulated seconds, the swept values and what every run sets besides."""

    name: str
    seconds: float
    vehicles: tuple[int, ...]
    bandwidths_mhz: tuple[float, ...]
    servers: tuple[int, ...]
    base: dict = field(default_factory=dict)  # SimConfig keys every run sets (a smaller fleet, for --quick)
    algo_seconds: dict = field(default_factory=dict)  # shorter runs for the algorithms that cost the most


# Every algorithm runs as long: D-HEAD prunes its fleet estimate once per decision (livemap.control.dhead), as
# HEAD does, and costs about what HEAD costs.
FULL = Scale("full", 300.0, (20, 35, 50, 75, 100), (0.05, 0.1, 0.2, 0.5, 1.0), (1, 2, 3, 5, 8))
QUICK = Scale("quick", 10.0, (8, 15), (0.1, 0.5), (1, 5), {"vehicles": 15, "mobility": {"warmup_s": 10.0}})


@dataclass
class Context:
    scale: Scale
    out: Path
    seed: int = 0  # the mobility seed: models/policy.onnx's training used none of seed 0's simulations
    policy: Path | None = None  # the learned algorithms' file (default models/policy.onnx)
    log: Callable[[str], None] = print
    progress: bool = False
    algos: Sequence[str] | None = None  # only these of each figure's algorithms (None: all)
    cache: dict = field(default_factory=dict)  # one run (and SUMO run) per configuration across `all`


# ------------------------------------------------------------------------------------------------ runs


def base_config(ctx: Context, **changes) -> SimConfig:
    data = {"seconds": ctx.scale.seconds, "seed": ctx.seed, **ctx.scale.base, **changes}
    return validate_config(SimConfig, data, f"experiment ({ctx.scale.name})")


def policy_section(algo: str, config: SimConfig, policy: Path | None = None):
    """``algo``'s policy section for ``config``, as ``livemap sim --algo`` builds it (``sim_policy_config``):
    ``policy`` for the learned ones (RM keeps its own file)."""
    from tools.sim.run import sim_policy_config

    return sim_policy_config(algo, config, policy_file(algo, policy))


def policy_file(algo: str, policy: Path | None) -> Path | None:
    from tools.sim.run import has_policy_file

    return policy if policy is not None and algo != "rm" and has_policy_file(algo) else None


def algo_seconds(ctx: Context, algo: str, seconds: float) -> float:
    return min(seconds, ctx.scale.algo_seconds.get(algo, seconds))


def with_algo(ctx: Context, config: SimConfig, algo: str) -> SimConfig:
    seconds = algo_seconds(ctx, algo, config.seconds)
    if seconds != config.seconds:
        config = validate_config(SimConfig, {**config.model_dump(exclude_unset=True), "seconds": seconds},
                                 f"experiment ({ctx.scale.name}, {algo})")
    return config.model_copy(update={"policy": policy_section(algo, config, ctx.policy)})


def available(ctx: Context, experiment: str, algos: Sequence[str]) -> list[str]:
    """The registered ones among ``algos`` (and among ``ctx.algos``); a line for each unregistered one."""
    from livemap.control import POLICIES

    if ctx.algos is not None:
        algos = [a for a in algos if a in ctx.algos]
    for algo in algos:
        if algo not in POLICIES:
            ctx.log(f"{experiment}: skipping {algo} ({LABELS.get(algo, algo)}): not a registered policy "
                    f"(livemap.control.POLICIES: {', '.join(sorted(POLICIES))})")
    return [a for a in algos if a in POLICIES]


def simulate(ctx: Context, config: SimConfig) -> tuple[dict, np.ndarray]:
    """One run (or the same configuration's earlier one): its summary and the coverage of every slot."""
    from livemap.onnx_model import ModelError
    from tools.sim.run import build_mobility, build_simulation

    key = config.model_dump_json()
    if key not in ctx.cache:
        # the algorithms of one figure drive the same traffic: SUMO runs once for it
        traffic = ("mobility", config.vehicles, config.seconds, config.seed, config.mobility.model_dump_json())
        if traffic not in ctx.cache:
            ctx.cache[traffic] = build_mobility(config)
        try:
            result = build_simulation(config, mobility=ctx.cache[traffic]).run(progress=ctx.progress)
        except ModelError as exc:
            raise ConfigError(f"policy: {exc}") from None
        summary = result.summary()
        summary.update(algo=config.policy.type, seed=config.seed, profile=str(config.profile_path),
                       config=config.model_dump(mode="json"))
        ctx.cache[key] = (summary, result.coverage)
        profile = "" if config.profile is None else f" ({config.profile_path.stem} profile)"
        ctx.log(f"  {summary['algo']}{profile}: {run_line(summary)}")
    return ctx.cache[key]


def latency_stats(s: dict) -> dict:
    """A run's latency columns: the mean with p50, p95 and p99 beside it, and what the unfinished tasks add."""
    lat = s["latency_ms"] or {}
    return {"tasks": s["tasks"], "latency_mean_ms": lat.get("mean"), "latency_p50_ms": lat.get("p50"),
            "latency_p95_ms": lat.get("p95"), "latency_p99_ms": lat.get("p99"),
            "unfinished": s["unfinished"]["tasks"], "latency_mean_at_least_ms": s["latency_ms_mean_at_least"]}


def run_line(s: dict) -> str:
    lat = s["latency_ms"]
    text = (f"mean {lat['mean']:.1f} ms, p95 {lat['p95']:.1f}, p99 {lat['p99']:.1f} over {s['tasks']} tasks"
            if lat else "no offloaded task finished")
    if s["unfinished"]["tasks"]:
        text += f" ({s['unfinished']['tasks']} unfinished: mean at least {s['latency_ms_mean_at_least']:.1f} ms)"
    cov = s["coverage"]
    return (f"{text}; coverage mean {cov['mean']:.3f}, >= beta in {cov['fraction_at_or_above_beta']:.3f} of "
            f"{cov['slots']} slots; scheduled {s['scheduled_ratio']:.3f}; {s['wall_s']:.1f} s")


def setting(config: SimConfig) -> str:
    radii = (f"radii {config.radius_range_m[0]:g}-{config.radius_range_m[1]:g} m" if config.radius_range_m
             else f"{config.radius_m:g} m")
    return (f"{config.vehicles} vehicles, {config.servers} servers, {config.uplink_bandwidth_mhz:g} MHz, {radii}, "
            f"beta {config.beta:g}, {config.seconds:g} s, seed {config.seed}")


# --------------------------------------------------------------------------------------------- writing


def write_csv(rows: list[dict], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    _pyplot().close(fig)


def cdf_rows(runs: list[tuple[str, str, dict]], extra: Callable[[str, dict], dict] | None = None) -> list[dict]:
    """``(key, label, summary)`` per run -> one row per point of its latency CDF (the summary's 101 quantiles),
    the run's mean, p95 and p99 beside each."""
    rows = []
    for key, label, s in runs:
        head = {"algo": key, "label": label, **(extra(key, s) if extra else {})}
        stats = latency_stats(s)
        # a run with no finished task (EO's raw frames at 0.1 MHz, in a short run) keeps one empty row
        for latency_ms, p in s["latency_cdf"] or [(None, None)]:
            rows.append({**head, "cumulative_probability": p, "latency_ms": latency_ms, **stats})
    return rows


def plot_cdf(runs: list[tuple[str, str, dict]], path: Path, title: str) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    for _, label, s in runs:
        if not s["latency_cdf"]:  # named in the legend all the same
            ax.plot([], [], " ", label=f"{label}: none finished ({s['unfinished']['tasks']} still running)")
            continue
        lat, p = np.asarray(s["latency_cdf"]).T
        text = f"{label}: mean {s['latency_ms']['mean']:.0f} ms"
        if s["unfinished"]["tasks"]:
            text += f" ({s['unfinished']['tasks']} unfinished)"
        ax.step(lat, p, where="post", label=text)
    ax.set_xscale("log")
    ax.set_xlabel("latency of an offloaded task (ms)")
    ax.set_ylabel("cumulative probability")
    ax.set_ylim(0.0, 1.02)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=8)
    _save(fig, path)


# ----------------------------------------------------------------------------------------- experiments


def latency_cdf(ctx: Context, name: str) -> dict:
    config = base_config(ctx)
    runs = [(a, LABELS[a], simulate(ctx, with_algo(ctx, config, a))[0])
            for a in available(ctx, name, LATENCY_ALGOS)]
    if not runs:
        return None
    write_csv(cdf_rows(runs), ctx.out / f"{name}.csv")
    plot_cdf(runs, ctx.out / f"{name}.png", f"latency CDF: {setting(config)}")
    return {"runs": [s for _, _, s in runs]}


SWEEPS = {"vs-vehicles": ("vehicles", "vehicles"), "vs-bandwidth": ("bandwidth-mhz", "bandwidths_mhz"),
          "vs-servers": ("servers", "servers")}


def versus(ctx: Context, name: str) -> dict:
    """Mean latency against one parameter: ``tools.sim.run.sweep`` and its writer."""
    from livemap.onnx_model import ModelError
    from tools.sim.run import sweep, sweep_title, write_sweep

    param, values_key = SWEEPS[name]
    config = base_config(ctx)
    algos = available(ctx, name, LATENCY_ALGOS)
    if not algos:
        return None
    values = [float(v) for v in getattr(ctx.scale, values_key)]
    by_seconds: dict[float, list[str]] = {}  # one sweep per run length (Scale.algo_seconds)
    for algo in algos:
        by_seconds.setdefault(algo_seconds(ctx, algo, config.seconds), []).append(algo)
    rows = []
    try:
        for seconds, group in by_seconds.items():
            files = {a: policy_file(a, ctx.policy) for a in group if policy_file(a, ctx.policy) is not None}
            rows += sweep(base_config(ctx, seconds=seconds), param, values, group, progress=ctx.progress,
                          files=files)
    except ModelError as exc:
        raise ConfigError(f"policy: {exc}") from None
    rows.sort(key=lambda r: (values.index(r["value"]), algos.index(r["algo"])))
    for r in rows:
        mean = "n/a" if r["latency_mean_ms"] is None else f"{r['latency_mean_ms']:.1f}"
        p95 = "n/a" if r["latency_p95_ms"] is None else f"{r['latency_p95_ms']:.1f}"
        p99 = "n/a" if r["latency_p99_ms"] is None else f"{r['latency_p99_ms']:.1f}"
        ctx.log(f"  {param}={r['value']:g} {r['algo']}: mean {mean} ms, p95 {p95}, p99 {p99} over {r['tasks']} "
                f"tasks ({r['unfinished']} unfinished); {r['wall_s']:.1f} s")
    write_sweep(rows, ctx.out / f"{name}.csv", ctx.out / f"{name}.png", title=sweep_title(config, param))
    return {"rows": rows}


def coverage_rows(algo: str, coverage: np.ndarray, config: SimConfig) -> list[dict]:
    return [{"algo": algo, "t_s": round(k * config.coverage_interval_s, 6), "coverage": round(float(c), 6),
             "beta": config.beta, "at_or_above_beta": int(c >= config.beta - 1e-12)}
            for k, c in enumerate(coverage)]


def coverage_over_time(ctx: Context, name: str) -> dict:
    algo, changes = {"coverage-time": ("head", {}),
                     "coverage-dist": ("dhead", {"radius_range_m": RANDOM_RADII_M})}[name]
    if not available(ctx, name, [algo]):
        return None
    config = with_algo(ctx, base_config(ctx, **changes), algo)
    s, coverage = simulate(ctx, config)
    write_csv(coverage_rows(algo, coverage, config), ctx.out / f"{name}.csv")
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 3.8), dpi=120)
    t = np.arange(len(coverage)) * config.coverage_interval_s
    ax.plot(t, coverage, "-", lw=1.0, label="instant coverage")
    ax.axhline(config.beta, color="red", ls="--", lw=1.0, label=f"beta = {config.beta:g}")
    cov = s["coverage"]
    ax.axhline(cov["mean"], color="grey", ls=":", lw=1.0, label=f"mean {cov['mean']:.3f}")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("scheduled union / union of all")
    ax.set_ylim(0.0, 1.05)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title(f"{LABELS[algo]}: min {cov['min']:.3f}, >= beta in {cov['fraction_at_or_above_beta']:.1%} of "
                 f"slots, {s['scheduled_ratio']:.1%} scheduled\n{setting(config)}", fontsize=8)
    _save(fig, ctx.out / f"{name}.png")
    return {"runs": [s]}


def fulfilment(ctx: Context, name: str) -> dict:
    """Each scheduling algorithm with equal radii and with random ones."""
    radii = {"50 m": {}, f"{RANDOM_RADII_M[0]:g}-{RANDOM_RADII_M[1]:g} m": {"radius_range_m": RANDOM_RADII_M}}
    algos = available(ctx, name, COVERAGE_ALGOS)
    rows, runs = [], []
    for radii_name, changes in radii.items():
        config = base_config(ctx, **changes)
        for algo in algos:
            s, coverage = simulate(ctx, with_algo(ctx, config, algo))
            runs.append(s)
            # coverage's tail is its low end: the 5th and 1st percentiles sit beside its mean
            rows.append({"algo": algo, "label": LABELS[algo], "radii": radii_name, "beta": config.beta,
                         "slots": len(coverage), "fraction_at_or_above_beta": s["coverage"]["fraction_at_or_above_beta"],
                         "coverage_mean": round(float(coverage.mean()), 4),
                         "coverage_p5": round(float(np.percentile(coverage, 5)), 4),
                         "coverage_p1": round(float(np.percentile(coverage, 1)), 4),
                         "coverage_min": round(float(coverage.min()), 4), "scheduled_ratio": s["scheduled_ratio"],
                         **latency_stats(s)})
    if not rows:
        return None
    write_csv(rows, ctx.out / f"{name}.csv")
    plt = _pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(8.4, 3.8), dpi=120)
    width = 0.8 / len(radii)
    x = np.arange(len(algos))
    for k, radii_name in enumerate(radii):
        mine = [next(r for r in rows if r["algo"] == a and r["radii"] == radii_name) for a in algos]
        pos = x + (k - (len(radii) - 1) / 2) * width
        left.bar(pos, [r["fraction_at_or_above_beta"] for r in mine], width, label=f"radii {radii_name}")
        mean = np.array([r["coverage_mean"] for r in mine])
        low = mean - np.array([r["coverage_p5"] for r in mine])
        right.bar(pos, mean, width, yerr=[low, np.zeros_like(low)], capsize=3, label=f"radii {radii_name}")
    beta = rows[0]["beta"]
    right.axhline(beta, color="red", ls="--", lw=1.0, label=f"beta = {beta:g}")
    for ax, ylabel in ((left, "share of slots at or above beta"), (right, "mean coverage (whisker: p5)")):
        ax.set_xticks(x, [LABELS[a] for a in algos], fontsize=7)
        ax.set_ylim(0.0, 1.05)
        ax.set_ylabel(ylabel)
        ax.grid(True, axis="y", alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    fig.suptitle(f"coverage fulfilment: {setting(base_config(ctx))}", fontsize=8)
    _save(fig, ctx.out / f"{name}.png")
    return {"runs": runs}


def data_plane(ctx: Context, name: str) -> dict:
    """Figure (c): the data plane's effect on latency under the same control plane."""
    for path in (LIVEMAP_PROFILE, BASELINE_PROFILE):
        if not path.is_file():
            raise ConfigError(f"{path}: missing; measure it as {PROFILES / 'README.md'} says")
    cases = [("livemap", "head", LIVEMAP_PROFILE, "LiveMap (HEAD, LiveMap data plane)"),
             ("baseline", "head", BASELINE_PROFILE, "HEAD, baseline data plane (ORB, brute force)"),
             ("baseline", "lp", BASELINE_PROFILE, "LP, baseline data plane (ORB, brute force)")]
    runs = []
    for system, algo, profile, label in cases:
        if not available(ctx, name, [algo]):
            continue
        config = with_algo(ctx, base_config(ctx, profile=str(profile)), algo)
        runs.append((f"{system}-{algo}", label, simulate(ctx, config)[0]))
    if not runs:
        return None
    write_csv(cdf_rows(runs, extra=lambda key, s: {"data_plane": key.split("-")[0], "profile": s["profile"]}),
              ctx.out / f"{name}.csv")
    by_key = {key: s for key, _, s in runs}
    reduction = {}
    mine = by_key.get("livemap-head")
    for algo in ("head", "lp"):
        other = by_key.get(f"baseline-{algo}")
        if mine and other and mine["latency_ms"] and other["latency_ms"]:
            reduction[algo] = round(1.0 - mine["latency_ms"]["mean"] / other["latency_ms"]["mean"], 4)
            ctx.log(f"  LiveMap's mean latency {reduction[algo]:.1%} below {algo.upper()} on the baseline data "
                    f"plane (paper: {PAPER_DATA_PLANE_REDUCTION[algo]:.1%})")
    title = "LiveMap vs the baseline data plane: " + ", ".join(
        f"{r:.1%} below {a.upper()} (paper {PAPER_DATA_PLANE_REDUCTION[a]:.1%})" for a, r in reduction.items())
    plot_cdf(runs, ctx.out / f"{name}.png", f"{title}\n{setting(base_config(ctx))}")
    return {"runs": [s for _, _, s in runs], "mean_latency_reduction": reduction}


EXPERIMENTS: dict[str, Callable[[Context, str], dict | None]] = {
    "latency-cdf": latency_cdf, "vs-vehicles": versus, "vs-bandwidth": versus, "vs-servers": versus,
    "coverage-time": coverage_over_time, "coverage-dist": coverage_over_time, "fulfilment": fulfilment,
    "data-plane": data_plane}


def run_experiment(name: str, ctx: Context) -> list[str]:
    """``name`` (or ``all``, each in turn) into ``ctx.out``; the names run."""
    if name != "all" and name not in EXPERIMENTS:
        raise ConfigError(f"experiment: expected one of {', '.join([*EXPERIMENTS, 'all'])}, got {name!r}")
    names = list(EXPERIMENTS) if name == "all" else [name]
    for n in names:
        t0 = time.perf_counter()
        ctx.log(f"{n} ({ctx.scale.name}):")
        result = EXPERIMENTS[n](ctx, n)
        wall_s = round(time.perf_counter() - t0, 1)
        if result is not None:
            record = {"experiment": n, "scale": ctx.scale.name, "seed": ctx.seed, "wall_s": wall_s, **result}
            (ctx.out / f"{n}.json").write_text(json.dumps(record, indent=1) + "\n", encoding="utf-8")
            ctx.log(f"{n}: wrote {ctx.out / (n + '.png')} and {ctx.out / (n + '.csv')} in {wall_s:.1f} s")
        else:
            ctx.log(f"{n}: nothing to run (every algorithm skipped)")
    return names
