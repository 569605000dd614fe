"""``livemap demo``: one edge server and N vehicle agents as real processes on loopback, replaying the
default synthetic trace (generated and cached on first use), then a summary of latency, bytes, map accuracy
and each vehicle's control decisions, a JSON file and plots under ``out/demo/``.

``control`` (``--control``) says who decides where each frame goes:

* ``static``: the edge answers every vehicle x = 1, y = 3 (or ``--partition``'s y, fixed on the vehicles);
* ``head``: the edge runs HEAD (``control.policy: {type: head}``) on the vehicles' reports, with the shipped
  policy file (``models/policy.onnx``) for y;
* ``dhead``: each vehicle runs D-HEAD itself (``control.chooser: {type: dhead}``) on the edge's fleet records, with the
  same file; the edge's static answer is only its fallback.

The control plane decides every ``CONTROL_INTERVAL_S`` (the vehicles report as often), so that a demo of a few
seconds sees several rounds. Per vehicle the summary gives the share of frames taken scheduled (x = 1: the
record's ``x``, the decision in force when the frame was taken) and how many of those went at each y.

The demo itself is a third party on the wire: it subscribes to the edge's deltas like any vehicle, keeps a
replica of the map, and scores that replica against the trace's ground truth with the evaluation's rules.
"""

from __future__ import annotations

import contextlib
import json
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

from livemap import wire
from livemap.config import GeneratorConfig
from livemap.map import LocalMapReplica, reported_view
from livemap.security import ClientKeys, KeySet, curve_client
from livemap.trace import open_trace, write_json_atomic
from tools.evaluate import (EvalConfig, MODELS_DIR, SHIPPED_DETECTOR, SHIPPED_VAE, make_step, score_steps,
                            visible_truth, world_objects)
from tools.processes import EDGE, VEHICLE, LoopbackPorts, Supervisor, edge_stats, trace_source, wait_until

DEFAULT_TRACE = Path(".cache/traces/default")
SHIPPED_POLICY = MODELS_DIR / "policy.onnx"
CONTROLS = ("static", "head", "dhead")
CONTROL_INTERVAL_S = 0.5  # HEAD's scheduling period, the edge's decisions and the vehicles' reports
# The vehicles' common replay start: at least this long after they are launched, or twice what the edge took
# to start (they load the same models; on a loaded CPU that takes far longer), plus 0.5 s each.
STARTUP_MARGIN_S = 4.0


def ensure_trace(vehicles: int, seconds: float, progress: bool = True) -> Path:
    """The default trace (4 vehicles, 10 s) or, for other sizes, one cached beside it."""
    default = GeneratorConfig()
    if vehicles <= default.vehicles and seconds <= default.seconds:
        path = DEFAULT_TRACE
        config = default
    else:
        path = DEFAULT_TRACE.with_name(f"demo-v{vehicles}-s{seconds:g}")
        config = GeneratorConfig(vehicles=vehicles, seconds=seconds)
    if not (path / "trace.json").exists():
        from tools.citygen.generate import generate_trace

        print(f"generating the demo trace {path} (first run only)", file=sys.stderr)
        generate_trace(config, path, overwrite=path.exists(), progress=progress)
    return path


class MapObserver(threading.Thread):
    """Subscribes to the edge's deltas, keeps a replica, remembers the map at the end of each step."""

    def __init__(self, deltas: str, snapshots: str, feature_kind: str, latent_dim: int,
                 keys: ClientKeys | None = None):
        super().__init__(daemon=True)
        import zmq

        self.ctx = zmq.Context.instance()
        self.sub = self.ctx.socket(zmq.SUB)
        self.sub.setsockopt(zmq.LINGER, 0)
        self.sub.setsockopt(zmq.SUBSCRIBE, b"")
        curve_client(self.sub, keys)  # with CURVE the observer is an enrolled reader like any other
        self._handshake = self.sub.get_monitor_socket(zmq.EVENT_HANDSHAKE_SUCCEEDED)  # before connect: not missed
        self.sub.connect(deltas)
        self.snap = self.ctx.socket(zmq.DEALER)
        self.snap.setsockopt(zmq.LINGER, 0)
        curve_client(self.snap, keys)
        self.snap.connect(snapshots)
        self.replica = LocalMapReplica(feature_kind=feature_kind, latent_dim=latent_dim)
        self.latent_dim = latent_dim
        self.states_by_t: dict[float, list] = {}
        self.deltas = 0
        self.gaps = 0
        self._stopping = threading.Event()

    def wait_connected(self, timeout_s: float) -> bool:
        """Until the SUB has a connection to the edge (its subscription goes out right after the handshake), or
        ``timeout_s``; call before ``start``."""
        connected = bool(self._handshake.poll(int(timeout_s * 1000)))
        self.sub.disable_monitor()
        self._handshake.close(linger=0)
        return connected

    def run(self) -> None:
        import zmq

        poller = zmq.Poller()
        poller.register(self.sub, zmq.POLLIN)
        poller.register(self.snap, zmq.POLLIN)
        while not self._stopping.is_set():
            for sock, _ in poller.poll(100):
                frames = sock.recv_multipart()
                try:
                    msg = wire.decode(frames, expect=(wire.SnapshotMessage, wire.DeltaMessage))
                    if isinstance(msg, wire.SnapshotMessage):
                        self.replica.load_snapshot(msg.snapshot)
                        continue
                    delta = msg.delta
                except wire.WireError as exc:
                    print(f"demo observer: bad message from the edge: {exc}", file=sys.stderr)
                    continue
                self.deltas += 1
                if not self.replica.apply(delta):
                    self.gaps += 1
                    self.snap.send_multipart(wire.encode(wire.SnapshotRequest("demo-observer")))
                    continue
                self.states_by_t[delta.t_s] = list(self.replica.states.values())

    def stop(self) -> None:
        self._stopping.set()
        self.join(timeout=2)
        self.sub.close()
        self.snap.close()


def _percentiles(values: list[float]) -> dict:
    if not values:
        return {"p50": None, "p95": None, "p99": None}
    return {f"p{q}": round(float(np.percentile(values, q)), 2) for q in (50, 95, 99)}


def control_configs(control: str, partition: int | None, policy: Path = SHIPPED_POLICY) -> tuple[dict, dict]:
    """The edge's ``control`` section and each vehicle's for one of ``CONTROLS``."""
    if control not in CONTROLS:
        raise ValueError(f"control must be one of {', '.join(CONTROLS)}, got {control!r}")
    if partition is not None and control != "static":
        raise ValueError(f"a fixed partition (y = {partition}) leaves nothing to decide: it goes with control "
                         f"'static', not {control!r}")
    if control != "static" and not Path(policy).exists():
        raise ValueError(f"control {control!r} needs the policy file {policy} (livemap train-policy)")
    static = {"type": "static", "x": 1, "y": 3 if partition is None else partition}
    edge = {"interval_s": CONTROL_INTERVAL_S, "policy": static}
    vehicle = {"interval_s": CONTROL_INTERVAL_S}
    if control == "head":
        edge["policy"] = {"type": "head", "policy": str(policy), "interval_s": CONTROL_INTERVAL_S}
    elif control == "dhead":
        vehicle["chooser"] = {"type": "dhead", "policy": str(policy)}
    return edge, vehicle


def run_demo(vehicles: int = 4, seconds: float = 10.0, partition: int | None = None, json_path: str | None = None,
             out_dir: Path = Path("out/demo"), progress: bool = True, control: str = "static",
             trace_dir: Path | None = None, data_plane: dict | None = None, ports=None, vehicle_context=None,
             on_start=None, curve: bool = False) -> dict:
    """``trace_dir``: replay this trace rather than the default one; ``data_plane``: the daemons' (default: the
    shipped detector and VAE where they exist, else the oracle). ``ports``: the edge's and the vehicles'
    endpoints (default: free ports on loopback); ``vehicle_context(i, vid)``: a context manager each vehicle is
    started in; ``on_start(unix_s)``: told the common replay start (the testbed demo, tools/emu/demo.py, runs
    the vehicles in network namespaces with these). ``curve``: every socket authenticated and encrypted, with
    throwaway keys (a temporary folder, removed at the end) for the edge, each vehicle and the observer."""
    with tempfile.TemporaryDirectory(prefix="livemap-demo-keys-") as key_dir:
        return _run_demo(vehicles, seconds, partition, json_path, out_dir, progress, control, trace_dir, data_plane,
                         ports, vehicle_context, on_start, KeySet(key_dir) if curve else None)


def _run_demo(vehicles: int, seconds: float, partition: int | None, json_path: str | None, out_dir: Path,
              progress: bool, control: str, trace_dir: Path | None, data_plane: dict | None, ports, vehicle_context,
              on_start, keys: KeySet | None) -> dict:
    edge_control, vehicle_control = control_configs(control, partition)
    trace_dir = ensure_trace(vehicles, seconds, progress) if trace_dir is None else Path(trace_dir)
    trace = open_trace(trace_dir)
    vehicle_ids = trace.vehicles[:vehicles]
    run_dir = out_dir / "run"
    run_dir.mkdir(parents=True, exist_ok=True)
    for old in run_dir.glob("*.jsonl"):  # vehicles append their records: start each demo afresh
        old.unlink()
    ports = ports or LoopbackPorts.allocate()
    endpoints = ports.vehicle_endpoints()
    if data_plane is None:
        data_plane = {"detector": str(SHIPPED_DETECTOR) if SHIPPED_DETECTOR.exists() else "oracle",
                      "features": "vae" if SHIPPED_VAE.exists() else "none"}
        if SHIPPED_VAE.exists():
            data_plane["vae"] = str(SHIPPED_VAE)
    data_plane = {**data_plane, "oracle_trace": str(trace_dir.resolve())}
    edge_config = {"endpoints": ports.edge_endpoints(), "workers": 2, "control": edge_control,
                   "data_plane": data_plane}
    if keys is not None:
        edge_config["security"] = keys.edge_section()
    observer = None
    with Supervisor(run_dir) as supervisor:  # stops the daemons however this block ends (Ctrl-C included)
        try:
            launched_s = time.monotonic()
            supervisor.start(EDGE, edge_config).wait_ready()
            edge_startup_s = time.monotonic() - launched_s
            print(f"livemap demo: the live map is at http://127.0.0.1:{ports.http}/ while the demo runs",
                  file=sys.stderr)
            latent_dim = 0
            if data_plane["features"] == "vae":
                from livemap.features import VaeEncoder

                latent_dim = VaeEncoder(SHIPPED_VAE).latent_dim
            observer = MapObserver(endpoints["deltas"], endpoints["snapshots"],
                                   "latent" if data_plane["features"] == "vae" else data_plane["features"], latent_dim,
                                   keys.client("demo-observer") if keys else None)
            if not observer.wait_connected(10.0):
                raise RuntimeError(f"the demo's observer could not connect to the edge's deltas at {endpoints['deltas']}")
            observer.start()
            margin_s = max(STARTUP_MARGIN_S, 2.0 * edge_startup_s) + 0.5 * len(vehicle_ids)
            start_unix_s = time.time() + margin_s  # all replay the trace in step
            if on_start is not None:
                on_start(start_unix_s)
            vehicles = []
            for index, vid in enumerate(vehicle_ids):
                config = {"vehicle_id": vid, **trace_source(trace_dir, replay="realtime",
                                                            replay_start_unix_s=start_unix_s),
                          "partition": partition, "records": str(run_dir / f"{vid}.jsonl"), "endpoints": endpoints,
                          "control": vehicle_control,
                          # the vehicles share this machine's cores where each would have its own computer:
                          # one onnxruntime thread each, not all cores each
                          "data_plane": {**{k: v for k, v in data_plane.items() if k != "oracle_trace"},
                                         "onnx_threads": 1}}
                if keys is not None:
                    config["security"] = keys.vehicle_section(vid)
                if seconds < trace.meta.get("seconds", seconds):
                    config["max_frames"] = max(1, int(round(seconds * trace.fps)))
                with vehicle_context(index, vid) if vehicle_context else contextlib.nullcontext():
                    vehicles.append(supervisor.start(VEHICLE, config, name=vid))
            start_s = time.monotonic() + (start_unix_s - time.time())
            for vehicle in vehicles:
                late_s = vehicle.wait_ready().ready_at_s - start_s
                if late_s > 0:
                    print(f"livemap demo: {vehicle.name} was ready {late_s:.1f} s after the common replay start: "
                          f"it skips the frames before", file=sys.stderr)
            limit = time.monotonic() + seconds * 3 + 60
            for vehicle in vehicles:
                vehicle.wait(max(1.0, limit - time.monotonic()))
            edge_state = edge_stats(ports.stats_url) or {}
            try:  # the last deltas may still be on their way to the observer
                wait_until(lambda: observer.replica.version >= edge_state.get("map", {}).get("version", 0), 5.0,
                           "the demo's observer to receive the edge's last deltas")
            except TimeoutError as exc:
                print(f"livemap demo: {exc}; scoring the map it has", file=sys.stderr)
            edge_stats_out = edge_stats(ports.stats_url) or edge_state
        finally:
            if observer is not None:
                observer.stop()

    vehicles_out = []
    all_latency: dict[str, list[float]] = {}
    for vid in vehicle_ids:
        records = [json.loads(line) for line in (run_dir / f"{vid}.jsonl").read_text().splitlines() if line.strip()]
        latency = [r["latency_ms"] for r in records if r.get("latency_ms") is not None]
        all_latency[vid] = latency
        vehicles_out.append({"id": vid, "frames": len(records), **decisions(records),
                             "modes": dict(Counter(r.get("mode") for r in records)),
                             "status": dict(Counter(r.get("status") for r in records)),
                             "latency_ms": _percentiles(latency),
                             "bytes_per_frame": round(float(np.mean([r.get("bytes") or 0 for r in records])), 1)
                             if records else 0.0})
    config = EvalConfig()
    accuracy = score_map(trace, vehicle_ids, observer.states_by_t, config)
    result = {"trace": str(trace_dir), "partition": partition, "curve": keys is not None,
              "control": {"mode": control, "interval_s": CONTROL_INTERVAL_S,
                          "policy": None if control == "static" else str(SHIPPED_POLICY)},
              "vehicles": vehicles_out, "edge": edge_stats_out,
              "accuracy": {"detected_ratio": accuracy["detected_ratio"], "mota": accuracy["mota"],
                           "idf1": accuracy["idf1"], "steps": accuracy["steps"],
                           "ground_truth": accuracy["ground_truth"]},
              "observer": {"deltas": observer.deltas, "gaps": observer.gaps},
              "data_plane": data_plane}
    _plots(out_dir, all_latency, trace, observer, config.map)
    if json_path:
        write_json_atomic(Path(json_path), result)
    return result


def decisions(records: list[dict]) -> dict:
    """One vehicle's control decisions from its frame records: how many frames were taken under x = 1 and
    x = 0, the share scheduled (None when it took none), and the y of the scheduled ones (counts per y)."""
    x = Counter(r["x"] for r in records if r.get("x") is not None)
    taken = x[0] + x[1]
    return {"x": {"1": x[1], "0": x[0]}, "scheduled_share": round(x[1] / taken, 4) if taken else None,
            "y": {str(y): n for y, n in sorted(Counter(r["y"] for r in records if r.get("x") == 1).items())}}


def score_map(trace, vehicle_ids: list[str], states_by_t: dict[float, list], config: EvalConfig) -> dict:
    """The map the observer saw at each step against the objects that the vehicles which ran could see (not
    those of the trace's other vehicles), with the evaluation's rules."""
    truth = visible_truth(trace, config, vehicles=vehicle_ids)
    world = world_objects(trace)
    steps = [make_step(t, truth.get(t, []), states, world.get(t), config.map) for t, states in sorted(states_by_t.items())]
    return score_steps(steps, config)


def _plots(out_dir: Path, latency: dict[str, list[float]], trace, observer: MapObserver, map_config) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for vid, values in latency.items():
        if values:
            xs = np.sort(values)
            ax.plot(xs, np.arange(1, len(xs) + 1) / len(xs), label=vid)
    ax.set_xlabel("latency (ms): frame start to its delta, on the vehicle's clock")
    ax.set_ylabel("cumulative probability")
    ax.set_title("LiveMap demo: latency per vehicle")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out_dir / "latency_cdf.png", dpi=120)
    plt.close(fig)

    if not observer.states_by_t:
        return
    t_last = max(observer.states_by_t)
    steps = {s["t_s"]: s for s in trace.steps()}
    truth = steps.get(t_last) or steps[max(steps)]
    fig, ax = plt.subplots(figsize=(7, 7))
    gt = np.array([o.center_m for o in truth["objects"].values()])
    ax.scatter(gt[:, 0], gt[:, 1], s=12, facecolors="none", edgecolors="grey", label="ground truth")
    states = reported_view(observer.states_by_t[t_last], t_last, map_config)
    if states:
        pos = np.array([s.position_m for s in states])
        ax.scatter(pos[:, 0], pos[:, 1], s=10, c="tab:red", label="map (reported)")
    ax.set_aspect("equal")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_title(f"map against ground truth at t = {t_last:.1f} s")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out_dir / "top_view.png", dpi=120)
    plt.close(fig)


def format_summary(result: dict) -> str:
    control = result["control"]["mode"]
    who = {"static": "the edge answers a fixed decision", "head": "the edge runs HEAD",
           "dhead": "each vehicle runs D-HEAD from its replica"}[control]
    lines = [f"LiveMap demo on {result['trace']}: {len(result['vehicles'])} vehicles, "
             f"partition {result['partition'] if result['partition'] is not None else 'from the control plane'}, "
             f"control {control} ({who}), "
             + ("CURVE (authenticated, encrypted)" if result.get("curve") else "plain sockets"),
             f"{'vehicle':<8} {'frames':>6} {'x=1':>6} {'y (x=1 frames)':>16} {'p50 ms':>8} {'p95 ms':>8} "
             f"{'p99 ms':>8} {'bytes/frame':>12}"]
    for v in result["vehicles"]:
        lat = v["latency_ms"]
        ys = ",".join(f"{k}:{n}" for k, n in v["y"].items()) or "-"
        share = "-" if v["scheduled_share"] is None else f"{100 * v['scheduled_share']:.0f}%"
        lines.append(f"{v['id']:<8} {v['frames']:>6} {share:>6} {ys:>16} {_fmt(lat['p50']):>8} "
                     f"{_fmt(lat['p95']):>8} {_fmt(lat['p99']):>8} {v['bytes_per_frame']:>12.0f}")
    edge = result["edge"]
    lines.append(f"edge: {edge.get('frames_received')} received, {edge.get('frames_applied')} applied, dropped "
                 f"{edge.get('frames_dropped')}, rejected {edge.get('messages_rejected')}")
    acc = result["accuracy"]
    lines.append(f"map against ground truth: detected ratio {_fmt(acc['detected_ratio'], '.3f')}, "
                 f"MOTA {_fmt(acc['mota'], '.3f')}, IDF1 {_fmt(acc['idf1'], '.3f')} over {acc['steps']} steps")
    return "\n".join(lines)


def _fmt(x, spec: str = ".1f") -> str:
    return "-" if x is None else format(x, spec)
