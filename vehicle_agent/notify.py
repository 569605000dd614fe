"""systemd notifications: READY/STATUS/STOPPING, and the watchdog ping at half its interval."""

from __future__ import annotations

import os

import sdnotify


class Notifier:
    """``notify(state)`` sends one notification (a no-op outside systemd); ``watchdog(now_s)`` pings when due.
    A busy systemd must not stall the loop: a notification that finds its socket full is dropped."""

    def __init__(self, now_s: float):
        self.notifier = sdnotify.SystemdNotifier()
        if self.notifier.socket is not None:
            self.notifier.socket.setblocking(False)
        usec, pid = os.environ.get("WATCHDOG_USEC", ""), os.environ.get("WATCHDOG_PID", "")
        ours = not pid or pid == str(os.getpid())
        self.watchdog_s = int(usec) / 2e6 if ours and usec.isdigit() and int(usec) else None
        self.next_watchdog_s = now_s

    def notify(self, state: str) -> None:
        self.notifier.notify(state)

    def watchdog(self, now_s: float) -> None:
        if self.watchdog_s is not None and now_s >= self.next_watchdog_s:
            self.notify("WATCHDOG=1")
            self.next_watchdog_s = now_s + self.watchdog_s
