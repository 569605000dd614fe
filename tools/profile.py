"""``livemap profile``: measure what one offloading costs at every partition point by running the real data plane
(the daemons' stages, encoder and map) over a trace, into a ``tools.sim.profile.Profile``.

For each ``y`` the trace's frames run in time order through ``DataPlane.vehicle_stages`` (the vehicle's stage
times come from the intermediate's ``stage_ms``), the production encoder (``wire.Upload``: the uplink bytes),
the edge's decoder and its remaining stages one by one (timed), ``LiveMap.apply`` (matching or y = 4's
verification, and combination) and the ``wire.DeltaMessage`` the edge would publish (the downlink bytes).
Vehicle and edge run on this one machine; ``--vehicle-scale`` / ``--edge-scale`` derive other hardware.
"""

from __future__ import annotations

import datetime as dt
import heapq
import platform
import shlex
import sys
import time

from livemap import wire
from livemap.map import LiveMap, LocalMapReplica
from livemap.partition import PARTITIONS, partition
from livemap.trace import open_trace
from tools.evaluate import EvalConfig, build_data_plane, default_detector, default_features
from tools.sim.profile import EDGE_COMBINE, HardwareInfo, PartitionSamples, Profile

WARMUP_FRAMES = 2  # the first frames of a run pay onnxruntime's and the caches' start-up: not a task's cost


def this_machine(onnx_providers: list[str]) -> HardwareInfo:
    from vehicle_agent.platform import probe_hardware

    hw = probe_hardware()
    return HardwareInfo(cpu_model=hw.cpu_model or platform.processor() or None, cpu_cores=hw.cpu_cores,
                        cpu_max_mhz=hw.cpu_max_mhz, gpu_model=None, onnx_providers=onnx_providers)


def _providers(plane) -> list[str]:
    providers: list[str] = []
    for holder in (getattr(plane.detect, "detector", None), getattr(plane.extraction.extract, "__self__", None)):
        session = getattr(holder, "session", None)
        if session is not None:
            providers += [p for p in session.get_providers() if p not in providers]
    return providers


def profile_partition(trace, plane, y: int, max_frames: int | None = None) -> PartitionSamples:
    kind, dim = plane.extraction.kind, plane.extraction.latent_dim
    live = LiveMap(feature_kind=kind, latent_dim=dim)
    replicas = {v: LocalMapReplica(feature_kind=kind, latent_dim=dim) for v in trace.vehicles}
    row = partition(y)
    onboard: dict[str, list[float]] = {"acquire": [], **{s: [] for s in row.vehicle_stages}}
    edge: dict[str, list[float]] = {"decode": [], **{s: [] for s in row.edge_plane_stages}, EDGE_COMBINE: []}
    uplink, downlink = [], []
    frames = heapq.merge(*[trace.frames(v) for v in trace.vehicles], key=lambda f: (f.t_s, f.vehicle_id))
    for k, frame in enumerate(frames):
        if max_frames is not None and k >= max_frames + WARMUP_FRAMES:
            break
        inter = plane.vehicle_stages(frame, y, replicas[frame.vehicle_id])
        shipped = wire.encode(wire.Upload(k + 1, inter))
        t0 = time.perf_counter()
        value = plane.received(wire.decode(shipped, expect=(wire.Upload,)).intermediate)
        times = {"decode": (time.perf_counter() - t0) * 1e3}
        for name in row.edge_plane_stages:
            t0 = time.perf_counter()
            value = plane._run(name, value)
            times[name] = (time.perf_counter() - t0) * 1e3
        t0 = time.perf_counter()
        obs = plane._clean(value.observations())
        proposals = version = None
        if y == 4:
            proposals = [None if p < 0 else int(p) for p in value.proposals]
            proposals, version = (proposals, value.proposals_version) if len(proposals) == len(obs) else (None, None)
        delta = live.apply(obs, proposals, version)
        times[EDGE_COMBINE] = (time.perf_counter() - t0) * 1e3
        published = wire.encode(wire.DeltaMessage(delta, dim, "profile"))
        for replica in replicas.values():
            if not replica.apply(delta):
                replica.load_snapshot(live.snapshot())
        if k < WARMUP_FRAMES:
            continue
        stage_ms = inter.header["stage_ms"]
        for stage in onboard:
            onboard[stage].append(round(float(stage_ms[f"{stage}_ms"]), 4))
        for stage in edge:
            edge[stage].append(round(times[stage], 4))
        uplink.append(sum(len(b) for b in shipped))
        downlink.append(sum(len(b) for b in published))
    if not uplink:
        raise ValueError(f"{trace.path}: fewer than {WARMUP_FRAMES + 1} frames: nothing to profile")
    return PartitionSamples(onboard_ms=onboard, uplink_bytes=uplink, edge_ms=edge, downlink_bytes=downlink)


def profile_trace(trace_dir, detector: str | None = None, features: str | None = None, vae_path: str | None = None,
                  max_frames: int | None = None, progress: bool = False, command: str | None = None) -> Profile:
    from tqdm import tqdm

    trace = open_trace(trace_dir)
    detector = detector or default_detector()
    features = features or default_features()
    plane = build_data_plane(trace, detector, features, vae_path, EvalConfig())
    partitions = {y: profile_partition(trace, plane, y, max_frames)
                  for y in tqdm(PARTITIONS, desc="profile", disable=not progress)}
    machine = this_machine(_providers(plane))
    return Profile(command=command or shlex.join(["livemap", *sys.argv[1:]]),  # as a user types it
                   measured_utc=dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
                   trace=str(trace_dir), detector=str(detector), features=features, vehicle_hardware=machine,
                   edge_hardware=machine, partitions=partitions)


def format_profile(profile: Profile) -> str:
    lines = [f"profile of {profile.trace} ({profile.detector}, features {profile.features}; "
             f"vehicle x{profile.vehicle_scale:g}, edge x{profile.edge_scale:g})"]
    link = profile.link
    if link is not None:
        rate = lambda r: "unshaped" if r is None else f"{r:g} Mbit/s"  # noqa: E731
        lines.append(f"measured in testbed {link.testbed} ({link.vehicles} vehicles): up {rate(link.up_mbit)}, "
                     f"down {rate(link.down_mbit)}; latency: the vehicles' own, frame start to its delta")
    lines.append(f"{'y':>2} {'frames':>6} {'onboard ms':>11} {'uplink B':>10} {'edge ms':>8} {'downlink B':>10}"
                 + (f" {'latency ms':>10}" if link is not None else ""))
    for y, row in profile.summary().items():
        measured = profile.partitions[y].measured_ms
        lines.append(f"{y:>2} {profile.partitions[y].frames:>6} {row['onboard_ms']:>11.2f} {row['uplink_bytes']:>10.0f} "
                     f"{row['edge_ms']:>8.2f} {row['downlink_bytes']:>10.0f}"
                     + (f" {sum(measured['latency']) / len(measured['latency']):>10.1f}" if measured else ""))
    return "\n".join(lines)
