"""``livemap demo --testbed``: the demo with the edge and each vehicle in a network namespace of its own, over
links shaped to the rate a transmit power gives (``tools.emu.txpower``), fixed or following a schedule.

It makes a testbed (``tools.emu.testbed``), sets every vehicle's link to the channel model's rates for the
schedule's first power, then runs ``tools.demo.run_demo`` with the demo itself (the map observer, the stats
reader) and the edge in the edge's namespace and each vehicle started in its own; from the common replay
start, the schedule steps the rates of all links at once (the paper steps the router's and the vehicles'
power together). With ``delay_ms``/``loss_pct`` (no netem here), each vehicle talks to the edge through the
relay (``tools.emu.relay``) in its namespace. The testbed is removed however the run ends.

Output (``out/demo-testbed/``): the demo's summary, plus per vehicle and transmit-power step the frames and
their latency, and ``latency_vs_rate.png``: each vehicle's latency over time against its link's rate.
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import threading
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from livemap.config import EdgeConfig, load_config
from livemap.trace import write_json_atomic
from tools.emu.netns import EmuError, in_netns, require_root
from tools.emu.testbed import Testbed, down

# tools.emu.txpower (and with it scipy) is imported where it is used: `livemap demo`'s parser imports this module

OUT_DIR = Path("out/demo-testbed")
RELAY_READY_TIMEOUT_S = 60.0


def _port(endpoint: str, key: str) -> tuple[str, int]:
    """``tcp://HOST:PORT`` -> (HOST, PORT)."""
    if not endpoint.startswith("tcp://"):
        raise EmuError(f"endpoints.{key} {endpoint!r}: the testbed runs over TCP (tcp://HOST:PORT)")
    host, _, port = endpoint[len("tcp://"):].rpartition(":")
    if not port.isdigit():
        raise EmuError(f"endpoints.{key} {endpoint!r}: no port")
    return host, int(port)


@dataclass(frozen=True)
class TestbedPorts:
    """``LoopbackPorts``' interface for the testbed: the edge binds what its configuration says; the vehicles (and
    the demo's observer, in the edge's namespace) connect to the edge's address, or to 127.0.0.1 of their own
    namespace where a relay listens."""

    edge: EdgeConfig
    connect_host: str

    def edge_endpoints(self) -> dict:
        return self.edge.endpoints.model_dump()

    def vehicle_endpoints(self) -> dict:
        return {key: f"tcp://{self.connect_host}:{_port(getattr(self.edge.endpoints, key), key)[1]}"
                for key in ("upload", "deltas", "snapshots")}

    @property
    def stats_url(self) -> str:
        return f"http://{self.edge.endpoints.stats_http}/stats"  # read from inside the edge's namespace

    @property
    def http(self) -> int:
        """The port of the edge's management endpoint (inside its namespace: `livemap-emu testbed exec`)."""
        return int(self.edge.endpoints.stats_http.rpartition(":")[2] or 0)

    @property
    def zmq_ports(self) -> list[int]:
        return [_port(getattr(self.edge.endpoints, k), k)[1] for k in ("upload", "deltas", "snapshots")]


def _start_relays(testbed: Testbed, ports: list[int], delay_ms: float, loss_pct: float, run_dir: Path) -> list:
    relays = []
    for k in range(1, testbed.vehicles + 1):
        cmd = [sys.executable, "-m", "tools.emu.cli", "relay", "--testbed", testbed.prefix, "--vehicle", str(k),
               "--ports", ",".join(map(str, ports)), "--delay-ms", str(delay_ms), "--loss-pct", str(loss_pct),
               "--stats", str(run_dir / f"relay-v{k}.json")]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=open(run_dir / f"relay-v{k}.log", "w"), text=True)
        relays.append(proc)
    for k, proc in enumerate(relays, 1):
        line = proc.stdout.readline()  # the relay prints one line once it listens (or exits)
        if not line.startswith("livemap-emu relay:"):
            raise EmuError(f"the relay of v{k} did not start: {(run_dir / f'relay-v{k}.log').read_text()[-500:]}")
    return relays


def run_testbed_demo(vehicles: int = 4, seconds: float = 10.0, partition: int | None = None,
                     schedule: "txpower.TxPowerSchedule | None" = None, dbm: float | None = None,
                     emulation: txpower.EmulationConfig | None = None, delay_ms: float = 0.0, loss_pct: float = 0.0,
                     edge_config: Path | None = None, edge_overrides=(), out_dir: Path = OUT_DIR,
                     json_path: str | None = None, progress: bool = True, prefix: str | None = None) -> dict:
    from tools.demo import run_demo
    from tools.emu import shaping, txpower

    require_root("livemap demo --testbed")
    if schedule is not None and dbm is not None:
        raise EmuError("give a transmit-power schedule or a fixed power, not both")
    schedule = schedule or txpower.fixed_schedule(22.0 if dbm is None else dbm)
    emulation = emulation or txpower.load_emulation(None)
    edge = load_config(edge_config, EdgeConfig, edge_overrides)
    relayed = bool(delay_ms or loss_pct)
    if relayed and any(_port(getattr(edge.endpoints, k), k)[0] not in ("*", "0.0.0.0")
                       for k in ("upload", "deltas", "snapshots")):
        raise EmuError("with the relay, the edge must bind every address (tcp://*:PORT): its observer and the "
                       "relays reach it on different ones")
    testbed = Testbed(prefix or f"lmd{os.getpid() % 100000}", vehicles)
    out_dir.mkdir(parents=True, exist_ok=True)
    run_dir = out_dir / "run"
    run_dir.mkdir(parents=True, exist_ok=True)
    rates_log = out_dir / "rates.jsonl"
    rates_log.unlink(missing_ok=True)
    ports = TestbedPorts(edge, "127.0.0.1" if relayed else testbed.address("edge"))
    started = {}
    stop = threading.Event()
    emulator: threading.Thread | None = None
    relays: list = []

    def follow_schedule(start_unix_s: float) -> None:
        time.sleep(max(0.0, start_unix_s - time.time()))
        if not stop.is_set():
            txpower.emulate(testbed.prefix, list(range(1, vehicles + 1)), schedule, emulation, rates_log,
                            out=io.StringIO(), should_stop=stop.is_set,
                            sleep=lambda s: stop.wait(s))

    def on_start(start_unix_s: float) -> None:
        nonlocal emulator
        started["unix_s"] = start_unix_s
        emulator = threading.Thread(target=follow_schedule, args=(start_unix_s,), name="txpower", daemon=True)
        emulator.start()

    testbed.up()
    try:
        first_up, first_down = txpower.emulated_rates_mbit(emulation, schedule.step_list()[0].dbm)
        for k in range(1, vehicles + 1):
            up_link, down_link = shaping.testbed_links(testbed, k, "both")
            shaping.set_links([up_link], rate_mbit=first_up)
            shaping.set_links([down_link], rate_mbit=first_down)
        if relayed:
            relays = _start_relays(testbed, ports.zmq_ports, delay_ms, loss_pct, run_dir)
        with in_netns(testbed.ns("edge")):  # the edge, the demo's observer and its stats reader
            result = run_demo(vehicles=vehicles, seconds=seconds, partition=partition, json_path=None,
                              out_dir=out_dir, progress=progress, ports=ports,
                              vehicle_context=lambda i, vid: in_netns(testbed.ns(f"v{i + 1}")),
                              on_start=on_start)
    finally:
        stop.set()
        if emulator is not None:
            emulator.join(10)
        for proc in relays:
            proc.terminate()
            proc.wait(10)
        down(testbed.prefix, quiet=True)

    rates = [json.loads(line) for line in rates_log.read_text().splitlines()] if rates_log.exists() else []
    per_step = latency_by_step(result, run_dir, started["unix_s"], rates)
    result["testbed"] = {"prefix": testbed.prefix, "vehicles": vehicles, "relay": {"delay_ms": delay_ms,
                         "loss_pct": loss_pct} if relayed else None, "emulation": emulation.model_dump(mode="json"),
                         "schedule": schedule.model_dump(mode="json", exclude_none=True),
                         "replay_start_unix_s": started["unix_s"], "rates": rates, "by_step": per_step}
    _plot(out_dir / "latency_vs_rate.png", result, run_dir, started["unix_s"], rates)
    if json_path:
        write_json_atomic(Path(json_path), result)
    return result


def _records(run_dir: Path, vid: str) -> list[dict]:
    path = run_dir / f"{vid}.jsonl"
    return [json.loads(l) for l in path.read_text().splitlines() if l.strip()] if path.exists() else []


def _rate_at(rates: list[dict], vehicle: int, unix_s: float) -> dict | None:
    """The emulation step that held vehicle's link at ``unix_s`` (the first one before the schedule started)."""
    mine = [r for r in rates if r["vehicle"] == vehicle]
    held = [r for r in mine if r["unix_s"] <= unix_s]
    return held[-1] if held else (mine[0] if mine else None)


def latency_by_step(result: dict, run_dir: Path, start_unix_s: float, rates: list[dict]) -> list[dict]:
    """Per vehicle and transmit power: the frames whose replay time fell in that power's steps, how they ended,
    and their latency (p50/p95 ms)."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for i, v in enumerate(result["vehicles"], 1):
        for r in _records(run_dir, v["id"]):
            step = _rate_at(rates, i, start_unix_s + r["t_s"])
            groups[(v["id"], step["dbm"] if step else None)].append({**r, "_rate": step})
    rows = []
    for (vid, dbm), recs in sorted(groups.items(), key=lambda kv: (kv[0][0], -(kv[0][1] or 0))):
        latency = [r["latency_ms"] for r in recs if r.get("latency_ms") is not None]
        statuses = defaultdict(int)
        for r in recs:
            statuses[r["status"]] += 1
        rate = recs[0]["_rate"]
        rows.append({"vehicle": vid, "dbm": dbm, "up_mbit": rate and rate["up_mbit"],
                     "down_mbit": rate and rate["down_mbit"], "frames": len(recs), "status": dict(statuses),
                     "latency_ms_p50": round(float(np.percentile(latency, 50)), 1) if latency else None,
                     "latency_ms_p95": round(float(np.percentile(latency, 95)), 1) if latency else None})
    return rows


def _plot(path: Path, result: dict, run_dir: Path, start_unix_s: float, rates: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    vehicles = result["vehicles"]
    fig, axes = plt.subplots(len(vehicles), 1, figsize=(8, 2.2 * len(vehicles) + 0.6), sharex=True, squeeze=False)
    for i, (v, ax) in enumerate(zip(vehicles, axes[:, 0]), 1):
        recs = [r for r in _records(run_dir, v["id"]) if r.get("latency_ms") is not None]
        ax.scatter([r["t_s"] for r in recs], [r["latency_ms"] for r in recs], s=8, c="tab:blue", label="latency")
        ax.set_ylabel(f"{v['id']}\nlatency (ms)")
        mine = [r for r in rates if r["vehicle"] == i]
        if mine:
            rate_ax = ax.twinx()
            ts = [max(0.0, r["unix_s"] - start_unix_s) for r in mine]
            t_end = max([ts[-1], *(r["t_s"] for r in _records(run_dir, v["id"]))], default=ts[-1])
            rate_ax.step(ts + [t_end], [r["up_mbit"] for r in mine] + [mine[-1]["up_mbit"]], where="post",
                         c="tab:orange", label="uplink rate")
            rate_ax.set_ylabel("uplink (Mbit/s)", color="tab:orange")
            rate_ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("replay time (s)")
    fig.suptitle("LiveMap in the testbed: latency per vehicle against its link's rate")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def format_steps(result: dict) -> str:
    lines = [f"{'vehicle':<8} {'dBm':>5} {'up Mbit/s':>10} {'frames':>6} {'p50 ms':>8} {'p95 ms':>8}  status"]
    for row in result["testbed"]["by_step"]:
        fmt = lambda x, spec=".1f": "-" if x is None else format(x, spec)  # noqa: E731
        lines.append(f"{row['vehicle']:<8} {fmt(row['dbm'], 'g'):>5} {fmt(row['up_mbit'], '.2f'):>10} "
                     f"{row['frames']:>6} {fmt(row['latency_ms_p50']):>8} {fmt(row['latency_ms_p95']):>8}  "
                     + ",".join(f"{k}:{n}" for k, n in sorted(row["status"].items())))
    return "\n".join(lines)


def add_arguments(parser) -> None:
    """``livemap demo``'s testbed flags (tools/cli.py adds them to its demo parser)."""
    group = parser.add_argument_group("testbed (root): the edge and each vehicle in a network namespace")
    group.add_argument("--testbed", action="store_true", help="run in a livemap-emu testbed over shaped links")
    group.add_argument("--txpower-schedule", type=Path, metavar="FILE",
                       help="transmit power over time (config/txpower.yaml), emulated as the links' rates")
    group.add_argument("--txpower-dbm", type=float, help="a fixed emulated transmit power (default 22)")
    group.add_argument("--delay-ms", type=float, default=0.0, help="one-way delay through the relay")
    group.add_argument("--loss-pct", type=float, default=0.0, help="segment loss through the relay")
    group.add_argument("--emulation-config", type=Path, help="YAML: distance_m, channel.* (tools/emu/txpower.py)")
    group.add_argument("--emulation-set", action="append", default=[], metavar="KEY=VALUE")
    group.add_argument("--edge-config", type=Path, help="the edge's configuration (its endpoints are bound in the "
                       "edge's namespace; default: livemap.config.EdgeConfig's)")
    group.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="an edge key, e.g. "
                       "endpoints.upload=tcp://*:6000")


def cmd_demo_testbed(args) -> int:
    """``livemap demo --testbed``'s body (tools/cli.py hands over here)."""
    from livemap.config import ConfigError
    from tools.demo import format_summary

    try:
        return _cmd_demo_testbed(args, format_summary)
    except EmuError as exc:
        raise ConfigError(str(exc)) from None


def _cmd_demo_testbed(args, format_summary) -> int:
    from tools.emu import txpower

    schedule = txpower.load_schedule(args.txpower_schedule) if args.txpower_schedule else None
    emulation = txpower.load_emulation(args.emulation_config, args.emulation_set)
    out = Path(args.out if args.out != "out/demo" else OUT_DIR)
    result = run_testbed_demo(vehicles=args.vehicles, seconds=args.seconds, partition=args.partition,
                              schedule=schedule, dbm=args.txpower_dbm, emulation=emulation, delay_ms=args.delay_ms,
                              loss_pct=args.loss_pct, edge_config=args.edge_config, edge_overrides=args.set,
                              out_dir=out, json_path=args.json, progress=not args.no_progress)
    print(format_summary(result))
    print(format_steps(result))
    print(f"plots: {out / 'latency_vs_rate.png'}, {out / 'latency_cdf.png'}, {out / 'top_view.png'}")
    return 0
