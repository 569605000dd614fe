"""``livemap profile --testbed P``: the simulator's task profile measured from the running system in the testbed,
under a known link.

For each ``y`` a fresh edge runs in ``P-edge`` and each vehicle in its namespace (``tools.emu.experiment``'s
``run_partition``: fast replay, one frame in flight, so a frame's times are its own). A profile row is one frame
the edge applied, from its vehicle's ledger record: the vehicle's stage times (its upload's ``stage_ms``), the
upload's bytes, the edge's stage times (the ``Result``'s ``edge_ms``: decode, the plane's stages, combination),
the bytes of the delta that named it as they arrived, and what the vehicle measured end to end (``measured_ms``).
The first ``WARMUP_FRAMES`` frames of each vehicle and run are left out (onnxruntime's start-up), and so are
frames without every one of these (dropped, or their delta missed): the count is returned.

The testbed is brought up when it is not (and removed at the end); one that is up is used as it is, with its
vehicles. ``rate_mbit`` sets every vehicle's link (both directions) first; the link the profile states is what tc
holds on the links, read back.
"""

from __future__ import annotations

import datetime as dt
import shlex
import sys
from pathlib import Path

from livemap.partition import PARTITIONS, partition
from tools.emu import shaping
from tools.emu.netns import EmuError, require_root
from tools.emu.testbed import Testbed, down, load_state, require_testbed
from tools.profile import WARMUP_FRAMES, this_machine
from tools.sim.profile import EDGE_COMBINE, LinkInfo, PartitionSamples, Profile

DEFAULT_FRAMES = 12  # per vehicle and y


def samples_from_records(records: list[dict], y: int) -> tuple[PartitionSamples | None, int]:
    """The profile rows of one run's ledger records at ``y`` (None when no frame qualifies) and how many frames
    were left out (warm-up not counted)."""
    row = partition(y)
    onboard_keys = ["acquire", *row.vehicle_stages]
    edge_keys = ["decode", *row.edge_plane_stages, EDGE_COMBINE]
    onboard: dict[str, list[float]] = {k: [] for k in onboard_keys}
    edge: dict[str, list[float]] = {k: [] for k in edge_keys}
    measured: dict[str, list[float]] = {"latency": [], "result": [], "queue": []}
    uplink, downlink = [], []
    by_vehicle: dict[str, list[dict]] = {}
    for r in records:
        by_vehicle.setdefault(r["vehicle_id"], []).append(r)
    left_out = 0
    for vehicle_records in by_vehicle.values():
        for r in sorted(vehicle_records, key=lambda r: r["index"])[WARMUP_FRAMES:]:
            stage_ms, edge_ms = r.get("stage_ms") or {}, r.get("edge_ms") or {}
            if (r["status"] != "applied" or r.get("y") != y or any(f"{k}_ms" not in stage_ms for k in onboard_keys)
                    or any(k not in edge_ms for k in edge_keys) or r.get("delta_bytes") is None
                    or any(r.get(f"{k}_ms") is None for k in measured)):
                left_out += 1
                continue
            for k in onboard_keys:
                onboard[k].append(round(float(stage_ms[f"{k}_ms"]), 4))
            for k in edge_keys:
                edge[k].append(round(float(edge_ms[k]), 4))
            for k in measured:
                measured[k].append(round(float(r[f"{k}_ms"]), 4))
            uplink.append(int(r["bytes"]))
            downlink.append(int(r["delta_bytes"]))
    if not uplink:
        return None, left_out
    return PartitionSamples(onboard_ms=onboard, uplink_bytes=uplink, edge_ms=edge, downlink_bytes=downlink,
                            measured_ms=measured), left_out


def link_info(testbed: Testbed) -> LinkInfo:
    """The vehicles' links as tc holds them: one rate each way for all vehicles, or an error naming the odd one."""
    up_links = [shaping.testbed_links(testbed, k, "up")[0] for k in range(1, testbed.vehicles + 1)]
    down_links = [shaping.testbed_links(testbed, k, "down")[0] for k in range(1, testbed.vehicles + 1)]
    ups, downs = shaping.read_rates(up_links), shaping.read_rates(down_links)
    for name, rates in (("up", ups), ("down", downs)):
        if len(set(rates)) > 1:
            raise EmuError(f"testbed {testbed.prefix}: the vehicles' {name}links differ "
                           f"({', '.join(f'v{k}: {r} Mbit/s' for k, r in enumerate(rates, 1))}): a profile states one "
                           f"link; give --rate-mbit R")
    # netem's delay and loss, where the kernel has it: the same on every link and direction, or no one link
    impairments = {(info["delay_ms"] or 0.0, info["loss_pct"] or 0.0)
                   for info in map(shaping.show_link, up_links + down_links)}
    if len(impairments) > 1:
        raise EmuError(f"testbed {testbed.prefix}: the links' netem delay and loss differ "
                       f"({sorted(impairments)}): a profile states one link")
    ((delay_ms, loss_pct),) = impairments
    return LinkInfo(testbed=testbed.prefix, vehicles=testbed.vehicles, up_mbit=ups[0], down_mbit=downs[0],
                    delay_ms=delay_ms, loss_pct=loss_pct)


def profile_testbed(prefix: str, vehicles: int | None = None, rate_mbit: float | None = None,
                    frames: int = DEFAULT_FRAMES, trace_dir: Path | None = None, detector: str | None = None,
                    features: str | None = None, vae: str | None = None, out_dir: Path = Path("out/profile-testbed"),
                    command: str | None = None, progress: bool = False) -> tuple[Profile, dict[int, int]]:
    """The profile, and per ``y`` the frames left out."""
    from tools.demo import ensure_trace
    from tools.emu.experiment import data_plane_config, run_partition

    require_root("livemap profile --testbed")
    if frames <= WARMUP_FRAMES:
        raise EmuError(f"--max-frames {frames}: more than the {WARMUP_FRAMES} warm-up frames are needed")
    existing = load_state(prefix)
    made = existing is None
    if made:
        testbed = Testbed(prefix, vehicles or 4)
    else:
        testbed = require_testbed(prefix)
        if vehicles is not None and vehicles != testbed.vehicles:
            raise EmuError(f"testbed {prefix} is up with {testbed.vehicles} vehicles, not {vehicles}: leave out "
                           f"--vehicles, or `livemap-emu testbed down --prefix {prefix}` first")
    trace_dir = Path(trace_dir) if trace_dir is not None else ensure_trace(testbed.vehicles, 10.0, progress=False)
    data_plane = data_plane_config(trace_dir, detector, features, vae)
    partitions: dict[int, PartitionSamples] = {}
    left_out: dict[int, int] = {}
    testbed.up()
    try:
        if rate_mbit is not None:
            for k in range(1, testbed.vehicles + 1):
                shaping.set_links(shaping.testbed_links(testbed, k, "both"), rate_mbit=rate_mbit)
        link = link_info(testbed)
        for y in PARTITIONS:
            if progress:
                print(f"profile: y={y} ({testbed.vehicles} vehicles x {frames} frames)", file=sys.stderr, flush=True)
            records = run_partition(testbed, trace_dir, data_plane, y, frames, out_dir / f"y{y}")
            samples, left_out[y] = samples_from_records(records, y)
            if samples is None:
                raise EmuError(f"y={y}: no frame was applied with its times and delta ({len(records)} records, "
                               f"{out_dir / f'y{y}'}): see the logs there")
            partitions[y] = samples
    finally:
        if made:
            down(prefix, quiet=True)
    machine = this_machine(_providers())
    profile = Profile(command=command or shlex.join(["livemap", *sys.argv[1:]]),
                      measured_utc=dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
                      trace=str(trace_dir), detector=str(data_plane["detector"]), features=data_plane["features"],
                      vehicle_hardware=machine, edge_hardware=machine, link=link, partitions=partitions)
    return profile, left_out


def _providers() -> list[str]:
    """The providers the daemons' sessions took (they ran in processes of their own): those of the default
    execution order that onnxruntime has here."""
    import onnxruntime as ort

    from livemap.config import ExecutionConfig
    from livemap.onnx_model import PROVIDER_NAMES

    return [PROVIDER_NAMES[k] for k in ExecutionConfig().providers if PROVIDER_NAMES[k] in ort.get_available_providers()]
