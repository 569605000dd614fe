"""Link shaping with tc: a rate (htb), and delay and loss (netem) where the kernel has netem.

A shaped interface gets a root ``htb`` qdisc with handle ``4c4d:`` ("LM": how ``clear`` and ``set`` know the
qdisc is theirs) and one class ``4c4d:1`` that all traffic takes; netem, when asked for and present, hangs
under that class (or is the root without a rate). A direction of a testbed vehicle's link is the egress of
one end of its veth: ``up`` (vehicle to edge) leaves through ``eth0`` in ``P-vK``, ``down`` (edge to vehicle)
through the port ``vK`` on the bridge in ``P-br``. ``--dev DEV`` shapes that device's egress in the host's
namespace, and only when its root qdisc is the kernel's default or already ours.

Without netem (this project's CI kernel says "Specified qdisc kind is unknown"), delay and loss are refused
here with a pointer to the user-space relay (``tools.emu.relay``), which emulates them at the socket level.
"""

from __future__ import annotations

import functools
import json
import os
import re
import subprocess
from dataclasses import dataclass

from tools.emu.netns import EmuError, require_root, run
from tools.emu.testbed import HOST_IFACE, Testbed, require_testbed

HANDLE = "4c4d:"
CLASS_ID = "4c4d:1"
NETEM_HANDLE = "4c4e:"
KERNEL_DEFAULT_ROOTS = {"noqueue", "pfifo_fast", "fq_codel", "mq", "fq", "pfifo", "sfq", "cake"}
DEVICE_PATTERN = re.compile(r"^[A-Za-z0-9_.:@-]{1,15}$")
_UNITS = {"bit": 1e-6, "Kbit": 1e-3, "Mbit": 1.0, "Gbit": 1e3, "Tbit": 1e6}


@dataclass(frozen=True)
class Link:
    """One shaped egress: device ``dev`` in namespace ``ns`` (None: the host's)."""

    dev: str
    ns: str | None
    label: str

    def tc(self, *args: str) -> list[str]:
        return ["tc", *(["-n", self.ns] if self.ns else []), *args]


def testbed_links(testbed: Testbed, vehicle: int, direction: str) -> list[Link]:
    host = testbed.vehicle_host(vehicle)
    links = []
    if direction in ("up", "both"):
        links.append(Link(HOST_IFACE, testbed.ns(host), f"{testbed.prefix} {host} up"))
    if direction in ("down", "both"):
        links.append(Link(host, testbed.bridge_ns, f"{testbed.prefix} {host} down"))
    return links


def device_link(dev: str, direction: str) -> Link:
    if not DEVICE_PATTERN.match(dev):
        raise EmuError(f"--dev {dev!r}: not an interface name")
    if not os.path.exists(f"/sys/class/net/{dev}"):
        raise EmuError(f"--dev {dev}: no such network interface in this namespace")
    if direction != "up":
        raise EmuError(f"--dev {dev}: tc shapes a device's egress only; --direction {direction} needs a testbed link "
                       f"(--testbed P --vehicle K), whose two directions are the two ends of a veth")
    return Link(dev, None, dev)


def resolve_links(dev: str | None, prefix: str | None, vehicle: int | None, direction: str) -> list[Link]:
    if (dev is None) == (prefix is None):
        raise EmuError("name exactly one link: --dev DEV, or --testbed P --vehicle K")
    if dev is not None:
        return [device_link(dev, direction)]
    if vehicle is None:
        raise EmuError("--testbed P needs --vehicle K")
    return testbed_links(require_testbed(prefix), vehicle, direction)


@functools.cache
def netem_available() -> tuple[bool, str]:
    """Whether the kernel has the netem qdisc: tried on the loopback of a scratch namespace (root only)."""
    probe = f"lmemu-probe-{os.getpid()}"
    run(["ip", "netns", "add", probe])
    try:
        result = run(["tc", "-n", probe, "qdisc", "add", "dev", "lo", "root", "netem", "delay", "1ms"], check=False)
    finally:
        run(["ip", "netns", "del", probe], check=False)
    if result.returncode == 0:
        return True, "netem present"
    return False, (result.stderr.strip().splitlines() or ["tc failed"])[-1]


def _root_qdisc(link: Link) -> dict | None:
    out = run(link.tc("-j", "qdisc", "show", "dev", link.dev, "root")).stdout
    qdiscs = json.loads(out or "[]")
    return qdiscs[0] if qdiscs else None


def _check_ours(link: Link) -> bool:
    """True when the root qdisc is ours; False when it is the kernel's default; an error otherwise."""
    root = _root_qdisc(link)
    if root is None or root.get("handle") == HANDLE:
        return root is not None
    if link.ns is None and (root["kind"] not in KERNEL_DEFAULT_ROOTS or root.get("handle") not in ("0:", None)):
        raise EmuError(f"{link.dev}'s root qdisc is {root['kind']} {root.get('handle')}, not livemap-emu's: left alone "
                       f"(remove it yourself to shape {link.dev} here)")
    return False


def set_links(links: list[Link], rate_mbit: float | None = None, delay_ms: float | None = None,
              loss_pct: float | None = None) -> list[str]:
    """Shape each link: replaces what livemap-emu set on it before. The tc commands run."""
    require_root("link set")
    if rate_mbit is None and delay_ms is None and loss_pct is None:
        raise EmuError("link set: give --rate-mbit, --delay-ms and/or --loss-pct")
    if rate_mbit is not None and not 0.001 <= rate_mbit <= 100_000:
        raise EmuError(f"--rate-mbit {rate_mbit}: expected 0.001..100000")
    if delay_ms is not None and not 0 <= delay_ms <= 60_000:
        raise EmuError(f"--delay-ms {delay_ms}: expected 0..60000")
    if loss_pct is not None and not 0 <= loss_pct <= 100:
        raise EmuError(f"--loss-pct {loss_pct}: expected 0..100")
    wants_netem = bool(delay_ms) or bool(loss_pct)
    if wants_netem:
        present, why = netem_available()
        if not present:
            raise EmuError(f"netem is not in this kernel (tc: {why}): delay and loss cannot be set with tc here; "
                           f"use the user-space relay: livemap-emu relay --help")
    commands = []
    for link in links:
        ours = _check_ours(link)
        if ours:
            commands.append(_apply(link, ["qdisc", "del", "dev", link.dev, "root"]))
        netem = [*(["delay", f"{delay_ms:g}ms"] if delay_ms else []), *(["loss", f"{loss_pct:g}%"] if loss_pct else [])]
        if rate_mbit is not None:
            kbit = str(max(1, round(rate_mbit * 1000)))
            commands.append(_apply(link, ["qdisc", "add", "dev", link.dev, "root", "handle", HANDLE, "htb", "default", "1"]))
            commands.append(_apply(link, ["class", "add", "dev", link.dev, "parent", HANDLE, "classid", CLASS_ID, "htb",
                                          "rate", f"{kbit}kbit", "ceil", f"{kbit}kbit"]))
            if netem:
                commands.append(_apply(link, ["qdisc", "add", "dev", link.dev, "parent", CLASS_ID, "handle",
                                              NETEM_HANDLE, "netem", *netem]))
        else:
            commands.append(_apply(link, ["qdisc", "add", "dev", link.dev, "root", "handle", HANDLE, "netem", *netem]))
    return commands


def _change_args(link: Link, rate_mbit: float) -> list[str]:
    kbit = str(max(1, round(rate_mbit * 1000)))
    return link.tc("class", "change", "dev", link.dev, "parent", HANDLE, "classid", CLASS_ID, "htb",
                   "rate", f"{kbit}kbit", "ceil", f"{kbit}kbit")


def change_rates(changes: list[tuple[Link, float]]) -> None:
    """Change the rates of links already shaped by ``set_links`` in place (nothing queued is dropped), all at
    once: one tc process per link, run side by side (a schedule steps every vehicle's link at the same time)."""
    procs = [(link, subprocess.Popen(_change_args(link, rate), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                     text=True)) for link, rate in changes]
    failed = [(link, proc.communicate()[1].strip()) for link, proc in procs if proc.wait() != 0]
    if failed:
        raise EmuError("; ".join(f"{link.label}: tc class change failed: {err}" for link, err in failed))


def read_rates(links: list[Link]) -> list[float | None]:
    """The rate tc holds on each link (None: not shaped by us), read side by side."""
    procs = [subprocess.Popen(link.tc("class", "show", "dev", link.dev), stdout=subprocess.PIPE,
                              stderr=subprocess.DEVNULL, text=True) for link in links]
    return [_parse_rate(proc.communicate()[0]) for proc in procs]


def _parse_rate(classes: str) -> float | None:
    match = re.search(rf"class htb {CLASS_ID} .*?\brate (\d+(?:\.\d+)?)([KMGT]?bit)", classes)
    return round(float(match.group(1)) * _UNITS[match.group(2)], 6) if match else None


def _apply(link: Link, args: list[str]) -> str:
    cmd = link.tc(*args)
    run(cmd)
    return " ".join(cmd)


def clear_links(links: list[Link]) -> list[str]:
    """Remove livemap-emu's qdisc from each link (the kernel's default comes back); the links cleared."""
    require_root("link clear")
    cleared = []
    for link in links:
        if _check_ours(link):
            _apply(link, ["qdisc", "del", "dev", link.dev, "root"])
            cleared.append(link.label)
    return cleared


def show_link(link: Link) -> dict:
    """What is set on a link: ``{"link", "ours", "rate_mbit", "delay_ms", "loss_pct", "root"}`` as tc reads it back."""
    root = _root_qdisc(link)
    info = {"link": link.label, "ours": bool(root and root.get("handle") == HANDLE),
            "root": f"{root['kind']} {root.get('handle')}" if root else None,
            "rate_mbit": None, "delay_ms": None, "loss_pct": None}
    if not info["ours"]:
        return info
    info["rate_mbit"] = _parse_rate(run(link.tc("class", "show", "dev", link.dev)).stdout)
    for q in json.loads(run(link.tc("-j", "qdisc", "show", "dev", link.dev)).stdout or "[]"):
        if q["kind"] == "netem":
            opts = q.get("options", {})
            info["delay_ms"] = round(opts.get("delay", {}).get("delay", 0.0) * 1000, 3)
            info["loss_pct"] = round(opts.get("loss-random", {}).get("loss", 0.0) * 100, 3)
    return info
