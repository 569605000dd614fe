"""A testbed on one machine: an edge and N vehicles, each in a network namespace of its own, on one bridge.

Layout for prefix ``P`` (the host's own namespace is never changed)::

    P-edge  eth0 10.254.0.1/24 ──┐
    P-v1    eth0 10.254.0.11/24 ─┤  P-br: bridge br0 with the veth ends edge, v1, ..., vN
    ...                          │
    P-vN    eth0 10.254.0.(10+N) ┘

Each veth pair is created with both ends already inside their namespaces, so the host never sees an interface;
deleting the namespaces deletes the veths and their qdiscs with them. ``up`` writes the state file
(``/run/livemap-emu/P.json``) before it makes anything, so ``down`` after a crash knows what to remove; it
removes only the namespaces that file names (or, without the file, those named ``P-edge``, ``P-br``, ``P-vK``),
after stopping the processes still inside them (relays, daemons started with ``exec``).
"""

from __future__ import annotations

import ipaddress
import json
import os
import re
import signal
import time
from dataclasses import dataclass
from pathlib import Path

from tools.emu.netns import EmuError, netns_exists, netns_list, netns_pids, require_root, run

STATE_DIR = Path(os.environ.get("LIVEMAP_EMU_STATE_DIR", "/run/livemap-emu"))
PREFIX_PATTERN = re.compile(r"^[a-z][a-z0-9]{0,15}$")
DEFAULT_SUBNET = "10.254.0.0/24"
MAX_VEHICLES = 200
HOST_IFACE = "eth0"  # inside each host's namespace
BRIDGE = "br0"  # inside P-br
EDGE_HOST_INDEX = 1
VEHICLE_HOST_OFFSET = 10  # vK is .(10 + K)


def check_prefix(prefix: str) -> str:
    if not PREFIX_PATTERN.match(prefix):
        raise EmuError(f"--prefix {prefix!r}: expected a lower-case letter then up to 15 letters or digits")
    return prefix


@dataclass(frozen=True)
class Testbed:
    """What ``up`` makes for a prefix: names and addresses (no kernel state; ``exists`` asks the kernel)."""

    prefix: str
    vehicles: int
    subnet: str = DEFAULT_SUBNET

    def __post_init__(self):
        check_prefix(self.prefix)
        if not 1 <= self.vehicles <= MAX_VEHICLES:
            raise EmuError(f"--vehicles {self.vehicles}: expected 1..{MAX_VEHICLES}")
        try:
            net = ipaddress.IPv4Network(self.subnet)
        except ValueError as exc:
            raise EmuError(f"--subnet {self.subnet!r}: {exc}") from None
        if net.num_addresses < VEHICLE_HOST_OFFSET + self.vehicles + 2:
            raise EmuError(f"--subnet {self.subnet}: too small for {self.vehicles} vehicles")

    # -- names ----------------------------------------------------------------------------------------------

    @property
    def hosts(self) -> list[str]:
        return ["edge", *(f"v{k}" for k in range(1, self.vehicles + 1))]

    @property
    def bridge_ns(self) -> str:
        return f"{self.prefix}-br"

    def ns(self, host: str) -> str:
        """The namespace of ``edge`` or ``vK``."""
        self._check_host(host)
        return f"{self.prefix}-{host}"

    @property
    def namespaces(self) -> list[str]:
        return [self.bridge_ns, *(self.ns(h) for h in self.hosts)]

    def address(self, host: str) -> str:
        self._check_host(host)
        net = ipaddress.IPv4Network(self.subnet)
        index = EDGE_HOST_INDEX if host == "edge" else VEHICLE_HOST_OFFSET + int(host[1:])
        return str(net.network_address + index)

    def vehicle_host(self, k: int) -> str:
        if not 1 <= k <= self.vehicles:
            raise EmuError(f"vehicle {k}: testbed {self.prefix} has vehicles 1..{self.vehicles}")
        return f"v{k}"

    def _check_host(self, host: str) -> None:
        if host not in self.hosts:
            raise EmuError(f"host {host!r}: testbed {self.prefix} has {', '.join(self.hosts)}")

    # -- the kernel's state -------------------------------------------------------------------------------

    def up(self) -> bool:
        """Make what is missing; True when something was made. A testbed already up with another size is an
        error (``down`` it first); a half-made one is removed and made again."""
        require_root("testbed up")
        existing = load_state(self.prefix)
        if existing is not None:
            if (existing.vehicles, existing.subnet) != (self.vehicles, self.subnet):
                raise EmuError(f"testbed {self.prefix} is up with {existing.vehicles} vehicles on {existing.subnet}: "
                               f"`livemap-emu testbed down --prefix {self.prefix}` first")
            if _state_complete(self.prefix) and self.healthy():
                return False
            down(self.prefix)
        elif any(netns_exists(n) for n in self.namespaces):
            taken = [n for n in self.namespaces if netns_exists(n)]
            raise EmuError(f"namespaces {', '.join(taken)} exist but no testbed state {state_path(self.prefix)}: "
                           f"not made by livemap-emu? choose another --prefix")
        _write_state(self, complete=False)  # first: a crash from here on leaves something `down` can clean
        try:
            self._make()
        except BaseException:
            down(self.prefix, quiet=True)
            raise
        _write_state(self, complete=True)
        return True

    def _make(self) -> None:
        br = self.bridge_ns
        run(["ip", "netns", "add", br])
        run(["ip", "-n", br, "link", "set", "lo", "up"])
        run(["ip", "-n", br, "link", "add", BRIDGE, "type", "bridge"])
        run(["ip", "-n", br, "link", "set", BRIDGE, "up"])
        prefix_len = ipaddress.IPv4Network(self.subnet).prefixlen
        for host in self.hosts:
            ns = self.ns(host)
            run(["ip", "netns", "add", ns])
            run(["ip", "-n", ns, "link", "set", "lo", "up"])
            # both ends made inside their namespaces: the host's namespace never holds them
            run(["ip", "link", "add", HOST_IFACE, "netns", ns, "type", "veth", "peer", "name", host, "netns", br])
            run(["ip", "-n", br, "link", "set", host, "master", BRIDGE])
            run(["ip", "-n", br, "link", "set", host, "up"])
            run(["ip", "-n", ns, "addr", "add", f"{self.address(host)}/{prefix_len}", "dev", HOST_IFACE])
            run(["ip", "-n", ns, "link", "set", HOST_IFACE, "up"])

    def healthy(self) -> bool:
        """Every namespace exists and every host's eth0 is up with its address."""
        if not all(netns_exists(n) for n in self.namespaces):
            return False
        for host in self.hosts:
            out = run(["ip", "-n", self.ns(host), "-o", "-4", "addr", "show", "dev", HOST_IFACE], check=False)
            if out.returncode != 0 or f"{self.address(host)}/" not in out.stdout:
                return False
        return True


# ---------------------------------------------------------------------------------------------- state file


def state_path(prefix: str) -> Path:
    return STATE_DIR / f"{check_prefix(prefix)}.json"


def _write_state(testbed: Testbed, complete: bool) -> None:
    STATE_DIR.mkdir(parents=True, exist_ok=True)
    path = state_path(testbed.prefix)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"prefix": testbed.prefix, "vehicles": testbed.vehicles, "subnet": testbed.subnet,
                               "namespaces": testbed.namespaces, "complete": complete}))
    os.replace(tmp, path)


def _read_state(prefix: str) -> dict | None:
    path = state_path(prefix)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        raise EmuError(f"{path}: unreadable testbed state ({exc}); remove it and the namespaces by hand") from None
    if not isinstance(data, dict) or not isinstance(data.get("namespaces"), list):
        raise EmuError(f"{path}: not a testbed state file")
    return data


def _state_complete(prefix: str) -> bool:
    data = _read_state(prefix)
    return bool(data and data.get("complete"))


def load_state(prefix: str) -> Testbed | None:
    """The testbed ``up`` recorded for ``prefix``, or None."""
    data = _read_state(prefix)
    if data is None:
        return None
    try:
        return Testbed(data["prefix"], int(data["vehicles"]), data["subnet"])
    except (KeyError, TypeError, ValueError) as exc:
        raise EmuError(f"{state_path(prefix)}: not a testbed state file ({exc})") from None


def require_testbed(prefix: str) -> Testbed:
    testbed = load_state(prefix)
    if testbed is None or not _state_complete(prefix):
        raise EmuError(f"no testbed {prefix!r} is up (`livemap-emu testbed up --prefix {prefix} --vehicles N`)")
    return testbed


def testbeds() -> list[str]:
    """The prefixes with a state file."""
    return sorted(p.stem for p in STATE_DIR.glob("*.json")) if STATE_DIR.exists() else []


def _pattern_namespaces(prefix: str) -> list[str]:
    own = re.compile(rf"^{re.escape(prefix)}-(edge|br|v[1-9][0-9]*)$")
    return [n for n in netns_list() if own.match(n)]


def down(prefix: str, quiet: bool = False) -> list[str]:
    """Remove the testbed: stop what runs inside its namespaces, delete them (and with them the veths, the
    bridge, the qdiscs), remove the state file. The namespaces removed; nothing when none existed."""
    require_root("testbed down")
    check_prefix(prefix)
    data = _read_state(prefix)
    names = list(data["namespaces"]) if data is not None else _pattern_namespaces(prefix)
    present = [n for n in names if netns_exists(n)]
    for ns in present:
        _stop_processes(ns)
    for ns in present:
        run(["ip", "netns", "del", ns])
    state_path(prefix).unlink(missing_ok=True)
    if data is None and present and not quiet:
        print(f"livemap-emu: no state file for {prefix}; removed the namespaces named like it: {', '.join(present)}")
    return present


def _stop_processes(ns: str, timeout_s: float = 5.0) -> None:
    """SIGTERM each process in the namespace, then SIGKILL what is left after ``timeout_s``."""
    pids = [p for p in netns_pids(ns) if p != os.getpid()]
    for pid in pids:
        try:
            os.kill(pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
    deadline = time.monotonic() + timeout_s
    while pids and time.monotonic() < deadline:
        pids = [p for p in pids if _alive(p)]
        time.sleep(0.05)
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie child of ours counts as gone
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def status(prefix: str | None = None) -> list[dict]:
    """Per testbed: its size, whether complete, each namespace with its interfaces, addresses and qdiscs."""
    out = []
    for p in ([prefix] if prefix else testbeds()):
        data = _read_state(p)
        names = list(data["namespaces"]) if data else _pattern_namespaces(p)
        entry = {"prefix": p, "state_file": str(state_path(p)) if data else None,
                 "vehicles": data.get("vehicles") if data else None,
                 "complete": bool(data and data.get("complete")), "namespaces": {}}
        for ns in names:
            if not netns_exists(ns):
                entry["namespaces"][ns] = None
                continue
            links = json.loads(run(["ip", "-n", ns, "-j", "addr", "show"]).stdout or "[]")
            qdiscs = json.loads(run(["tc", "-n", ns, "-j", "qdisc", "show"]).stdout or "[]")
            entry["namespaces"][ns] = {
                "interfaces": {l["ifname"]: [f"{a['local']}/{a['prefixlen']}" for a in l.get("addr_info", [])
                                             if a.get("family") == "inet"] for l in links},
                "qdiscs": [f"{q['dev']}: {q['kind']} {q['handle']}" for q in qdiscs
                           if q["kind"] not in ("noqueue", "noop")],
                "pids": netns_pids(ns)}
        out.append(entry)
    return out
