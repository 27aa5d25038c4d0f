"""systemd's notify protocol (sd_notify(3)) without libsystemd: one datagram per state change.

``Type=notify`` units wait for ``READY=1``; ``WatchdogSec=`` expects ``WATCHDOG=1`` at least every
``WATCHDOG_USEC`` microseconds or systemd restarts the service. Outside systemd (no
``NOTIFY_SOCKET``) every call is a no-op.
"""

from __future__ import annotations

import asyncio
import logging
import os
import socket

log = logging.getLogger(__name__)

__all__ = ["Notifier"]


class Notifier:
    def __init__(self, env: dict[str, str] | None = None) -> None:
        e = os.environ if env is None else env
        self._addr = e.get("NOTIFY_SOCKET") or None
        usec = e.get("WATCHDOG_USEC")
        pid = e.get("WATCHDOG_PID")
        self.watchdog_s: float | None = None
        if usec and (pid is None or pid == str(os.getpid())):
            try:
                self.watchdog_s = int(usec) / 1e6
            except ValueError:
                log.warning("ignoring malformed WATCHDOG_USEC=%r", usec)
        self.sent = 0

    @property
    def enabled(self) -> bool:
        return self._addr is not None

    def notify(self, state: str) -> bool:
        """Send one state string, e.g. ``READY=1``; False if there is no notify socket."""
        if self._addr is None:
            return False
        addr = self._addr
        # An address starting with '@' is in the Linux abstract namespace.
        target = "\0" + addr[1:] if addr.startswith("@") else addr
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as s:
                s.connect(target)
                s.sendall(state.encode())
        except OSError as exc:
            log.warning("sd_notify %r failed: %s", state, exc)
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        return self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")

    async def watchdog_loop(self) -> None:
        """Ping the watchdog at half its period for as long as the event loop is responsive."""
        if self.watchdog_s is None or self._addr is None:
            await asyncio.Event().wait()
            return
        while True:
            self.notify("WATCHDOG=1")
            await asyncio.sleep(self.watchdog_s / 2)
