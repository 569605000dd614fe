"""Benchmark: what CURVE costs, with and without it side by side in one run (real daemons, real sockets, loopback).

1. Upload-to-delta latency: one client uploads a frame of the default trace at ``--latency-y`` (3: a few hundred
   bytes; 0: the whole RGB-D frame, the edge detecting from the trace's ground truth), waits for the DELTA that
   names it on its SUB, then sends the next (the network and the edge's part of the paper's latency; no
   vehicle compute). p50/p95/p99 over ``--frames`` frames.
2. Edge throughput: ``bench_runtime``'s 50 vehicles at y = 3, each as many frames in flight as its bound allows.
3. With ``--demo``: ``livemap demo`` at y = 3 (4 vehicle daemons, the paper's latency on their own clocks).

The plain and the CURVE edge alternate for ``--rounds`` rounds (a loaded machine drifts: each round pairs the
two under the same load); the ratios are CURVE / plain per round and over all rounds.

    .venv/bin/python bench/bench_curve.py [--frames 300] [--latency-y 3] [--seconds 10] [--rounds 2] [--demo]
        [--json PATH]
"""

from __future__ import annotations

import argparse
import heapq
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zmq

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_runtime  # noqa: E402 -- the throughput measurement, run here under both security settings

from livemap import wire  # noqa: E402
from livemap.detection import OracleDetector  # noqa: E402
from livemap.pipeline import DataPlane, Intermediate, oracle_detect  # noqa: E402
from livemap.security import KeySet, curve_client  # noqa: E402
from livemap.trace import open_trace  # noqa: E402
from tools.demo import ensure_trace, run_demo  # noqa: E402
from tools.processes import EDGE, LoopbackPorts, Supervisor  # noqa: E402

MODES = ("plain", "curve")
WAIT_S = 10.0


def _intermediates(n: int, y: int = 3) -> list[Intermediate]:
    """The default trace's first ``n`` frames at ``y``: all vehicles' at y = 3, the first vehicle's below (the
    edge's oracle finds a frame's ground truth by its vehicle and index, which the uploads then keep)."""
    trace = open_trace(ensure_trace(4, 10.0, progress=False))
    plane = DataPlane(oracle_detect(OracleDetector()))
    vehicles = trace.vehicles if y == 3 else trace.vehicles[:1]
    frames = heapq.merge(*[trace.frames(v) for v in vehicles], key=lambda f: (f.t_s, f.vehicle_id))
    return [plane.vehicle_stages(f, y) for _, f in zip(range(n), frames)]


def latency(n_frames: int, keys: KeySet | None, intermediates: list[Intermediate]) -> dict:
    """Upload -> DELTA naming it, one frame at a time, through a real edge."""
    ports = LoopbackPorts.allocate()
    ep = ports.vehicle_endpoints()
    own_ids = intermediates[0].header["y"] < 3  # the oracle looks frames up by their vehicle and index
    name = intermediates[0].header["vehicle_id"] if own_ids else "bench_lat"
    client_keys = keys.client(name) if keys else None
    with tempfile.TemporaryDirectory() as tmp, Supervisor(tmp) as supervisor:
        # y = 0: the edge's oracle detects from the default trace's ground truth; its frames keep their own ids
        config = {"endpoints": ports.edge_endpoints(), "workers": 1, "deadline_s": 5.0,
                  "data_plane": {"detector": "oracle", "oracle_trace": str(ensure_trace(4, 10.0, progress=False))}}
        if keys is not None:
            config["security"] = keys.edge_section()
        supervisor.start(EDGE, config).wait_ready()
        ctx = zmq.Context()
        dealer, sub = ctx.socket(zmq.DEALER), ctx.socket(zmq.SUB)
        try:
            for sock in (dealer, sub):
                sock.setsockopt(zmq.LINGER, 0)
                curve_client(sock, client_keys)
            if keys is None:
                dealer.setsockopt(zmq.IDENTITY, name.encode())
            sub.setsockopt(zmq.SUBSCRIBE, b"")
            dealer.connect(ep["upload"])
            sub.connect(ep["deltas"])
            seq = 0

            def once() -> float | None:
                """One frame's upload-to-delta time in ms (None: no delta within 0.5 s, the SUB not yet joined)."""
                nonlocal seq
                seq += 1
                inter = intermediates[seq % len(intermediates)]
                frame_id = f"{name}:{seq}"
                header = {**inter.header, "vehicle_id": name, "frame_id": frame_id, "t_s": seq * 0.1,
                          "index": inter.header["index"] if own_ids else seq}
                message = wire.encode(wire.Upload(seq, Intermediate(header, inter.arrays)))
                t0 = time.perf_counter()
                dealer.send_multipart(message)
                deadline = t0 + 0.5
                while (left := deadline - time.perf_counter()) > 0:
                    if sub.poll(int(left * 1000) + 1):
                        msg = wire.decode(sub.recv_multipart(), expect=(wire.DeltaMessage,))
                        if frame_id in msg.delta.frames:
                            elapsed_ms = (time.perf_counter() - t0) * 1000.0
                            while dealer.poll(0):
                                dealer.recv_multipart()  # its RESULT
                            return elapsed_ms
                return None

            for _ in range(int(WAIT_S / 0.5)):  # the SUB's subscription reaches the edge a moment after it connects
                if once() is not None:
                    break
            else:
                raise RuntimeError("the benchmark's SUB never received a delta")
            samples = [once() for _ in range(n_frames)]
        finally:
            dealer.close()
            sub.close()
            ctx.term()
    got = [s for s in samples if s is not None]
    p50, p95, p99 = np.percentile(got, [50, 95, 99])
    return {"frames": n_frames, "lost": n_frames - len(got), "p50_ms": round(float(p50), 3),
            "p95_ms": round(float(p95), 3), "p99_ms": round(float(p99), 3),
            "bytes_per_upload": int(np.mean([sum(len(f) for f in wire.encode(wire.Upload(0, i)))
                                             for i in intermediates]))}


def demo_latency(seconds: float, keys: KeySet | None) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        result = run_demo(vehicles=4, seconds=seconds, partition=3, out_dir=Path(tmp), progress=False,
                          curve=keys is not None)
    lat = [v["latency_ms"] for v in result["vehicles"]]
    return {"p50_ms": float(np.median([v["p50"] for v in lat if v["p50"] is not None])),
            "p99_ms": float(np.max([v["p99"] for v in lat if v["p99"] is not None])),
            "applied": result["edge"].get("frames_applied")}


def _ratio(a: float, b: float) -> float | None:
    return round(a / b, 3) if b else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300, help="latency samples per edge")
    parser.add_argument("--latency-y", type=int, default=3, choices=range(4), help="the latency frames' partition")
    parser.add_argument("--seconds", type=float, default=10.0, help="throughput measurement per edge")
    parser.add_argument("--vehicles", type=int, default=50, help="throughput clients")
    parser.add_argument("--rounds", type=int, default=2, help="plain/CURVE pairs, alternating")
    parser.add_argument("--demo", action="store_true", help="also livemap demo at y = 3 both ways (slow)")
    parser.add_argument("--json")
    args = parser.parse_args()
    intermediates = _intermediates(100 if args.latency_y < 3 else 200, args.latency_y)
    rounds = []
    with tempfile.TemporaryDirectory(prefix="bench-curve-keys-") as key_dir:
        keys = KeySet(key_dir)
        for r in range(args.rounds):
            row: dict = {}
            for mode in MODES:
                k = keys if mode == "curve" else None
                print(f"round {r + 1}, {mode}:")
                lat = latency(args.frames, k, intermediates)
                print(f"  upload-to-delta latency p50 {lat['p50_ms']:.2f} ms, p95 {lat['p95_ms']:.2f} ms, "
                      f"p99 {lat['p99_ms']:.2f} ms ({lat['frames']} frames, {lat['lost']} without a delta in 0.5 s, "
                      f"{lat['bytes_per_upload']} B per upload)")
                row[mode] = {"latency": lat, "throughput": bench_runtime.throughput(args.seconds, args.vehicles,
                                                                                    keys=k)}
                if args.demo:
                    row[mode]["demo"] = demo_latency(10.0, k)
                    print(f"  livemap demo y=3: p50 {row[mode]['demo']['p50_ms']:.1f} ms, "
                          f"p99 {row[mode]['demo']['p99_ms']:.1f} ms")
            rounds.append(row)

    def ratios(rows: list[dict]) -> dict:
        def mean(mode, *path):
            values = []
            for row in rows:
                v = row[mode]
                for p in path:
                    v = v[p]
                values.append(v)
            return float(np.mean(values))
        out = {f"latency_{q}": _ratio(mean("curve", "latency", f"{q}_ms"), mean("plain", "latency", f"{q}_ms"))
               for q in ("p50", "p95", "p99")}
        out["throughput"] = _ratio(mean("curve", "throughput", "applied_fps"), mean("plain", "throughput", "applied_fps"))
        if args.demo:
            out["demo_p50"] = _ratio(mean("curve", "demo", "p50_ms"), mean("plain", "demo", "p50_ms"))
        return out

    print("\nCURVE / plain (>1: CURVE slower for latency; <1: fewer frames/s for throughput)")
    print(f"{'':>8} {'lat p50':>8} {'lat p95':>8} {'lat p99':>8} {'fps':>8}   plain fps  curve fps  plain p50  curve p50")
    for r, row in enumerate(rounds):
        q = ratios([row])
        print(f"round {r + 1:<2} {q['latency_p50']:>8} {q['latency_p95']:>8} {q['latency_p99']:>8} {q['throughput']:>8}   "
              f"{row['plain']['throughput']['applied_fps']:>9.0f}  {row['curve']['throughput']['applied_fps']:>9.0f}  "
              f"{row['plain']['latency']['p50_ms']:>9.2f}  {row['curve']['latency']['p50_ms']:>9.2f}")
    overall = ratios(rounds)
    print(f"{'all':<8} {overall['latency_p50']:>8} {overall['latency_p95']:>8} {overall['latency_p99']:>8} "
          f"{overall['throughput']:>8}")
    if args.json:
        Path(args.json).write_text(json.dumps({"rounds": rounds, "ratios": overall}, indent=2) + "\n")


if __name__ == "__main__":
    main()
