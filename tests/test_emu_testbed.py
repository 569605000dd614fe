"""``livemap-emu testbed``: namespaces, veths and a bridge made and removed without touching the host."""

from __future__ import annotations

import json
import subprocess

import pytest

from tests.emu_support import emu, make_testbed, skip_without_netns, unique_prefix  # noqa: F401 (a fixture)


def _host_view() -> dict:
    """What the host's namespace holds: its interfaces, its qdiscs, and the namespaces."""
    links = sorted(l["ifname"] for l in json.loads(subprocess.run(["ip", "-j", "link", "show"], capture_output=True,
                                                                   text=True, check=True).stdout))
    qdiscs = sorted(f"{q['dev']} {q['kind']} {q['handle']}" for q in json.loads(
        subprocess.run(["tc", "-j", "qdisc", "show"], capture_output=True, text=True, check=True).stdout))
    namespaces = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, check=True).stdout
    return {"links": links, "qdiscs": qdiscs, "namespaces": sorted(l.split()[0] for l in namespaces.splitlines() if l)}


def test_up_then_down_leaves_nothing_behind():
    skip_without_netns()
    from tools.emu.testbed import state_path

    prefix = unique_prefix("ud")
    before = _host_view()
    try:
        up = emu("testbed", "up", "--vehicles", "3", "--prefix", prefix)
        assert up.returncode == 0, up.stderr
        during = _host_view()
        assert sorted(set(during["namespaces"]) - set(before["namespaces"])) == sorted(
            [f"{prefix}-br", f"{prefix}-edge", f"{prefix}-v1", f"{prefix}-v2", f"{prefix}-v3"])
        assert during["links"] == before["links"]  # every veth end was made inside a namespace
        assert during["qdiscs"] == before["qdiscs"]
        shaped = emu("link", "set", "--testbed", prefix, "--vehicle", "2", "--rate-mbit", "7")
        assert shaped.returncode == 0, shaped.stderr
        assert state_path(prefix).exists()
    finally:
        down = emu("testbed", "down", "--prefix", prefix)
    assert down.returncode == 0, down.stderr
    assert down.stdout.startswith(f"testbed {prefix} down: removed {prefix}-br, {prefix}-edge, {prefix}-v1")
    assert _host_view() == before
    assert not state_path(prefix).exists()
    again = emu("testbed", "down", "--prefix", prefix)
    assert (again.returncode, again.stdout.strip()) == (0, f"no testbed {prefix}")


def test_up_is_idempotent_and_hosts_reach_each_other(make_testbed):
    testbed = make_testbed(2)
    again = emu("testbed", "up", "--vehicles", "2", "--prefix", testbed.prefix)
    assert again.returncode == 0 and again.stdout.startswith(f"testbed {testbed.prefix} already up"), again.stderr
    other = emu("testbed", "up", "--vehicles", "3", "--prefix", testbed.prefix)
    assert other.returncode == 2
    assert f"testbed {testbed.prefix} is up with 2 vehicles" in other.stderr
    assert emu("testbed", "addr", "--prefix", testbed.prefix, "edge").stdout.strip() == "10.254.0.1"
    assert emu("testbed", "addr", "--prefix", testbed.prefix, "v2").stdout.strip() == "10.254.0.12"
    bad = emu("testbed", "addr", "--prefix", testbed.prefix, "v3")
    assert bad.returncode == 2 and "has edge, v1, v2" in bad.stderr
    # v2 reaches the edge over the bridge: a TCP connection from one namespace to the other
    code = ("import socket; s=socket.socket(); s.settimeout(5)\n"
            "try:\n s.connect(('10.254.0.1', 9)); print('open')\n"
            "except ConnectionRefusedError: print('refused')\n")
    reached = emu("testbed", "exec", "--prefix", testbed.prefix, "v2", "--", "python3", "-c", code)
    assert reached.stdout.strip() == "refused", reached.stderr  # a RST from the edge's kernel: the path works
    addr = emu("testbed", "exec", "--prefix", testbed.prefix, "v1", "--", "ip", "-4", "-o", "addr", "show", "dev", "eth0")
    assert "10.254.0.11/24" in addr.stdout
    status = json.loads(emu("testbed", "status", "--prefix", testbed.prefix, "--json").stdout)
    assert status[0]["complete"] is True and status[0]["vehicles"] == 2
    assert status[0]["namespaces"][f"{testbed.prefix}-v2"]["interfaces"]["eth0"] == ["10.254.0.12/24"]


def test_down_cleans_a_half_made_testbed():
    skip_without_netns()
    from tools.emu.testbed import Testbed, _write_state, down, state_path

    testbed = Testbed(unique_prefix("hm"), 3)
    _write_state(testbed, complete=False)  # what `up` writes before it makes anything
    try:
        for ns in (testbed.bridge_ns, testbed.ns("edge")):  # then it crashed after two namespaces
            subprocess.run(["ip", "netns", "add", ns], check=True)
        removed = down(testbed.prefix)
    finally:
        for ns in testbed.namespaces:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        state_path(testbed.prefix).unlink(missing_ok=True)
    assert removed == [testbed.bridge_ns, testbed.ns("edge")]
    assert not state_path(testbed.prefix).exists()


def test_namespaces_it_did_not_make_are_refused():
    skip_without_netns()
    prefix = unique_prefix("fo")
    subprocess.run(["ip", "netns", "add", f"{prefix}-edge"], check=True)
    try:
        result = emu("testbed", "up", "--vehicles", "1", "--prefix", prefix)
        assert result.returncode == 2
        assert f"namespaces {prefix}-edge exist but no testbed state" in result.stderr
        assert subprocess.run(["ip", "netns", "pids", f"{prefix}-edge"], capture_output=True).returncode == 0
    finally:
        subprocess.run(["ip", "netns", "del", f"{prefix}-edge"], capture_output=True)


def test_not_root_says_so(monkeypatch):
    from tools.emu import netns
    from tools.emu.netns import EmuError
    from tools.emu.testbed import Testbed

    monkeypatch.setattr(netns.os, "geteuid", lambda: 1000)
    with pytest.raises(EmuError, match=r"^testbed up needs root \(network namespaces, veth pairs and tc qdiscs need "
                                       r"CAP_NET_ADMIN\): run it with sudo$"):
        Testbed("lmnr", 1).up()


@pytest.mark.parametrize("prefix, vehicles, message", [
    ("Bad", 1, "--prefix 'Bad': expected a lower-case letter"),
    ("ok", 0, "--vehicles 0: expected 1..200"),
])
def test_bad_arguments(prefix, vehicles, message):
    from tools.emu.netns import EmuError
    from tools.emu.testbed import Testbed

    with pytest.raises(EmuError, match=message):
        Testbed(prefix, vehicles)
