"""sd_notify spoken directly: READY, STATUS, WATCHDOG, STOPPING.

The protocol is one datagram per message on the AF_UNIX socket named by
``$NOTIFY_SOCKET`` (a path, or ``@name`` for the abstract namespace); it is small
enough that a dependency would add more than it saves. Without ``NOTIFY_SOCKET``
(not started by systemd, or ``Type=simple``) every call is a no-op.

The watchdog ping is sent *from the control loop's own progress*: the daemon pings
only while the loop keeps completing cycles, so a stalled loop stops the pings and
systemd restarts the service (``WatchdogSec=`` in the unit).
"""

from __future__ import annotations

import os
import socket


class Notifier:
    """Sends sd_notify messages; a no-op when there is no ``NOTIFY_SOCKET``."""

    def __init__(self, address: str | None = None) -> None:
        address = os.environ.get("NOTIFY_SOCKET") if address is None else address
        self.address: str | None = None
        self._sock: socket.socket | None = None
        self.errors = 0
        self.last_error: str | None = None
        if address:
            self.address = "\0" + address[1:] if address.startswith("@") else address
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, message: str) -> bool:
        """Send one message (``KEY=value`` lines); False if it could not be sent."""
        if self._sock is None or self.address is None:
            return False
        try:
            self._sock.sendto(message.encode(), self.address)
        except OSError as err:
            self.errors += 1
            self.last_error = str(err)
            return False
        return True

    def ready(self, status: str = "") -> bool:
        return self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text}")

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str = "") -> bool:
        return self.notify("STOPPING=1" + (f"\nSTATUS={status}" if status else ""))

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def watchdog_interval_s() -> float | None:
    """Half of ``$WATCHDOG_USEC`` (systemd's advice), if the watchdog is on for this PID."""
    usec = os.environ.get("WATCHDOG_USEC")
    pid = os.environ.get("WATCHDOG_PID")
    if not usec:
        return None
    if pid and pid.isdigit() and int(pid) != os.getpid():
        return None
    try:
        value = int(usec)
    except ValueError:
        return None
    return value * 1e-6 / 2.0 if value > 0 else None
