"""``livemap demo --testbed``: the edge and the vehicles in their own namespaces, every frame accounted for."""

from __future__ import annotations

import json

import pytest

from tests.emu_support import skip_without_netns, unique_prefix

KNOWN_STATUSES = {"applied", "dropped", "lost", "local", "skipped"}


@pytest.mark.slow
def test_the_demo_runs_in_the_testbed_with_every_frame_accounted_for(tmp_path):
    skip_without_netns()
    from tools.emu.demo import run_testbed_demo
    from tools.emu.netns import netns_list
    from tools.emu.txpower import TxPowerSchedule, emulated_rates_mbit, load_emulation

    vehicles, seconds, fps = 2, 3.0, 10
    schedule = TxPowerSchedule(steps=[{"dbm": 22, "hold_s": 1.5}, {"dbm": 1, "hold_s": 1.5}])
    prefix = unique_prefix("dm")
    result = run_testbed_demo(vehicles=vehicles, seconds=seconds, partition=3, schedule=schedule,
                              out_dir=tmp_path, progress=False, prefix=prefix)
    assert not [n for n in netns_list() if n.startswith(prefix)]  # the testbed is gone
    frames = int(seconds * fps)
    for v in result["vehicles"]:
        records = [json.loads(l) for l in (tmp_path / "run" / f"{v['id']}.jsonl").read_text().splitlines()]
        assert sorted(r["index"] for r in records) == list(range(frames)), v["id"]  # each frame once
        assert {r["status"] for r in records} <= KNOWN_STATUSES
        assert sum(v["status"].values()) == frames
    edge = result["edge"]
    sent = sum(v["modes"].get("edge", 0) for v in result["vehicles"])
    assert edge["frames_received"] == sent  # what left the vehicles reached the edge's namespace
    by_step = result["testbed"]["by_step"]
    assert sum(row["frames"] for row in by_step) == vehicles * frames
    # the links followed the schedule, from the replay start, with the channel model's rates
    rates = result["testbed"]["rates"]
    model = {d: emulated_rates_mbit(load_emulation(None), d) for d in (22.0, 1.0)}
    assert [(r["vehicle"], r["dbm"]) for r in rates] == [(1, 22.0), (2, 22.0), (1, 1.0), (2, 1.0)]
    for r in rates:
        assert (r["applied_up_mbit"], r["applied_down_mbit"]) == (round(model[r["dbm"]][0], 3),
                                                                  round(model[r["dbm"]][1], 3))
    start = result["testbed"]["replay_start_unix_s"]
    assert [round(r["unix_s"] - start, 1) for r in rates[::2]] == pytest.approx([0.0, 1.5], abs=0.5)
    assert (tmp_path / "latency_vs_rate.png").stat().st_size > 10_000
