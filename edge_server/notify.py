"""systemd's sd_notify for the edge daemon."""

from __future__ import annotations

import os

import sdnotify


class Notifier:
    """READY=1, STATUS= lines, STOPPING=1, and WATCHDOG=1 every third of WATCHDOG_USEC (so within half of it even
    when a loop turn runs late) where systemd asks for it."""

    def __init__(self):
        self._notifier = sdnotify.SystemdNotifier()
        self.enabled = bool(os.environ.get("NOTIFY_SOCKET"))
        usec = os.environ.get("WATCHDOG_USEC", "")
        pid = os.environ.get("WATCHDOG_PID", "")
        self.watchdog_s = None
        if usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid())):
            self.watchdog_s = int(usec) / 3e6
        self._next_watchdog = 0.0

    def notify(self, line: str) -> None:
        if self.enabled:
            self._notifier.notify(line)

    def tick(self, now: float) -> None:
        if self.watchdog_s is not None and now >= self._next_watchdog:
            self.notify("WATCHDOG=1")
            self._next_watchdog = now + self.watchdog_s
