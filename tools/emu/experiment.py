"""The paper's testbed experiment on the emulated testbed: latency per partition point ``y`` at several transmit
powers, the edge and each vehicle in their own namespaces over links at the channel model's rate for the power.

For each power the vehicles' links are set to ``tools.emu.txpower.emulated_rates_mbit``; for each ``y`` a fresh
edge (its map starts empty: the vehicles replay the same frames each time) and the vehicles, each fixed at that
``y``, replay the first ``frames`` frames of the default trace as fast as their results come back, one frame in
flight each (``max_in_flight: 1``), so that a frame's latency is its own (the stages, the link at that rate, the
edge's queue shared by the vehicles) and not the wait behind earlier frames; realtime replay on a loaded
machine skips most frames. The latency is the vehicles' own (frame start to the delta naming it).

    livemap-emu experiment --powers 1,7,13,22 --partitions 0,1,2,3,4 --frames 20 --out out/testbed-experiment
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from livemap.trace import write_json_atomic
from tools.emu import shaping, txpower
from tools.emu.netns import EmuError, in_netns, require_root
from tools.emu.testbed import Testbed, down


PORTS = {"upload": 5555, "deltas": 5556, "snapshots": 5557}
# A y = 0 frame at a few Mbit/s is seconds on the way: the runs measure its latency, not the default 1 s deadline's
# drops (nor a vehicle taking the edge for down while its one frame is on the way).
DEADLINE_S = 30.0
READY_TIMEOUT_S = 300.0  # the edge and its workers load their models: minutes on a machine loaded by others


def data_plane_config(trace_dir: Path, detector: str | None, features: str | None = None,
                      vae: str | None = None) -> dict:
    """The edge's data plane (the vehicles' is the same without ``oracle_trace``, with one onnx thread each):
    ``detector`` ``oracle`` or an ONNX file, None: the shipped detector (oracle without one); ``features`` None:
    ``vae`` when the encoder is shipped (or ``vae`` given), else ``none``."""
    from tools.evaluate import SHIPPED_DETECTOR, SHIPPED_VAE

    if detector is None:
        detector = str(SHIPPED_DETECTOR) if SHIPPED_DETECTOR.exists() else "oracle"
    vae = vae or (str(SHIPPED_VAE) if SHIPPED_VAE.exists() else None)
    features = features or ("vae" if vae else "none")
    data_plane = {"detector": detector, "features": features, "oracle_trace": str(Path(trace_dir).resolve())}
    if features == "vae":
        if vae is None:
            raise EmuError("features vae need an encoder: --vae FILE (none is shipped)")
        data_plane["vae"] = str(vae)
    return data_plane


def run_partition(testbed: Testbed, trace_dir: Path, data_plane: dict, y: int, frames: int,
                  run_dir: Path) -> list[dict]:
    """A fresh edge in ``P-edge`` and every vehicle of the testbed in its own namespace (``vK`` replays the trace's
    K-th vehicle), fixed at ``y``, each replaying its first ``frames`` frames one in flight; every vehicle's ledger
    records (``run_dir/VEHICLE.jsonl``)."""
    from livemap.trace import open_trace
    from tools.processes import EDGE, VEHICLE, Supervisor, trace_source

    vids = open_trace(trace_dir).vehicles[:testbed.vehicles]
    if len(vids) < testbed.vehicles:
        raise EmuError(f"{trace_dir}: {len(vids)} vehicles, the testbed has {testbed.vehicles}")

    run_dir.mkdir(parents=True, exist_ok=True)
    for old in run_dir.glob("*.jsonl"):
        old.unlink()
    edge_addr = testbed.address("edge")
    with in_netns(testbed.ns("edge")), Supervisor(run_dir) as sup:
        edge_config = {"endpoints": {k: f"tcp://*:{p}" for k, p in PORTS.items()} | {"stats_http": "127.0.0.1:8088"},
                       "workers": 2, "deadline_s": DEADLINE_S,
                       "control": {"policy": {"type": "static", "x": 1, "y": y}}, "data_plane": data_plane}
        sup.start(EDGE, edge_config).wait_ready(READY_TIMEOUT_S)
        cars = []
        for k, vid in enumerate(vids, 1):
            config = {"vehicle_id": vid, **trace_source(trace_dir, replay="fast"), "partition": y,
                      "max_frames": frames, "max_in_flight": 1, "records": str(run_dir / f"{vid}.jsonl"),
                      "edge_timeout_s": DEADLINE_S,
                      "endpoints": {k2: f"tcp://{edge_addr}:{p}" for k2, p in PORTS.items()},
                      "data_plane": {**{k2: v for k2, v in data_plane.items() if k2 != "oracle_trace"},
                                     "onnx_threads": 1}}
            with in_netns(testbed.ns(f"v{k}")):
                cars.append(sup.start(VEHICLE, config, name=vid))
        for car in cars:
            car.wait(600.0)
    return [json.loads(line) for vid in vids for line in (run_dir / f"{vid}.jsonl").read_text().splitlines()
            if line.strip()]


def run_experiment(powers_dbm: list[float], partitions: list[int], vehicles: int = 4, frames: int = 20,
                   out_dir: Path = Path("out/testbed-experiment"), emulation: txpower.EmulationConfig | None = None,
                   prefix: str | None = None, detector: str | None = None) -> dict:
    """``detector``: ``oracle`` takes the boxes from the trace's ground truth on the vehicles and the edge (no
    detector's CPU: on a loaded machine the link's share of the latency shows); default the shipped one."""
    from tools.demo import ensure_trace

    require_root("experiment")
    emulation = emulation or txpower.load_emulation(None)
    trace_dir = ensure_trace(vehicles, 10.0, progress=False)
    data_plane = data_plane_config(trace_dir, detector)
    testbed = Testbed(prefix or f"lmx{os.getpid() % 100000}", vehicles)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    loads = []
    testbed.up()
    try:
        links = [link for k in range(1, vehicles + 1) for link in shaping.testbed_links(testbed, k, "both")]
        for link in links:
            shaping.set_links([link], rate_mbit=100.0)
        for dbm in powers_dbm:
            up, dn = txpower.emulated_rates_mbit(emulation, dbm)
            shaping.change_rates([(link, up if i % 2 == 0 else dn) for i, link in enumerate(links)])
            for y in partitions:
                started = time.monotonic()
                records = run_partition(testbed, trace_dir, data_plane, y, frames, out_dir / f"dbm{dbm:g}-y{y}")
                loads.append(os.getloadavg()[0])
                latency = [r["latency_ms"] for r in records if r.get("latency_ms") is not None]
                transit = transit_ms(records)
                row = {"dbm": dbm, "y": y, "up_mbit": round(up, 2), "down_mbit": round(dn, 2), "frames": len(records),
                       "with_latency": len(latency), "status": _count(r["status"] for r in records),
                       "bytes_mean": round(float(np.mean([r["bytes"] for r in records])), 0) if records else None,
                       "latency_ms_mean": round(float(np.mean(latency)), 1) if latency else None,
                       "latency_ms_p50": round(float(np.percentile(latency, 50)), 1) if latency else None,
                       "latency_ms_p95": round(float(np.percentile(latency, 95)), 1) if latency else None,
                       "transit_ms_p50": round(float(np.percentile(transit, 50)), 1) if transit else None,
                       "transit_ms_p95": round(float(np.percentile(transit, 95)), 1) if transit else None,
                       "wall_s": round(time.monotonic() - started, 1), "load_1min": round(loads[-1], 2)}
                rows.append(row)
                print(json.dumps(row), file=sys.stderr, flush=True)
    finally:
        down(testbed.prefix, quiet=True)
    result = {"vehicles": vehicles, "frames_per_vehicle": frames, "trace": str(trace_dir),
              "detector": data_plane["detector"], "features": data_plane["features"],
              "emulation": emulation.model_dump(mode="json"), "rows": rows,
              "load_average": os.getloadavg(), "load_1min_after_each_run": loads}
    write_json_atomic(out_dir / "experiment.json", result)
    tables = format_table(result)
    if any(r.get("transit_ms_p50") is not None for r in rows):
        tables += "\n\nnetwork share (upload sent to its result, less the edge's stage times and queue), ms:\n\n" \
            + format_table(result, "transit_ms")
    (out_dir / "table.md").write_text(tables + "\n")
    _plot(out_dir / "latency_vs_power.png", result)
    return result


def transit_ms(records: list[dict]) -> list[float]:
    """Per applied frame, its time on the network: from the upload's sending to its result's arrival
    (``result_ms``) less its time at the edge (the ``Result``'s stage times and ``queue_ms``): the upload crossing
    the link and the result coming back, which the CPU's load touches only through wake-ups."""
    return [r["result_ms"] - sum(r["edge_ms"].values()) - r["queue_ms"] for r in records
            if r["status"] == "applied" and r.get("edge_ms") is not None and r.get("queue_ms") is not None]


def _count(values) -> dict:
    out: dict = {}
    for v in values:
        out[v] = out.get(v, 0) + 1
    return out


def format_table(result: dict, key: str = "latency_ms") -> str:
    """Median / p95 of ``key`` (``latency_ms``: frame start to its delta; ``transit_ms``: the network's share)."""
    powers = sorted({r["dbm"] for r in result["rows"]})
    ys = sorted({r["y"] for r in result["rows"]})
    cell = {(r["dbm"], r["y"]): r for r in result["rows"]}
    rates = {r["dbm"]: (r["up_mbit"], r["down_mbit"]) for r in result["rows"]}
    head = "| y | " + " | ".join(f"{p:g} dBm ({rates[p][0]:.1f}/{rates[p][1]:.1f} Mbit/s)" for p in powers) + " |"
    lines = [head, "|---|" + "---|" * len(powers)]
    for y in ys:
        cells = []
        for p in powers:
            r = cell.get((p, y))
            cells.append("-" if r is None or r.get(f"{key}_p50") is None else
                         f"{r[f'{key}_p50']:.0f} / {r[f'{key}_p95']:.0f}" + (f" (n={r['with_latency']})"
                                                                           if key == "latency_ms" else ""))
        lines.append(f"| {y} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _plot(path: Path, result: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = ["latency_ms"] + (["transit_ms"] if any(r.get("transit_ms_p50") is not None for r in result["rows"])
                             else [])
    titles = {"latency_ms": "latency (ms): median, bar to p95", "transit_ms": "network share (ms): median, bar to p95"}
    fig, axes = plt.subplots(1, len(keys), figsize=(6.5 * len(keys), 4), squeeze=False)
    for key, ax in zip(keys, axes[0]):
        for y in sorted({r["y"] for r in result["rows"]}):
            rows = sorted((r for r in result["rows"] if r["y"] == y and r.get(f"{key}_p50") is not None),
                          key=lambda r: r["dbm"])
            ax.errorbar([r["dbm"] for r in rows], [r[f"{key}_p50"] for r in rows],
                        yerr=[[0] * len(rows), [r[f"{key}_p95"] - r[f"{key}_p50"] for r in rows]],
                        marker="o", capsize=3, label=f"y={y}")
        ax.set_xlabel(f"emulated transmit power (dBm), {result['emulation']['distance_m']:g} m")
        ax.set_ylabel(titles[key])
        ax.set_yscale("log")
        ax.grid(alpha=0.3, which="both")
        ax.legend()
    fig.suptitle(f"LiveMap in the testbed: {result['vehicles']} vehicles, one edge")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
