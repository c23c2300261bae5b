"""systemd's notify protocol: READY=1 once the arm is homed, a watchdog fed only while the servo loop lives.

`Notifier` sends over `$NOTIFY_SOCKET` (through `sdnotify`) and does nothing outside systemd, so the
daemon calls it unconditionally. `WatchdogFeeder` pets at half of `$WATCHDOG_USEC` while a health
predicate holds (the servo thread runs and ticks): if the thread dies or hangs, systemd stops hearing
from the daemon and restarts it (`Restart=on-failure`), rather than letting a daemon without its safety
loop look alive. A controller fault is not such a failure: the loop keeps ticking while the daemon
holds the fault.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Callable

import sdnotify

log = logging.getLogger(__name__)


class Notifier:
    def __init__(self) -> None:
        self.enabled = bool(os.environ.get("NOTIFY_SOCKET"))
        self._notifier = sdnotify.SystemdNotifier() if self.enabled else None

    def ready(self, status: str | None = None) -> None:
        self._send("READY=1", *([f"STATUS={status}"] if status else []))

    def watchdog(self) -> None:
        self._send("WATCHDOG=1")

    def status(self, text: str) -> None:
        self._send(f"STATUS={text}")

    def stopping(self) -> None:
        self._send("STOPPING=1")

    def _send(self, *assignments: str) -> None:
        if self._notifier is not None:
            self._notifier.notify("\n".join(assignments))


def watchdog_interval() -> float | None:
    """How often to pet: half of `$WATCHDOG_USEC`, or None when no watchdog is set for this process."""
    usec = os.environ.get("WATCHDOG_USEC")
    pid = os.environ.get("WATCHDOG_PID")
    if not usec or (pid and pid != str(os.getpid())):
        return None
    try:
        return int(usec) / 2e6
    except ValueError:
        log.warning("ignoring WATCHDOG_USEC=%r: not an integer", usec)
        return None


class WatchdogFeeder:
    """A thread that sends WATCHDOG=1 every `interval_s` while `healthy()` is true, and says when it stops."""

    def __init__(self, notifier: Notifier, healthy: Callable[[], bool], interval_s: float | None = None) -> None:
        self._notifier = notifier
        self._healthy = healthy
        self.interval_s = watchdog_interval() if interval_s is None else interval_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        """Start petting; without a watchdog interval (not under systemd, or no WatchdogSec) nothing runs."""
        if self.interval_s is None or self._thread is not None:
            return
        self._thread = threading.Thread(target=self._run, name="sd-watchdog", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def _run(self) -> None:
        assert self.interval_s is not None
        was_healthy = True
        while True:
            healthy = self._healthy()
            if healthy:
                self._notifier.watchdog()
            elif was_healthy:
                self._notifier.status("servo loop not running: watchdog no longer fed")
                log.error("servo loop not running: the systemd watchdog is no longer fed")
            was_healthy = healthy
            if self._stop.wait(self.interval_s):
                return
