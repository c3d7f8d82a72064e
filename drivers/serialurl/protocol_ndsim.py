"""``ndsim://NAME``: an in-process serial line for lock-step simulation.

The host end is a pyserial port (this module's :class:`Serial`, found by
``serial.serial_for_url`` once :func:`drivers.serialurl.register` ran); the
device end is an :class:`InProcessLink` that an emulator creates under NAME
before the host opens it. No threads, no real time:

- bytes the host writes are buffered until the device end reads them (when the
  emulator is serviced);
- bytes the device end writes carry a ``ready_s`` time and become readable by the
  host only once the link's ``clock()`` has reached it. That is how a reply
  "arrives" when its last bit would have on a real line, with the loop's clock
  (a :class:`~asmcd.clock.VirtualClock` in lock-step). Without a clock, device
  bytes are readable as soon as they are written, and the emulator paces them.

Reads never wait: with one thread nobody else could produce the awaited bytes,
so ``read(n)`` returns what is readable now, whatever the port's timeout.
The link is meant for one thread (the lock-step loop); it has no locks.

Names live in a module-level table, because pyserial opens a URL by name
only; :func:`create_link` refuses a name in use and :func:`remove_link` frees it.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from typing import Any

from serial.serialutil import PortNotOpenError, SerialBase, SerialException, to_bytes

from drivers.errors import DriverError

SCHEME = "ndsim"
_READY_TOLERANCE_S = 1e-9
"""Slack on ``ready_s <= clock()``: float sums of periods and link times may differ by an ulp."""

_LINKS: dict[str, InProcessLink] = {}


class InProcessLink:
    """Both ends of one in-process serial line, registered under ``name``.

    ``clock`` (seconds, the loop's time base) gates device-to-host bytes by their
    ``ready_s``; None delivers them at once.
    """

    def __init__(self, name: str, clock: Callable[[], float] | None = None) -> None:
        self.name = name
        self.clock = clock
        self._to_device = bytearray()
        self._to_host: deque[tuple[float, bytes]] = deque()
        self._head_offset = 0
        self.host_open = False
        self.host_settings: dict[str, Any] | None = None
        """The host port's settings (baudrate, bytesize, parity, ...) while it is open."""
        self.closed = False
        self.bytes_to_device = 0
        self.bytes_to_host = 0

    @property
    def url(self) -> str:
        return f"{SCHEME}://{self.name}"

    # -- device end ---------------------------------------------------------

    def device_read(self) -> bytes:
        """Everything the host wrote since the last call."""
        if not self._to_device:
            return b""
        data = bytes(self._to_device)
        self._to_device.clear()
        return data

    def device_write(self, data: bytes, ready_s: float = -math.inf) -> None:
        """Queue ``data`` for the host, readable once ``clock() >= ready_s``.

        Bytes keep their order: a chunk is never readable before the chunks
        written ahead of it.
        """
        if data:
            self._to_host.append((ready_s, bytes(data)))
            self.bytes_to_host += len(data)

    def device_pending(self) -> int:
        """Device-to-host bytes not yet read by the host (ready or not)."""
        return sum(len(chunk) for _, chunk in self._to_host) - self._head_offset

    def close(self) -> None:
        """Tear the line down and free the name; a host port open on it sees no more data."""
        self.closed = True
        self._to_host.clear()
        self._head_offset = 0
        if _LINKS.get(self.name) is self:
            del _LINKS[self.name]

    # -- host end -------------------------------------------------------------

    def _now_s(self) -> float:
        return math.inf if self.clock is None else self.clock() + _READY_TOLERANCE_S

    def host_available(self) -> int:
        now_s = self._now_s()
        n = -self._head_offset
        for ready_s, chunk in self._to_host:
            if ready_s > now_s:
                break
            n += len(chunk)
        return max(n, 0)

    def host_read(self, size: int) -> bytes:
        now_s = self._now_s()
        out = bytearray()
        queue = self._to_host
        while queue and len(out) < size:
            ready_s, chunk = queue[0]
            if ready_s > now_s:
                break
            take = chunk[self._head_offset:self._head_offset + size - len(out)]
            out += take
            self._head_offset += len(take)
            if self._head_offset >= len(chunk):
                queue.popleft()
                self._head_offset = 0
        return bytes(out)

    def host_write(self, data: bytes) -> int:
        if not self.closed:
            self._to_device += data
            self.bytes_to_device += len(data)
        return len(data)

    def host_reset_input(self) -> None:
        """Drop what is readable now (bytes still in flight stay in flight)."""
        self.host_read(self.host_available())

    def host_reset_output(self) -> None:
        self._to_device.clear()


def create_link(name: str, clock: Callable[[], float] | None = None) -> InProcessLink:
    """Register a new line as ``ndsim://name``; DriverError if the name is taken or invalid."""
    if not name or not all(c.isalnum() or c in "-_." for c in name):
        raise DriverError(f"ndsim link name {name!r} must be letters, digits, '-', '_' or '.'")
    if name in _LINKS:
        raise DriverError(f"ndsim link {name!r} already exists")
    link = InProcessLink(name, clock)
    _LINKS[name] = link
    return link


def get_link(name: str) -> InProcessLink | None:
    return _LINKS.get(name)


def remove_link(name: str) -> None:
    """Close and unregister ``name`` (no error if it does not exist)."""
    link = _LINKS.get(name)
    if link is not None:
        link.close()


def _name_from_url(url: str) -> str:
    scheme, sep, rest = url.partition("://")
    if not sep or scheme.lower() != SCHEME:
        raise SerialException(f"expected a URL like 'ndsim://NAME', got {url!r}")
    name = rest.strip("/")
    if not name:
        raise SerialException(f"no link name in {url!r} (expected 'ndsim://NAME')")
    return name


class Serial(SerialBase):  # type: ignore[misc]
    """The host end of an :class:`InProcessLink`, as a pyserial port."""

    is_open: bool

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._link: InProcessLink | None = None
        super().__init__(*args, **kwargs)

    def open(self) -> None:
        if self.is_open:
            raise SerialException("Port is already open.")
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        name = _name_from_url(str(self._port))
        link = _LINKS.get(name)
        if link is None or link.closed:
            raise SerialException(f"no emulator holds ndsim link {name!r} "
                                  f"(known: {sorted(_LINKS)})")
        if link.host_open:
            raise SerialException(f"ndsim link {name!r} is already open by another host port")
        self._link = link
        self._reconfigure_port()
        link.host_open = True
        self.is_open = True

    def close(self) -> None:
        if self.is_open and self._link is not None:
            self._link.host_open = False
            self._link.host_settings = None
        self.is_open = False
        self._link = None

    def _reconfigure_port(self) -> None:
        if self._link is not None:
            self._link.host_settings = self.get_settings()

    def _open_link(self) -> InProcessLink:
        if not self.is_open or self._link is None:
            raise PortNotOpenError()
        return self._link

    @property
    def in_waiting(self) -> int:
        return self._open_link().host_available()

    def read(self, size: int = 1) -> bytes:
        return self._open_link().host_read(size)

    def write(self, data: Any) -> int:
        link = self._open_link()
        if link.closed:
            raise SerialException(f"ndsim link {link.name!r} was closed by the device end")
        return link.host_write(to_bytes(data))

    def reset_input_buffer(self) -> None:
        self._open_link().host_reset_input()

    def reset_output_buffer(self) -> None:
        self._open_link().host_reset_output()

    @property
    def out_waiting(self) -> int:
        self._open_link()
        return 0

    def _update_break_state(self) -> None:
        """No break condition on an in-process line."""

    def _update_rts_state(self) -> None:
        """No modem lines on an in-process line."""

    def _update_dtr_state(self) -> None:
        """No modem lines on an in-process line."""

    @property
    def cts(self) -> bool:
        self._open_link()
        return True

    @property
    def dsr(self) -> bool:
        self._open_link()
        return True

    @property
    def ri(self) -> bool:
        self._open_link()
        return False

    @property
    def cd(self) -> bool:
        self._open_link()
        return True
