"""What the vehicle's platform says about itself for the control plane's state (the paper's s^v: hardware and
channel quality). Each probe reads what Linux exposes and gives None where it exposes nothing; none of them
raises, so a missing file on one platform costs a null field, not a daemon."""

from __future__ import annotations

import os
from pathlib import Path

from livemap.control import ChannelQuality, Hardware


def _read(path: str) -> str | None:
    try:
        return Path(path).read_text(encoding="utf-8", errors="replace")
    except OSError:
        return None


def cpu_model() -> str | None:
    """``model name`` (x86) or ``Model`` / ``Hardware`` (ARM, a Jetson) from /proc/cpuinfo, else the device tree."""
    text = _read("/proc/cpuinfo") or ""
    for key in ("model name", "Model", "Hardware"):
        for line in text.splitlines():
            name, sep, value = line.partition(":")
            if sep and name.strip() == key and value.strip():
                return value.strip()[:128]
    model = (_read("/proc/device-tree/model") or "").strip("\0\n ")
    return model[:128] or None


def cpu_max_mhz() -> float | None:
    text = _read("/sys/devices/system/cpu/cpu0/cpufreq/cpuinfo_max_freq")
    try:
        return int(text) / 1000.0 if text else None
    except ValueError:
        return None


def probe_hardware(gpu_model: str | None = None, gpu_max_mhz: float | None = None) -> Hardware:
    """The CPU as Linux reports it; the GPU as configured (there is no portable probe for it)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return Hardware(cpu_model(), cores, cpu_max_mhz(), gpu_model, gpu_max_mhz)


def probe_channel(interface: str | None) -> ChannelQuality:
    """RSSI of ``interface`` from /proc/net/wireless (its ``level`` column, dBm); nulls without a wireless link."""
    if not interface:
        return ChannelQuality()
    text = _read("/proc/net/wireless") or ""
    for line in text.splitlines()[2:]:
        name, sep, rest = line.partition(":")
        if sep and name.strip() == interface:
            columns = rest.split()
            try:
                return ChannelQuality(rssi_dbm=float(columns[2].rstrip(".")))
            except (IndexError, ValueError):
                return ChannelQuality()
    return ChannelQuality()
