"""Profiles measured through the testbed (``livemap profile --testbed``): the times they are made of, filled by the
edge (``Result.edge_ms``, ``queue_ms``), recorded by the vehicle's ledger, turned into profile rows, and the whole
run end to end in network namespaces (root; skipped with the reason otherwise)."""

from __future__ import annotations

import collections

import pytest

from edge_server.owner import MapOwner, Reply
from edge_server.stats import Stats
from edge_server.workers import INTERNAL_LIMITS
from livemap import wire
from livemap.codec import encode_arrays
from livemap.config import EdgeConfig
from livemap.partition import PARTITIONS, partition
from tests.emu_support import make_testbed, skip_without_netns, unique_prefix  # noqa: F401 (a fixture)
from tests.test_edge_server import fixed_plane, make_frame
from tools.sim.profile import EDGE_COMBINE
from vehicle_agent.ledger import FrameLedger, FrameRecord

EPOCH = "e" * 16
MS = 1_000_000  # ns


def _upload(index: int, y: int) -> wire.Upload:
    inter = fixed_plane().vehicle_stages(make_frame(index), y)
    return wire.decode(wire.encode(wire.Upload(index, inter)), expect=(wire.Upload,))


def _results(out: list) -> list[wire.Result]:
    return [o.record for o in out if isinstance(o, Reply)]


class HeldWorkers:
    """One worker slot whose jobs wait until the test answers them."""

    def __init__(self):
        self.jobs: dict[int, wire.WorkerJob] = {}

    def least_loaded(self):
        return "w" if not self.jobs else None

    def submit(self, worker, seq, received_s, deadline_s, inter) -> bool:
        self.jobs[seq] = wire.WorkerJob(seq, received_s, deadline_s, tuple(inter))
        return True


def test_the_owner_times_its_own_stages_and_the_frames_wait():
    owner = MapOwner(EdgeConfig(), fixed_plane(), EPOCH, Stats(EPOCH, now_s=0.0))
    assert owner.upload(b"v0", "v0", _upload(1, 3), 10.0) == []
    (result,) = _results(owner.step(10.25, HeldWorkers()))  # y = 3: no worker stage, the owner's own
    assert result.status == "applied" and list(result.edge_ms) == ["decode", "combine"]
    assert all(ms > 0.0 for ms in result.edge_ms.values())
    assert result.queue_ms == 250.0  # arrival 10.0 to its turn at 10.25; its stages ran after
    # on the wire to the vehicle, exactly
    assert wire.decode(wire.encode(result)) == result


def test_a_workers_stage_times_reach_the_vehicle_and_its_time_at_the_worker_is_not_queue():
    plane = fixed_plane()
    owner = MapOwner(EdgeConfig(), plane, EPOCH, Stats(EPOCH, now_s=0.0))
    workers = HeldWorkers()
    owner.upload(b"v0", "v0", _upload(1, 1), 10.0)
    assert owner.step(10.02, workers) == [] and list(workers.jobs) == [1]
    obs, proposals, version = plane.edge_stages(workers.jobs[1].intermediate)
    times = {"decode": 1.5, "detect": 20.0, "project": 0.5}
    sent = wire.encode(wire.WorkerResult(1, None, 22.0, obs, proposals, version, None, times), compress=False)
    owner.worker_done(1, wire.decode_worker(sent, INTERNAL_LIMITS, expect=(wire.WorkerResult,)))
    (result,) = _results(owner.step(10.1, workers))
    assert result.status == "applied" and list(result.edge_ms) == ["decode", "detect", "project", "combine"]
    assert {k: result.edge_ms[k] for k in times} == times and result.edge_ms["combine"] > 0.0
    assert result.queue_ms == pytest.approx(100.0 - 22.0, abs=1e-9)  # 100 ms at the edge, 22 of them computing


def test_a_frame_dropped_before_its_stages_has_its_wait_and_no_stage_times():
    owner = MapOwner(EdgeConfig(deadline_s=0.5), fixed_plane(), EPOCH, Stats(EPOCH, now_s=0.0))
    owner.upload(b"v0", "v0", _upload(1, 1), 10.0)
    (result,) = _results(owner.step(10.75, HeldWorkers()))
    assert (result.status, result.reason, result.edge_ms, result.queue_ms) == ("dropped", "deadline", None, 750.0)


@pytest.mark.parametrize("edge_ms", [{"verify": 1.0}, {"detect": -1.0}, {"detect": float("nan")}, [1.0]])
def test_a_worker_result_with_bad_stage_times_is_a_rejection(edge_ms):
    h, a = wire.WorkerResult(4, "deadline").to_wire()
    frames = [wire.WORKER_PROTOCOL, bytes([wire.WORKER_RESULT]), *encode_arrays({**h, "edge_ms": edge_ms}, a)]
    with pytest.raises(wire.WireError) as err:
        wire.decode_worker(frames, INTERNAL_LIMITS)
    assert err.value.reason == "bad_header"


def test_the_ledger_records_the_edges_times_the_round_trip_and_the_deltas_size():
    records: list[dict] = []
    ledger = FrameLedger("cav_0", collections.Counter(), records.append)
    ledger.track(FrameRecord("cav_0:4", 4, 0.4, 1, "edge", 100 * MS, 7, {"acquire_ms": 1.0, "detect_ms": 9.0},
                             33_000, 112 * MS, x=1))
    ledger.on_result(wire.Result("cav_0:4", 7, "applied", None, 3, "e1", {"decode": 1.0, "combine": 2.0}, 4.5),
                     161_500_000, lambda v, e: False, 0)
    ledger.on_delta(["cav_0:4"], 170 * MS, nbytes=812)
    (record,) = records
    assert {k: record[k] for k in ("latency_ms", "edge_ms", "queue_ms", "result_ms", "delta_bytes")} == \
        {"latency_ms": 70.0, "edge_ms": {"decode": 1.0, "combine": 2.0}, "queue_ms": 4.5, "result_ms": 49.5,
         "delta_bytes": 812}
    # an edge that tells no times (an older one's Result): the record has none of these keys
    ledger.track(FrameRecord("cav_0:5", 5, 0.5, 1, "edge", 200 * MS, 8, {}, 10, 205 * MS, x=1))
    ledger.on_result(wire.Result("cav_0:5", 8, "dropped", "deadline", 3, "e1"), 260 * MS, lambda v, e: False, 0)
    assert "edge_ms" not in records[1] and "result_ms" not in records[1]


def _record(vid: str, index: int, y: int, status: str = "applied", delta_bytes: int | None = 800) -> dict:
    row = partition(y)
    return {"vehicle_id": vid, "frame_id": f"{vid}:{index}", "index": index, "y": y, "status": status,
            "stage_ms": {"acquire_ms": 1.0 + index, **{f"{s}_ms": 10.0 * index for s in row.vehicle_stages}},
            "bytes": 1000 + index, "latency_ms": 50.0 + index, "result_ms": 40.0 + index, "queue_ms": 2.0,
            "edge_ms": {"decode": 0.5, **{s: 3.0 for s in row.edge_plane_stages}, "combine": 0.25},
            "delta_bytes": delta_bytes}


def test_profile_rows_are_the_applied_frames_after_the_warm_up_each_with_all_its_times():
    from tools.emu.profile import samples_from_records
    from tools.profile import WARMUP_FRAMES

    assert WARMUP_FRAMES == 2
    records = [_record("a", k, 1) for k in (3, 0, 1, 2)] + [_record("b", 0, 1), _record("b", 1, 1),
                                                            _record("b", 2, 1, "dropped"), _record("b", 3, 1),
                                                            _record("b", 4, 1, delta_bytes=None)]
    samples, left_out = samples_from_records(records, 1)
    assert left_out == 2  # b:2 dropped, b:4 without its delta
    assert samples.onboard_ms == {"acquire": [3.0, 4.0, 4.0], "detect": [20.0, 30.0, 30.0]}
    assert samples.edge_ms == {"decode": [0.5] * 3, "project": [3.0] * 3, "extract": [3.0] * 3,
                               EDGE_COMBINE: [0.25] * 3}
    assert (samples.uplink_bytes, samples.downlink_bytes) == ([1002, 1003, 1003], [800] * 3)
    assert samples.measured_ms == {"latency": [52.0, 53.0, 53.0], "result": [42.0, 43.0, 43.0],
                                   "queue": [2.0, 2.0, 2.0]}
    assert samples_from_records([_record("a", k, 1) for k in range(2)], 1) == (None, 0)


@pytest.mark.parametrize("args, message", [
    (["--trace", "x", "--rate-mbit", "5"], "--vehicles and --rate-mbit go with --testbed PREFIX"),
    (["--testbed", "p", "--from", "x.yaml"], "give --testbed (measure there) or --from PROFILE (derive), not both")])
def test_the_cli_takes_the_testbeds_flags_only_with_a_testbed(tmp_path, capsys, args, message):
    from tools.cli import main

    assert main(["profile", "--out", str(tmp_path / "p.yaml"), *args]) == 2
    assert capsys.readouterr().err.strip() == f"livemap: error: {message}"


# ----------------------------------------------------------------------------------------- in the testbed (root)


def test_a_profile_states_the_links_as_tc_holds_them(make_testbed):
    from tools.emu import shaping
    from tools.emu.netns import EmuError
    from tools.emu.profile import link_info

    testbed = make_testbed(2, "pl")
    info = link_info(testbed)
    assert (info.up_mbit, info.down_mbit, info.vehicles) == (None, None, 2)  # unshaped veths
    for k in (1, 2):
        shaping.set_links(shaping.testbed_links(testbed, k, "up"), rate_mbit=5.0)
        shaping.set_links(shaping.testbed_links(testbed, k, "down"), rate_mbit=8.0)
    assert link_info(testbed).model_dump() == {"testbed": testbed.prefix, "vehicles": 2, "up_mbit": 5.0,
                                               "down_mbit": 8.0, "delay_ms": 0.0, "loss_pct": 0.0}
    shaping.change_rates([(shaping.testbed_links(testbed, 2, "up")[0], 7.0)])
    with pytest.raises(EmuError, match=r"the vehicles' uplinks differ \(v1: 5.0 Mbit/s, v2: 7.0 Mbit/s\)"):
        link_info(testbed)


@pytest.mark.slow
def test_livemap_profile_testbed_measures_every_y_through_the_shaped_link(tmp_path):
    skip_without_netns()
    from tools.emu.netns import netns_list
    from tools.emu.profile import profile_testbed
    from tools.sim.profile import load_profile, save_profile

    prefix, rate_mbit, frames = unique_prefix("pf"), 20.0, 4
    profile, left_out = profile_testbed(prefix, vehicles=1, rate_mbit=rate_mbit, frames=frames, detector="oracle",
                                        features="none", out_dir=tmp_path / "runs", command="test")
    assert not [n for n in netns_list() if n.startswith(prefix)]  # it made the testbed, and removed it
    assert profile.link.model_dump() == {"testbed": prefix, "vehicles": 1, "up_mbit": rate_mbit,
                                         "down_mbit": rate_mbit, "delay_ms": 0.0, "loss_pct": 0.0}
    assert left_out == {y: 0 for y in PARTITIONS}
    for y in PARTITIONS:
        samples, row = profile.partitions[y], partition(y)
        assert samples.frames == frames - 2  # the warm-up left out
        assert list(samples.onboard_ms) == ["acquire", *row.vehicle_stages]
        assert list(samples.edge_ms) == ["decode", *row.edge_plane_stages, EDGE_COMBINE]
        for k in range(samples.frames):
            # A result cannot come back sooner than its upload crosses the link (htb lets a burst of a few kB by)
            floor_ms = samples.uplink_bytes[k] * 8 / (rate_mbit * 1e6) * 1e3
            assert samples.measured_ms["result"][k] >= 0.9 * floor_ms, (y, k)
            onboard_ms = sum(samples.onboard_ms[s][k] for s in samples.onboard_ms)
            assert samples.measured_ms["latency"][k] >= onboard_ms + 0.9 * floor_ms, (y, k)
    # y = 0 ships the images: hundreds of kB, seconds' worth of ms at this rate floor
    assert min(profile.partitions[0].uplink_bytes) > 100_000
    path = tmp_path / "p.yaml"
    save_profile(profile, path)
    assert load_profile(path) == profile
