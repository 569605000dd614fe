"""The kernel's side of the testbed: running ``ip``/``tc``, root checks, and entering a network namespace.

Everything the testbed changes goes through ``run`` (one place that names the failing command). Namespaces are
the iproute2 kind (``ip netns add``: a file under ``/run/netns``), so ``ip -n NS`` and ``tc -n NS`` reach them
from anywhere and ``in_netns`` can enter one from Python.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import shutil
import subprocess
from collections.abc import Iterator, Sequence

NETNS_DIR = "/run/netns"
CLONE_NEWNET = 0x40000000  # <sched.h>; os.setns arrives only in Python 3.12


class EmuError(RuntimeError):
    """Something the user can fix (not root, no such device, a busy name): one line, exit status 2."""


def require_root(what: str) -> None:
    """Refuse, naming what needed root, when not run as root (namespaces, veth and qdiscs need CAP_NET_ADMIN)."""
    if os.geteuid() != 0:
        raise EmuError(f"{what} needs root (network namespaces, veth pairs and tc qdiscs need CAP_NET_ADMIN): "
                       f"run it with sudo")


CAP_NET_ADMIN = 12  # <linux/capability.h>


def require_net_admin(what: str) -> None:
    """Refuse without CAP_NET_ADMIN (root has it; a systemd unit can grant just it: AmbientCapabilities)."""
    try:
        with open("/proc/self/status") as f:
            effective = next(int(l.split()[1], 16) for l in f if l.startswith("CapEff:"))
    except (OSError, StopIteration, ValueError):
        effective = ~0 if os.geteuid() == 0 else 0
    if not effective >> CAP_NET_ADMIN & 1:
        raise EmuError(f"{what} needs CAP_NET_ADMIN: run it as root (sudo) or grant the capability")


def require_tool(name: str, package: str) -> str:
    path = shutil.which(name)
    if path is None:
        raise EmuError(f"`{name}` is not installed (Debian: apt-get install {package})")
    return path


def run(cmd: Sequence[str], check: bool = True, timeout_s: float = 30.0) -> subprocess.CompletedProcess:
    """Run one command; with ``check``, a failure is an ``EmuError`` naming the command and its stderr."""
    try:
        result = subprocess.run(list(cmd), capture_output=True, text=True, timeout=timeout_s)
    except FileNotFoundError:
        raise EmuError(f"`{cmd[0]}` is not installed (Debian: apt-get install iproute2)") from None
    if check and result.returncode != 0:
        detail = (result.stderr or result.stdout).strip().splitlines()
        raise EmuError(f"`{' '.join(cmd)}` failed: {detail[-1] if detail else f'exit status {result.returncode}'}")
    return result


def netns_list() -> list[str]:
    """The names of the iproute2 network namespaces that exist."""
    try:
        return sorted(os.listdir(NETNS_DIR))
    except FileNotFoundError:
        return []


def netns_exists(name: str) -> bool:
    return os.path.exists(os.path.join(NETNS_DIR, name))


def netns_pids(name: str) -> list[int]:
    """The processes inside a namespace (``ip netns pids``)."""
    result = run(["ip", "netns", "pids", name], check=False)
    return [int(p) for p in result.stdout.split() if p.isdigit()]


def _setns(fd: int) -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.setns(fd, CLONE_NEWNET) != 0:
        err = ctypes.get_errno()
        raise EmuError(f"setns: {os.strerror(err)}")


def enter_netns(name: str) -> None:
    """Move the calling thread into namespace ``name`` for good (a process that lives there)."""
    with _open_netns(name) as fd:
        _setns(fd)


@contextlib.contextmanager
def _open_netns(name: str) -> Iterator[int]:
    try:
        fd = os.open(os.path.join(NETNS_DIR, name), os.O_RDONLY | os.O_CLOEXEC)
    except FileNotFoundError:
        raise EmuError(f"network namespace {name!r} does not exist") from None
    except PermissionError:
        raise EmuError(f"entering network namespace {name!r} needs root") from None
    try:
        yield fd
    finally:
        os.close(fd)


@contextlib.contextmanager
def in_netns(name: str) -> Iterator[None]:
    """Move the calling thread into namespace ``name`` for the block, then back.

    Only this thread moves (setns is per thread); what it starts inside the block (a subprocess, a thread, a
    ZeroMQ context's I/O threads when its first socket is made) lives in ``name`` for good. Sockets opened
    inside keep their namespace after the block."""
    with _open_netns(name) as target:
        original = os.open("/proc/thread-self/ns/net", os.O_RDONLY | os.O_CLOEXEC)
        try:
            _setns(target)
            try:
                yield
            finally:
                _setns(original)
        finally:
            os.close(original)
