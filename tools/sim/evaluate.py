"""``livemap sim evaluate``: every algorithm on mobility seeds that no training used (the policy's, RM's), at
one setting; per algorithm the mean, p95 and p99 latency of the offloaded tasks of all seeds together, the share
of coverage slots at or above beta, and the ratios the issue sets targets for (HEAD against RM and LP, D-HEAD
against HEAD, HEAD-strict against HEAD).

The training seeds are known without the training's files: the shipped policy's are
``tools.train_policy.training_sim_seeds`` of its recorded settings (``SHIPPED_POLICY_TRAINING``), RM's are in
its file (``training.seeds``); a seed among them is refused.
"""

from __future__ import annotations

import csv
import time
from pathlib import Path

import numpy as np

from livemap.config import ConfigError
from tools.sim.config import SimConfig
from tools.sim.run import build_simulation, has_policy_file, sim_policy_config

# (numerator, denominator, the target for numerator / denominator of the mean latency: at most this)
RATIOS = (("head", "rm", 0.8), ("head", "lp", 0.65), ("dhead", "head", 1.05), ("head-strict", "head", None),
          ("lite", "lp", None))
STRICT_SLOTS = 0.99  # head-strict: the share of slots at or above beta the issue asks for


def training_seeds(algos: list[str], files: dict[str, Path]) -> dict[int, str]:
    """Seed -> which training used it, for the algorithms' files."""
    from tools.train_policy import SHIPPED_POLICY_TRAINING, training_sim_seeds

    used: dict[int, str] = {}
    if any(has_policy_file(a) and a != "rm" for a in algos):
        policy = files.get("policy")
        if policy is None or Path(policy).resolve() == Path("models/policy.onnx").resolve():
            used.update({s: "models/policy.onnx's training" for s in training_sim_seeds(**SHIPPED_POLICY_TRAINING)})
    if "rm" in algos:
        from livemap.control.rm import LatencyRegression
        from livemap.onnx_model import ModelError

        path = files.get("rm", Path("models/rm.json"))
        try:
            regression = LatencyRegression.load(path)
        except ModelError as exc:
            raise ConfigError(f"--rm: {exc}") from None
        used.update({int(s): f"{path}'s fit" for s in regression.training.get("seeds", [])})
    return used


def _pooled(latencies: list[np.ndarray], coverage: list[np.ndarray], beta: float, extra: dict) -> dict:
    lat = np.concatenate(latencies) if latencies else np.zeros(0)
    cov = np.concatenate(coverage)
    out = {"tasks": int(len(lat)),
           "latency_mean_ms": round(float(lat.mean()), 1) if len(lat) else None,
           "latency_p95_ms": round(float(np.percentile(lat, 95)), 1) if len(lat) else None,
           "latency_p99_ms": round(float(np.percentile(lat, 99)), 1) if len(lat) else None,
           "coverage_mean": round(float(cov.mean()), 4), "coverage_min": round(float(cov.min()), 4),
           "slots_at_or_above_beta": round(float(np.mean(cov >= beta - 1e-12)), 4), "slots": int(len(cov))}
    return {**out, **extra}


def _run(config: SimConfig) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray, float]:
    """One run: its summary, offloaded latencies, coverage per slot, unfinished ages and wall time."""
    t0 = time.perf_counter()
    result = build_simulation(config).run()
    lat = result.tasks["latency_ms"][result.tasks["x"] == 1]
    return result.summary(), lat, result.coverage, result.unfinished_age_ms, time.perf_counter() - t0


def evaluate(base: SimConfig, seeds: list[int], algos: list[str], files: dict[str, Path] | None = None,
             progress: bool = False, jobs: int = 1) -> dict:
    """Every ``algos`` at every seed; ``files``: ``policy`` (the learned algorithms' file) and ``rm``; ``jobs``:
    runs at once (processes; the runs are independent and each is seeded, so the results do not depend on it)."""
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    files = files or {}
    if not seeds or len(set(seeds)) != len(seeds):
        raise ConfigError(f"--seeds: distinct seeds, at least one, got {seeds}")
    if jobs < 1:
        raise ConfigError(f"--jobs: at least 1, got {jobs}")
    used = training_seeds(algos, files)
    clash = [f"{s} ({used[s]})" for s in seeds if s in used]
    if clash:
        raise ConfigError(f"--seeds: training used {', '.join(clash)}")
    per_run, pooled = [], {}
    runs = [(a, s) for a in algos for s in seeds]
    configs = []
    for algo, seed in runs:
        config = base.model_copy(update={"seed": seed})
        file = files.get("rm" if algo == "rm" else "policy") if has_policy_file(algo) else None
        configs.append(config.model_copy(update={"policy": sim_policy_config(algo, config, file)}))
    latencies: dict[str, list] = {a: [] for a in algos}
    coverage: dict[str, list] = {a: [] for a in algos}
    unfinished: dict[str, list] = {a: [] for a in algos}
    bar = tqdm(total=len(runs), desc="evaluate", unit="run", disable=not progress)
    pool = ProcessPoolExecutor(min(jobs, len(runs))) if jobs > 1 else None
    try:
        outcomes = pool.map(_run, configs) if pool is not None else map(_run, configs)
        for (algo, seed), (s, lat, cov, ages, wall_s) in zip(runs, outcomes):  # in the runs' order
            bar.update(1)
            latencies[algo].append(lat)
            coverage[algo].append(cov)
            unfinished[algo].append(ages)
            m = s["latency_ms"] or {}
            per_run.append({"algo": algo, "seed": seed, "tasks": s["tasks"], "latency_mean_ms": m.get("mean"),
                            "latency_p95_ms": m.get("p95"), "latency_p99_ms": m.get("p99"),
                            "latency_mean_at_least_ms": s["latency_ms_mean_at_least"],
                            "unfinished": s["unfinished"]["tasks"],
                            "slots_at_or_above_beta": s["coverage"]["fraction_at_or_above_beta"],
                            "coverage_mean": s["coverage"]["mean"], "scheduled_ratio": s["scheduled_ratio"],
                            "wall_s": round(wall_s, 1)})
            if progress:  # a long evaluation shows each run as it ends
                bar.write(f"{algo} seed {seed}: mean {m.get('mean')} ms, p95 {m.get('p95')}, p99 {m.get('p99')}, "
                          f">= beta in {s['coverage']['fraction_at_or_above_beta']} of slots, "
                          f"{per_run[-1]['wall_s']} s")
    finally:
        bar.close()
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    for algo in algos:
        ages = np.concatenate(unfinished[algo])
        both = np.concatenate([*latencies[algo], ages])
        extra = {"unfinished": int(len(ages)),
                 "latency_mean_at_least_ms": round(float(both.mean()), 1) if len(both) else None,
                 "scheduled_ratio": round(float(np.mean([r["scheduled_ratio"] for r in per_run
                                                          if r["algo"] == algo])), 4)}
        pooled[algo] = _pooled(latencies[algo], coverage[algo], base.beta, extra)
    ratios = []
    for a, b, target in RATIOS:
        if a in pooled and b in pooled and pooled[a]["latency_mean_ms"] and pooled[b]["latency_mean_ms"]:
            ratio = pooled[a]["latency_mean_ms"] / pooled[b]["latency_mean_ms"]
            ratios.append({"ratio": f"{a}/{b}", "mean_latency": round(ratio, 4), "target_at_most": target,
                           "met": None if target is None else bool(ratio <= target)})
    out = {"seeds": seeds, "algos": algos, "per_algo": pooled, "per_run": per_run, "ratios": ratios,
           "config": base.model_dump(mode="json", exclude={"seed", "policy"})}
    if "head-strict" in pooled:
        out["head_strict_slots_met"] = bool(pooled["head-strict"]["slots_at_or_above_beta"] >= STRICT_SLOTS)
    return out


def format_evaluation(e: dict) -> str:
    c = e["config"]
    lines = [f"{c['vehicles']} vehicles, {c['servers']} servers, {c['uplink_bandwidth_mhz']:g}/"
             f"{c['downlink_bandwidth_mhz']:g} MHz, radius {c['radius_m']} m, beta {c['beta']:g}, {c['seconds']:g} s "
             f"per run, seeds {' '.join(str(s) for s in e['seeds'])} (offloaded tasks of all seeds together)",
             f"{'algo':<12} {'mean ms':>9} {'p95 ms':>9} {'p99 ms':>9} {'tasks':>7} {'unfin.':>6} "
             f"{'>=beta':>7} {'cov mean':>8} {'sched.':>6}"]
    for algo, p in e["per_algo"].items():
        def ms(v):
            return "n/a" if v is None else f"{v:.1f}"

        lines.append(f"{algo:<12} {ms(p['latency_mean_ms']):>9} {ms(p['latency_p95_ms']):>9} "
                     f"{ms(p['latency_p99_ms']):>9} {p['tasks']:>7} {p['unfinished']:>6} "
                     f"{p['slots_at_or_above_beta']:>7.4f} {p['coverage_mean']:>8.4f} {p['scheduled_ratio']:>6.3f}")
    for r in e["ratios"]:
        target = "" if r["target_at_most"] is None else \
            f" (target <= {r['target_at_most']:g}: {'met' if r['met'] else 'NOT met'})"
        lines.append(f"mean latency {r['ratio']}: {r['mean_latency']:.3f}{target}")
    if "head_strict_slots_met" in e:
        lines.append(f"head-strict at or above beta in {e['per_algo']['head-strict']['slots_at_or_above_beta']:.4f} "
                     f"of slots (target >= {STRICT_SLOTS}: {'met' if e['head_strict_slots_met'] else 'NOT met'})")
    return "\n".join(lines)


def write_runs_csv(e: dict, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=list(e["per_run"][0]))
        writer.writeheader()
        writer.writerows(e["per_run"])
