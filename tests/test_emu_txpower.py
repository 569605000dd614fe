"""``livemap-emu txpower``: schedules, ``iw`` commands, and the emulation through the simulator's channel model."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.emu_support import ROOT, emu, make_testbed  # noqa: F401 (a fixture)

PAPER_SWEEP_DBM = [1, 4, 7, 10, 13, 16, 19, 22]


def test_the_shipped_schedule_is_the_papers_sweep():
    from tools.emu.txpower import load_schedule

    schedule = load_schedule(ROOT / "config" / "txpower.yaml")
    assert [s.dbm for s in schedule.step_list()] == PAPER_SWEEP_DBM
    assert schedule.repeat == 0 and {s.hold_s for s in schedule.step_list()} == {10.0}


def test_dry_run_prints_the_iw_commands_with_their_times():
    result = emu("txpower", "--dev", "wlan9", "--schedule", str(ROOT / "config" / "txpower.yaml"), "--dry-run")
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines() == [f"+{10 * i}s iw dev wlan9 set txpower fixed {100 * dbm}"
                                          for i, dbm in enumerate(PAPER_SWEEP_DBM)] + ["(then again, forever)"]
    assert "wlan9 is not an nl80211 wireless interface here" in result.stderr


def test_a_device_without_nl80211_is_refused():
    result = emu("txpower", "--dev", "lo", "--dbm", "10")
    assert result.returncode == 2
    assert result.stderr.strip() == (
        "livemap-emu: error: --dev lo is not an nl80211 wireless interface (no /sys/class/net/lo/phy80211): iw cannot "
        "set its transmit power; use --emulate --testbed P to emulate the schedule")


@pytest.mark.parametrize("text, message", [
    ("steps: []", "steps"),
    ("sweep: {from_dbm: 1, to_dbm: 22, step_dbm: 0, hold_s: 1}", "step_dbm"),
    ("steps: [{dbm: 3, hold_s: 1}]\nsweep: {from_dbm: 1, to_dbm: 2, step_dbm: 1, hold_s: 1}", "exactly one"),
    ("steps: [{dbm: 3, hold: 1}]", "hold"),
])
def test_bad_schedules_name_the_key(tmp_path, text, message):
    path = tmp_path / "s.yaml"
    path.write_text(text)
    result = emu("txpower", "--dev", "wlan9", "--schedule", str(path), "--dry-run")
    assert result.returncode == 2 and str(path) in result.stderr and message in result.stderr, result.stderr


class _Clock:
    def __init__(self):
        self.now = 100.0

    def monotonic(self):
        return self.now

    def time(self):
        return self.now

    def sleep(self, s):
        self.now += s


def test_a_radio_is_stepped_at_each_steps_time(monkeypatch):
    from tools.emu import txpower

    clock = _Clock()
    commands = []
    monkeypatch.setattr(txpower, "time", clock)
    monkeypatch.setattr(txpower, "check_wireless", lambda dev: None)
    monkeypatch.setattr(txpower, "require_tool", lambda *a: None)
    monkeypatch.setattr(txpower, "require_net_admin", lambda *a: None)
    monkeypatch.setattr(txpower, "run", lambda cmd: commands.append((clock.now - 100.0, cmd)))
    schedule = txpower.TxPowerSchedule(steps=[{"dbm": 22, "hold_s": 5}, {"dbm": 1.5, "hold_s": 2}], repeat=2)
    assert txpower.step_radio("wlan0", schedule, sleep=clock.sleep) == 0
    assert commands == [(0.0, ["iw", "dev", "wlan0", "set", "txpower", "fixed", "2200"]),
                        (5.0, ["iw", "dev", "wlan0", "set", "txpower", "fixed", "150"]),
                        (7.0, ["iw", "dev", "wlan0", "set", "txpower", "fixed", "2200"]),
                        (12.0, ["iw", "dev", "wlan0", "set", "txpower", "fixed", "150"])]
    assert clock.now - 100.0 == 14.0  # the last step held its 2 s too


def _hand_rates_mbit(dbm: float, distance_m: float = 50.0) -> tuple[float, float]:
    """TR 38.901 UMi street canyon NLOS at 5 GHz (h_BS 10 m, h_UT 1.5 m, inside the breakpoint), 20 MHz of
    noise (-174 dBm/Hz, noise figures 7 dB at the access point and 9 dB at the vehicle), Shannon capped at
    5.5547 bit/s/Hz: written out here, not through livemap.channel."""
    d3d = math.hypot(distance_m, 10.0 - 1.5)
    pl_los = 32.4 + 21 * math.log10(d3d) + 20 * math.log10(5.0)
    pl_nlos = 35.3 * math.log10(d3d) + 22.4 + 21.3 * math.log10(5.0)
    loss_db = max(pl_los, pl_nlos)
    rates = []
    for noise_figure_db in (7.0, 9.0):
        sinr_db = dbm - loss_db - (-174 + 10 * math.log10(20e6) + noise_figure_db)
        rates.append(min(math.log2(1 + 10 ** (sinr_db / 10)), 5.5547) * 20.0)
    return rates[0], rates[1]


@pytest.mark.parametrize("dbm", [1.0, 10.0, 22.0])
def test_emulated_rates_are_the_channel_models(dbm):
    from tools.emu.txpower import emulated_rates_mbit, load_emulation

    up, down = emulated_rates_mbit(load_emulation(None), dbm)
    assert (up, down) == pytest.approx(_hand_rates_mbit(dbm), rel=1e-9)


def test_emulation_keys_can_be_set():
    from tools.emu.txpower import emulated_rates_mbit, load_emulation

    near = emulated_rates_mbit(load_emulation(None, ["distance_m=20"]), 1.0)
    assert near == pytest.approx(_hand_rates_mbit(1.0, 20.0), rel=1e-9)
    assert load_emulation(None, ["channel.carrier_ghz=2.4"]).channel.bandwidth_mhz == 20.0  # the others stay


def test_emulate_follows_a_schedule_on_the_testbed(make_testbed, tmp_path):
    """The rates tc holds over time, read by this test while the schedule runs, are the channel model's for the
    step of that time."""
    from tools.emu.shaping import show_link, testbed_links
    from tools.emu.txpower import emulated_rates_mbit, load_emulation

    testbed = make_testbed(2, "tx")
    steps_dbm, hold_s = [1.0, 10.0, 22.0], 1.5
    schedule = tmp_path / "s.yaml"
    schedule.write_text("steps:\n" + "".join(f"  - {{dbm: {d}, hold_s: {hold_s}}}\n" for d in steps_dbm))
    log = tmp_path / "applied.jsonl"
    proc = subprocess.Popen([sys.executable, "-m", "tools.emu.cli", "txpower", "--emulate", "--testbed", testbed.prefix,
                             "--vehicle", "2", "--schedule", str(schedule), "--log", str(log)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    up_link, down_link = testbed_links(testbed, 2, "both")
    samples = []  # (monotonic s, up Mbit/s, down Mbit/s)
    deadline = time.monotonic() + 60.0
    while proc.poll() is None and time.monotonic() < deadline:
        samples.append((time.monotonic(), show_link(up_link)["rate_mbit"], show_link(down_link)["rate_mbit"]))
        time.sleep(0.05)
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    model = [emulated_rates_mbit(load_emulation(None), d) for d in steps_dbm]
    expected = [(round(u, 3), round(d, 3)) for u, d in model]  # tc holds whole kbit/s
    for column in (1, 2):  # up, then down: each read on its own (the two links change one after the other)
        seen = [sample[column] for sample in samples if sample[column] is not None]
        runs = [seen[0]] + [b for a, b in zip(seen, seen[1:]) if b != a]
        assert runs == [rates[column - 1] for rates in expected]
        # each step's rate came its hold time after the one before, as far as the samples tell: a change happened
        # between the last sample of the old rate and the first of the new one, and under load one `tc` reading
        # can take a while, so the window, not a fixed tolerance, bounds it; the last rate stays when the schedule
        # ends (as a radio keeps its last power)
        windows = []  # (last time the previous rate was seen, first time this rate was seen), per change
        for previous, rates in zip(expected, expected[1:]):
            first_new = min(t for t, *r in samples if r[column - 1] == rates[column - 1])
            last_old = max(t for t, *r in samples if r[column - 1] == previous[column - 1] and t < first_new)
            windows.append((last_old, first_new))
        (old1, new1), (old2, new2) = windows
        assert new1 - old1 < hold_s and new2 - old2 < hold_s  # sampled often enough to tell the steps apart
        assert old2 - new1 - 0.1 <= hold_s <= new2 - old1 + 0.1  # 0.1 s: the schedule's own timer
        assert samples[-1][column] == expected[-1][column - 1]
    records = [json.loads(line) for line in log.read_text().splitlines()]
    assert [(r["dbm"], r["vehicle"]) for r in records] == [(d, 2) for d in steps_dbm]
    assert [(r["applied_up_mbit"], r["applied_down_mbit"]) for r in records] == expected
    # the first step also shapes the links (several `tc` runs, slow under load); the later ones keep the schedule's
    # own clock, so a slow first step does not shift them
    assert 0.0 <= records[0]["t_s"] < hold_s
    assert [r["t_s"] for r in records[1:]] == pytest.approx([hold_s, 2 * hold_s], abs=0.25)
    assert show_link(testbed_links(testbed, 1, "up")[0])["ours"] is False  # v1 was not named
