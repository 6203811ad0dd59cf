"""sd_notify without a dependency: readiness, status, watchdog and stopping for systemd.

::

    notifier = Notifier()                 # reads NOTIFY_SOCKET, WATCHDOG_USEC, WATCHDOG_PID
    notifier.ready("link up")             # when the flight controller link is up
    if notifier.watchdog_interval_s:      # ping from the real work loop, at < half of it
        ...  notifier.watchdog()
    notifier.status("identifying roll")
    notifier.stopping()

Every call is a no-op without ``NOTIFY_SOCKET`` (not started by systemd, or NotifyAccess
does not cover us) and never raises: a failed send is counted in ``errors`` and logged
once. The protocol is one datagram of ``KEY=VALUE`` lines to the AF_UNIX socket named in
``NOTIFY_SOCKET`` (abstract namespace when it starts with ``@``).

The unit file the service ships is ``dynest/companion/systemd/dynest.service``
(:func:`unit_file_path`).
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Mapping
from pathlib import Path

__all__ = ["Notifier", "unit_file_path"]

log = logging.getLogger(__name__)


def unit_file_path() -> Path:
    """The shipped ``dynest.service`` unit file."""
    return Path(__file__).resolve().parent / "systemd" / "dynest.service"


class Notifier:
    """The sd_notify protocol; see the module docstring."""

    def __init__(self, environ: Mapping[str, str] | None = None, *, pid: int | None = None) -> None:
        env = os.environ if environ is None else environ
        pid = os.getpid() if pid is None else pid
        self.errors = 0
        self.sent = 0
        self._sock: socket.socket | None = None
        self._warned = False
        self.address: str | bytes | None = None
        raw = env.get("NOTIFY_SOCKET", "")
        if raw.startswith("@"):
            self.address = "\0" + raw[1:]
        elif raw.startswith("/"):
            self.address = raw
        elif raw:
            log.warning("NOTIFY_SOCKET=%r is not a path or an abstract socket; ignored", raw)
        self.watchdog_interval_s: float | None = None
        usec = env.get("WATCHDOG_USEC", "")
        wd_pid = env.get("WATCHDOG_PID", "")
        try:
            for_us = not wd_pid or int(wd_pid) == pid
            if usec and for_us and int(usec) > 0:
                self.watchdog_interval_s = int(usec) / 1e6
        except ValueError:
            log.warning("bad WATCHDOG_USEC=%r / WATCHDOG_PID=%r; watchdog off", usec, wd_pid)

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def notify(self, state: str) -> bool:
        """Send raw ``KEY=VALUE`` lines; True when sent, False when off or failed."""
        addr = self.address
        if addr is None:
            return False
        try:
            if self._sock is None:
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                sock.setblocking(False)
                self._sock = sock
            self._sock.sendto(state.encode("utf-8", errors="replace"), addr)
        except OSError as exc:
            self.errors += 1
            if not self._warned:
                self._warned = True
                log.warning("sd_notify to %r failed: %s (logged once)", addr, exc)
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        """READY=1 (with an optional STATUS line): start-up is complete."""
        return self.notify("READY=1" + (f"\nSTATUS={_line(status)}" if status else ""))

    def status(self, text: str) -> bool:
        """A one-line status shown by ``systemctl status``."""
        return self.notify(f"STATUS={_line(text)}")

    def watchdog(self) -> bool:
        """WATCHDOG=1: the service is alive (only when the watchdog is on for us)."""
        if self.watchdog_interval_s is None:
            return False
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str | None = None) -> bool:
        return self.notify("STOPPING=1" + (f"\nSTATUS={_line(status)}" if status else ""))

    def reloading(self) -> bool:
        """RELOADING=1 with MONOTONIC_USEC (what Type=notify-reload expects); ready() after."""
        usec = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
        return self.notify(f"RELOADING=1\nMONOTONIC_USEC={usec}")

    def extend_timeout(self, seconds: float) -> bool:
        """EXTEND_TIMEOUT_USEC: ask for more start-up / shut-down time."""
        return self.notify(f"EXTEND_TIMEOUT_USEC={int(seconds * 1e6)}")

    def close(self) -> None:
        """Close the socket (a later call opens it again)."""
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def __enter__(self) -> Notifier:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _line(text: str) -> str:
    return " ".join(str(text).split())
