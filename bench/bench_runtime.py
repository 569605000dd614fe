"""Benchmark: the runtime on loopback, real processes, measured in one run.

1. End-to-end latency (frame start to its delta, on the vehicle's clock) p50/p99 for 4 vehicles replaying
   the default trace at 10 frames per second, for each partition point y (``livemap demo --partition y``).
2. Edge throughput at y=3 with 50 vehicles sending as fast as their in-flight bound allows (aim: at least
   1,000 frames per second applied on this 2-core machine).
3. The vehicle daemon's peak memory (VmHWM) without torch (aim: at most 300 MB RSS).

    .venv/bin/python bench/bench_runtime.py [--only latency|throughput|memory] [--seconds 10] [--json PATH]
"""

from __future__ import annotations

import argparse
import heapq
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from livemap import wire
from livemap.detection import OracleDetector
from livemap.pipeline import DataPlane, Intermediate, oracle_detect
from livemap.trace import open_trace
from tools.demo import ensure_trace, run_demo
from tools.processes import EDGE, VEHICLE, LoopbackPorts, Supervisor, edge_stats, trace_source, wait_until

THROUGHPUT_AIM_FPS = 1000.0
MEMORY_AIM_MB = 300.0


def latency(seconds: float) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for y in range(5):
            result = run_demo(vehicles=4, seconds=seconds, partition=y, out_dir=Path(tmp) / f"y{y}", progress=False)
            lat = [v["latency_ms"] for v in result["vehicles"]]
            p50 = float(np.median([v["p50"] for v in lat if v["p50"] is not None]))
            p99 = float(np.max([v["p99"] for v in lat if v["p99"] is not None]))
            rows.append({"y": y, "latency_p50_ms": round(p50, 2), "latency_p99_ms": round(p99, 2),
                         "bytes_per_frame": round(float(np.mean([v["bytes_per_frame"] for v in result["vehicles"]]))),
                         "frames_applied": result["edge"].get("frames_applied"),
                         "frames_dropped": result["edge"].get("frames_dropped")})
            print(f"  y={y}: p50 {p50:8.1f} ms   p99 {p99:8.1f} ms   {rows[-1]['bytes_per_frame']:>8} B/frame   "
                  f"applied {rows[-1]['frames_applied']}, dropped {rows[-1]['frames_dropped']}")
    return rows


def _stats(url: str) -> dict:
    stats = edge_stats(url)
    if stats is None:
        raise RuntimeError(f"the edge's {url} did not answer")
    return stats


def throughput(seconds: float, n_vehicles: int = 50, in_flight: int = 4, keys=None) -> dict:
    """``keys``: a ``livemap.security.KeySet``: CURVE on every socket (``bench/bench_curve.py``)."""
    import zmq

    trace_dir = ensure_trace(4, 10.0, progress=False)
    trace = open_trace(trace_dir)
    plane = DataPlane(oracle_detect(OracleDetector()))
    frames = list(heapq.merge(*[trace.frames(v) for v in trace.vehicles], key=lambda f: (f.t_s, f.vehicle_id)))
    intermediates = [plane.vehicle_stages(f, 3) for f in frames[:200]]
    ports = LoopbackPorts.allocate()
    upload = ports.vehicle_endpoints()["upload"]
    with tempfile.TemporaryDirectory() as tmp, Supervisor(tmp) as supervisor:
        config = {"endpoints": ports.edge_endpoints(), "workers": 1, "queue_size": 4096, "deadline_s": 5.0}
        if keys is not None:
            config["security"] = keys.edge_section()
        supervisor.start(EDGE, config).wait_ready()
        ctx = zmq.Context.instance()
        sockets = []
        try:
            url = ports.stats_url
            poller = zmq.Poller()
            for k in range(n_vehicles):
                s = ctx.socket(zmq.DEALER)
                s.setsockopt(zmq.LINGER, 0)
                if keys is None:
                    s.setsockopt(zmq.IDENTITY, f"bench_{k}".encode())
                else:  # the edge knows it by its key's name
                    keys.client(f"bench_{k}").client(s)
                s.connect(upload)
                poller.register(s, zmq.POLLIN)
                sockets.append(s)
            wait_until(lambda: _stats(url)["counters"].get("connections_accepted", 0) >= n_vehicles, 30.0,
                       f"the edge to accept {n_vehicles} connections")
            outstanding = [0] * n_vehicles
            seq = [0] * n_vehicles
            offsets = np.arange(n_vehicles) * 400.0  # each vehicle in its own part of the city

            def send(k: int) -> None:
                inter = intermediates[seq[k] % len(intermediates)]
                arrays = dict(inter.arrays)
                arrays["positions"] = inter.arrays["positions"] + np.float32([offsets[k], 0.0, 0.0])
                header = {**inter.header, "vehicle_id": f"bench_{k}", "frame_id": f"bench_{k}:{seq[k]}",
                          "index": seq[k], "t_s": seq[k] * 0.1}
                sockets[k].send_multipart(wire.encode(wire.Upload(seq[k], Intermediate(header, arrays))))
                seq[k] += 1
                outstanding[k] += 1

            for k in range(n_vehicles):
                for _ in range(in_flight):
                    send(k)
            start_stats = _stats(url)
            t0 = time.monotonic()
            socket_index = {s: k for k, s in enumerate(sockets)}
            while time.monotonic() - t0 < seconds:
                for s, _ in poller.poll(50):
                    k = socket_index[s]
                    while True:
                        try:
                            msg = wire.decode(s.recv_multipart(zmq.NOBLOCK))
                        except zmq.Again:
                            break
                        if isinstance(msg, wire.Result):
                            outstanding[k] -= 1
                            send(k)
            elapsed = time.monotonic() - t0
            end_stats = _stats(url)
        finally:
            for s in sockets:
                s.close()
    applied = end_stats["frames_applied"] - start_stats["frames_applied"]
    fps = applied / elapsed
    result = {"vehicles": n_vehicles, "seconds": round(elapsed, 2), "frames_applied": applied,
              "applied_fps": round(fps, 1), "aim_fps": THROUGHPUT_AIM_FPS, "ratio_to_aim": round(fps / THROUGHPUT_AIM_FPS, 2),
              "dropped": end_stats.get("frames_dropped"), "map_objects": end_stats.get("map", {}).get("objects")}
    print(f"  {n_vehicles} vehicles at y=3: {fps:.0f} frames/s applied ({result['ratio_to_aim']:.2f}x the "
          f"{THROUGHPUT_AIM_FPS:.0f} aim); dropped {result['dropped']}")
    return result


def memory(seconds: float) -> dict:
    trace_dir = ensure_trace(4, 10.0, progress=False)
    endpoints = LoopbackPorts.allocate().vehicle_endpoints()  # nothing listens: the vehicle runs alone
    with tempfile.TemporaryDirectory() as tmp, Supervisor(tmp) as supervisor:
        config = {"vehicle_id": "cav_0", **trace_source(trace_dir, replay="realtime"),
                  "partition": 3, "max_frames": max(1, int(seconds * 10)), "edge_timeout_s": 1.0,
                  "endpoints": endpoints}
        vehicle = supervisor.start(VEHICLE, config)
        peak_kb = 0
        torch = False
        while vehicle.running:
            try:
                status = Path(f"/proc/{vehicle.pid}/status").read_text()
                maps = Path(f"/proc/{vehicle.pid}/maps").read_text()
            except OSError:
                break
            for line in status.splitlines():
                if line.startswith("VmHWM:"):
                    peak_kb = max(peak_kb, int(line.split()[1]))
            torch = torch or "libtorch" in maps
            time.sleep(0.2)  # the sampling interval of the peak
        vehicle.wait(10.0)
    mb = peak_kb / 1024
    print(f"  vehicle daemon (no edge: runs everything locally, worst case): peak RSS {mb:.0f} MB "
          f"({mb / MEMORY_AIM_MB:.2f}x the {MEMORY_AIM_MB:.0f} MB aim); torch loaded: {torch}")
    return {"peak_rss_mb": round(mb, 1), "aim_mb": MEMORY_AIM_MB, "torch_loaded": torch}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=("latency", "throughput", "memory"))
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--json")
    args = parser.parse_args()
    result = {}
    if args.only in (None, "latency"):
        print("end-to-end latency, 4 vehicles at 10 fps, loopback")
        result["latency"] = latency(args.seconds)
    if args.only in (None, "throughput"):
        print("edge throughput")
        result["throughput"] = throughput(args.seconds)
    if args.only in (None, "memory"):
        print("vehicle daemon memory")
        result["memory"] = memory(args.seconds)
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
