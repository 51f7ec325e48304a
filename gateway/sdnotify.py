"""A tiny sd_notify: tell systemd (Type=notify) that the gateway is ready, alive or stopping.

The protocol is one AF_UNIX datagram of newline-separated `KEY=value` lines to the socket
named by $NOTIFY_SOCKET; a name starting with '@' lives in the abstract namespace (leading
NUL byte). Without NOTIFY_SOCKET (started by hand, in tests) every call is a no-op, so the
product never depends on running under systemd.
"""

from __future__ import annotations

import os
import socket
from typing import Protocol


class Notifier:
    """Sends notifications to $NOTIFY_SOCKET (or to `socket_path` when given)."""

    def __init__(self, socket_path: str | None = None) -> None:
        path = socket_path if socket_path is not None else os.environ.get("NOTIFY_SOCKET", "")
        self._address: str | bytes | None = None
        self._sock: socket.socket | None = None
        if path:
            # '@name' is systemd's spelling of an abstract socket address ("\0name").
            self._address = b"\0" + path[1:].encode() if path.startswith("@") else path
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            self._sock.setblocking(False)

    @property
    def enabled(self) -> bool:
        """True when a notify socket is configured (running under systemd Type=notify)."""
        return self._sock is not None

    def notify(self, message: str) -> bool:
        """Send one raw message; returns False when disabled or the send failed (never raises)."""
        if self._sock is None or self._address is None:
            return False
        try:
            self._sock.sendto(message.encode("utf-8"), self._address)
        except OSError:
            # systemd gone or the socket full: the watchdog will notice; never crash the gateway.
            return False
        return True

    def ready(self, status: str = "") -> bool:
        """READY=1: sockets bound and drivers configured (systemd then reports the unit started)."""
        return self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def watchdog(self) -> bool:
        """WATCHDOG=1: the loop is alive (send only when its heartbeat advanced)."""
        return self.notify("WATCHDOG=1")

    def status(self, text: str) -> bool:
        """STATUS=...: one line shown by `systemctl status`."""
        return self.notify("STATUS=" + text.replace("\n", " "))

    def stopping(self) -> bool:
        """STOPPING=1: an orderly shutdown has begun."""
        return self.notify("STOPPING=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def watchdog_poll_interval_s(environ: dict[str, str] | None = None) -> float | None:
    """How often to call WatchdogFeeder.poll(): half of WatchdogSec, None without a watchdog.

    systemd passes WatchdogSec as $WATCHDOG_USEC (and $WATCHDOG_PID = the process it means).
    Polling at half the period lets one missed heartbeat pass without a restart.
    """
    environ = os.environ if environ is None else environ
    usec = environ.get("WATCHDOG_USEC", "")
    pid = environ.get("WATCHDOG_PID", "")
    if not usec.isdigit() or int(usec) == 0 or (pid and pid != str(os.getpid())):
        return None
    return int(usec) / 2e6


class _HeartbeatSource(Protocol):
    def read(self): ...  # returns an object with `.heartbeat`, or None before the first write


class WatchdogFeeder:
    """Feeds the systemd watchdog only while the loop's heartbeat advances.

    Call `poll()` from the supervisor at least twice per WatchdogSec. A loop that hangs (or a
    loop that never wrote its first status) stops the feeding, so systemd kills and restarts
    the service; a supervisor that merely survives does not keep a dead loop "alive".
    """

    def __init__(self, status_block: _HeartbeatSource, notifier: Notifier) -> None:
        self._status_block = status_block
        self._notifier = notifier
        self._last_heartbeat: int | None = None
        self.fed = 0
        self.skipped = 0

    def poll(self) -> bool:
        """Send WATCHDOG=1 if the heartbeat changed since the last poll; True when sent."""
        status = self._status_block.read()
        heartbeat = None if status is None else status.heartbeat
        if heartbeat is None or heartbeat == self._last_heartbeat:
            self.skipped += 1
            return False
        self._last_heartbeat = heartbeat
        self.fed += 1
        self._notifier.watchdog()
        return True
