"""The device side of a Heidenhain ND readout's RS-232 interface.

:class:`NdReadoutEmulator` answers the host's bytes exactly as the readout does
(:mod:`drivers.nd_protocol`): STX -> the 17-character value frame, DC3 / DC1 ->
stop / resume output, ENQ and ``ESC A0301 CR`` -> error text, ``ESC A0000 CR``
-> identification, ``ESC A0200 CR`` -> the value as counts, ``ESC S0000 CR`` ->
counter reset (display zero), ``ESC F0000`` / ``ESC T....`` -> ACK; anything
else after ESC -> NAK.

The position comes from ``position_source()`` (metres), shown in mm rounded to
the display resolution (``resolution_mm``, 0.001 by default).

Transports (one per emulator):

- :meth:`~NdReadoutEmulator.open_inprocess` -- ``ndsim://NAME`` for lock-step runs,
  no threads. The rig calls :meth:`~NdReadoutEmulator.service` once per period,
  right after the loop wrote its request. A request seen at ``now_s`` latches
  the position at ``now_s``; the request was written at ``now_s`` and takes one
  character time on the line, the reply 17 more, so the reply is readable at
  ``now_s + (1 + 17) x bits / baud``. Give the link the loop's clock
  (``clock=virtual_clock.now_s``) and the reply is handed to the link at once
  with that ready time: readable by the driver's next read if the period is at
  least the link time. Without a clock, replies are released at the first
  ``service()`` at or after their ready time.
- :meth:`~NdReadoutEmulator.open_pty` -- a pseudo-terminal for a driver in another
  thread or process: the slave (in raw mode) is symlinked at a path; replies are
  written 17 character times after the request was seen. Service it from a
  test loop, or run :meth:`~NdReadoutEmulator.start` for a thread on the
  monotonic clock.

Faults (:class:`NdFaults`, switchable at any time through ``emulator.faults``):
silence, garbage lines, truncated frames, the ``?`` fault unit, a position jump,
and corrupted characters (read as NUL, which is what Linux delivers for a
parity error with INPCK on).

The ND 281B manual does not give the exact error-text or identification
strings beyond the model line; those here (``"NO ERROR"``, ``"SIGNAL FAULT"``)
are this emulator's placeholders.
"""

from __future__ import annotations

import errno
import math
import os
import pty
import random
import select
import threading
import time
import tty
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Final, Protocol, Self

from drivers import serialurl
from drivers.errors import DriverError
from drivers.nd_protocol import (
    ACK,
    CR,
    DC1,
    DC3,
    ENQ,
    ESC,
    NAK,
    ND_DEFAULT_FRAME,
    REPLY_CHARS,
    STX,
    UNIT_FAULT,
    UNIT_MM,
    CharFrame,
    char_time_s,
    format_counts_reply,
    format_reply,
    format_text_reply,
)
from drivers.serialurl.protocol_ndsim import InProcessLink

NO_ERROR_TEXT: Final = "NO ERROR"
FAULT_ERROR_TEXT: Final = "SIGNAL FAULT"
_ESC_MAX_CHARS: Final = 6
"""Command letter + 4 digits + CR after ESC."""
_GARBAGE_BYTES: Final = bytes(b for b in range(256) if b != 0x0A)


@dataclass
class NdFaults:
    """Fault injection, read at every request; flip fields at runtime.

    ``silent``: ignore every input. ``garbage``: answer STX with a line of
    random bytes (no LF inside) ended by CR LF. ``truncate_to``: send only the
    first N characters of each value frame. ``unit_fault``: frames carry the
    ``?`` unit and the error text reports a fault. ``jump_m``: added to the
    source position. ``corrupt``: one character of each value frame (not CR LF)
    becomes NUL.
    """

    silent: bool = False
    garbage: bool = False
    truncate_to: int | None = None
    unit_fault: bool = False
    jump_m: float = 0.0
    corrupt: bool = False

    def clear(self) -> None:
        """Back to a healthy readout."""
        self.silent = self.garbage = self.unit_fault = self.corrupt = False
        self.truncate_to = None
        self.jump_m = 0.0


class _DevicePort(Protocol):
    timed: bool
    """The transport delays bytes itself until their ready time (hand them over at once)."""
    transit: bool
    """Input is seen the instant it is written, so request bytes still take line time."""

    def read(self) -> bytes: ...
    def write(self, data: bytes, ready_s: float) -> None: ...
    def flush(self) -> None: ...
    def fileno(self) -> int | None: ...
    def close(self) -> None: ...


class _InProcessPort:
    transit = True

    def __init__(self, link: InProcessLink) -> None:
        self.link = link
        self.timed = link.clock is not None

    def read(self) -> bytes:
        return self.link.device_read()

    def write(self, data: bytes, ready_s: float) -> None:
        self.link.device_write(data, ready_s)

    def flush(self) -> None:
        """Nothing to flush: the link takes every byte at once."""

    def fileno(self) -> int | None:
        return None

    def close(self) -> None:
        self.link.close()


class _PtyPort:
    timed = False
    transit = False

    def __init__(self, link_path: str) -> None:
        master, slave = pty.openpty()
        try:
            tty.setraw(slave)
            os.set_blocking(master, False)
            self.slave_name = os.ttyname(slave)
            if os.path.islink(link_path):
                os.unlink(link_path)
            elif os.path.lexists(link_path):
                raise DriverError(f"{link_path!r} exists and is not a symlink; "
                                  f"not replacing it with the emulator's pty")
            os.symlink(self.slave_name, link_path)
        except BaseException:
            os.close(master)
            os.close(slave)
            raise
        self.master = master
        self.slave = slave
        self.link_path = link_path
        self._out = bytearray()

    def read(self) -> bytes:
        chunks = []
        while True:
            try:
                chunk = os.read(self.master, 4096)
            except BlockingIOError:
                break
            except OSError as err:
                if err.errno == errno.EIO:
                    break
                raise DriverError(f"ND emulator pty {self.slave_name}: read failed: {err}") \
                    from err
            if not chunk:
                break
            chunks.append(chunk)
        return b"".join(chunks)

    def write(self, data: bytes, ready_s: float) -> None:
        self._out += data
        self.flush()

    def flush(self) -> None:
        while self._out:
            try:
                n = os.write(self.master, self._out)
            except BlockingIOError:
                return
            except OSError as err:
                raise DriverError(f"ND emulator pty {self.slave_name}: write failed: {err}") \
                    from err
            del self._out[:n]

    def fileno(self) -> int | None:
        return self.master

    def close(self) -> None:
        try:
            if os.path.islink(self.link_path) and os.readlink(self.link_path) == self.slave_name:
                os.unlink(self.link_path)
        finally:
            os.close(self.master)
            os.close(self.slave)


def _decimals_of(resolution_mm: float) -> int:
    for decimals in range(1, 9):
        scaled = resolution_mm * 10**decimals
        if round(scaled) >= 1 and abs(scaled - round(scaled)) < 1e-6 * scaled:
            return decimals
    raise DriverError(f"display resolution {resolution_mm!r} mm needs more than 8 decimals")


class NdReadoutEmulator:
    """An ND readout on a serial line, answering from ``position_source()`` (metres).

    ``baud`` and ``frame`` set the line timing the emulator paces replies by
    (they are not enforced on the host port). ``seed`` makes garbage and
    corruption repeatable. ``output_buffer_chars`` bounds replies held while
    output is stopped by DC3 (the readout's 100-character buffer); more are
    dropped and counted.
    """

    def __init__(
        self,
        position_source: Callable[[], float],
        *,
        baud: int = 38400,
        frame: CharFrame = ND_DEFAULT_FRAME,
        resolution_mm: float = 0.001,
        model: str = "ND-281B",
        identification: tuple[str, ...] | None = None,
        sorting: str = " ",
        series: str = " ",
        seed: int = 0,
        output_buffer_chars: int = 100,
    ) -> None:
        if not (math.isfinite(resolution_mm) and resolution_mm > 0.0):
            raise DriverError(f"display resolution must be > 0 mm, not {resolution_mm!r}")
        if isinstance(baud, bool) or not isinstance(baud, int) or baud <= 0:
            raise DriverError(f"emulator baud must be a positive integer, not {baud!r}")
        self.position_source = position_source
        self.baud = baud
        self.frame = frame
        self.resolution_mm = resolution_mm
        self.decimals = _decimals_of(resolution_mm)
        self._pow10 = float(10**self.decimals)
        self._unit_counts = round(resolution_mm * self._pow10)
        self.identification = identification if identification is not None else (model,)
        self.sorting = sorting
        self.series = series
        self.output_buffer_chars = output_buffer_chars
        self.faults = NdFaults()
        self.char_time_s = char_time_s(baud, frame)
        self._rng = random.Random(seed)
        self._port: _DevicePort | None = None
        self._pending: deque[tuple[float, bytes]] = deque()
        self._tx_free_s = -math.inf
        self._released_until_s = -math.inf
        self._stopped = False
        self._esc: bytearray | None = None
        self._zero_mm = 0.0
        self.ref_mode = False
        self._thread: threading.Thread | None = None
        self._stop_event = threading.Event()
        self._wake_r: int | None = None
        self._wake_w: int | None = None
        self._lock = threading.Lock()
        self.thread_error: DriverError | None = None
        """Why the service thread ended early, if it did."""
        self.requests = 0
        self.replies = 0
        self.ignored_bytes = 0
        self.dropped_replies = 0
        self.esc_commands = 0
        self.last_latch_s = -math.inf
        self.last_value_mm = math.nan

    # -- transports --------------------------------------------------------------

    def open_inprocess(self, name: str, clock: Callable[[], float] | None = None) -> str:
        """Hold the device end of ``ndsim://name``; returns the URL for the driver."""
        self._require_no_port()
        serialurl.register()
        link = serialurl.create_link(name, clock)
        self._port = _InProcessPort(link)
        return link.url

    def open_pty(self, link_path: str) -> str:
        """Open a pty pair, raw mode, slave symlinked at ``link_path``; returns ``link_path``."""
        self._require_no_port()
        try:
            self._port = _PtyPort(link_path)
        except OSError as err:
            raise DriverError(f"cannot set up the ND emulator pty at {link_path!r}: {err}") \
                from err
        return link_path

    @property
    def link(self) -> InProcessLink | None:
        """The in-process link, when that is the transport."""
        return self._port.link if isinstance(self._port, _InProcessPort) else None

    @property
    def slave_name(self) -> str | None:
        """The pty slave's device name (``/dev/pts/N``), when that is the transport."""
        return self._port.slave_name if isinstance(self._port, _PtyPort) else None

    def fileno(self) -> int | None:
        """The pty master fd, for a caller's own select loop; None in-process."""
        return self._port.master if isinstance(self._port, _PtyPort) else None

    def _require_no_port(self) -> None:
        if self._port is not None:
            raise DriverError("this ND emulator already has a transport")

    # -- the device ---------------------------------------------------------------

    def service(self, now_s: float) -> None:
        """Take the host's bytes as arriving at ``now_s``, answer them, release due replies."""
        port = self._port
        if port is None:
            raise DriverError("ND emulator has no transport: call open_inprocess or open_pty")
        with self._lock:
            data = port.read()
            for i, byte in enumerate(data):
                arrival_s = now_s + (i + 1) * self.char_time_s if port.transit else now_s
                self._on_byte(byte, now_s, arrival_s)
            self._release(port, now_s)
            port.flush()

    def next_ready_s(self) -> float:
        """When the next held reply is due (inf if none, or output is stopped)."""
        if self._stopped or not self._pending:
            return math.inf
        return self._pending[0][0]

    def _release(self, port: _DevicePort, now_s: float) -> None:
        pending = self._pending
        if self._stopped:
            return
        while pending and (port.timed or pending[0][0] <= now_s):
            ready_s, data = pending.popleft()
            port.write(data, ready_s)
            self._released_until_s = ready_s

    def _queue(self, data: bytes, now_s: float, arrival_s: float) -> None:
        if self._stopped:
            held = sum(len(d) for _, d in self._pending)
            if held + len(data) > self.output_buffer_chars:
                self.dropped_replies += 1
                return
            self._pending.append((math.nan, data))
            self.replies += 1
            return
        start_s = max(arrival_s, self._tx_free_s)
        ready_s = start_s + len(data) * self.char_time_s
        self._tx_free_s = ready_s
        self._pending.append((ready_s, data))
        self.replies += 1

    def _on_byte(self, byte: int, now_s: float, arrival_s: float) -> None:
        if self.faults.silent:
            self.ignored_bytes += 1
            return
        esc = self._esc
        if esc is not None:
            if byte == CR:
                self._esc = None
                self._on_esc(bytes(esc), now_s, arrival_s)
            elif len(esc) >= _ESC_MAX_CHARS - 1 or byte == ESC:
                self._esc = bytearray() if byte == ESC else None
                self._queue(bytes([NAK]), now_s, arrival_s)
            else:
                esc.append(byte)
            return
        if byte == STX:
            self.requests += 1
            self._queue(self._value_reply(now_s), now_s, arrival_s)
        elif byte == DC3:
            self._stopped = True
        elif byte == DC1:
            self._resume(arrival_s)
        elif byte == ENQ:
            self._queue(format_text_reply((self.error_text,)), now_s, arrival_s)
        elif byte == ESC:
            self._esc = bytearray()
        else:
            self.ignored_bytes += 1

    def _resume(self, now_s: float) -> None:
        if not self._stopped:
            return
        self._stopped = False
        t_s = max(now_s, self._released_until_s)
        held = list(self._pending)
        self._pending.clear()
        for _, data in held:
            t_s += len(data) * self.char_time_s
            self._pending.append((t_s, data))
        self._tx_free_s = t_s

    def _on_esc(self, command: bytes, now_s: float, arrival_s: float) -> None:
        self.esc_commands += 1
        reply: bytes
        if command == b"A0000":
            reply = format_text_reply(self.identification)
        elif command == b"A0200":
            counts = self._display_counts(now_s)
            reply = format_counts_reply(counts) if counts is not None else bytes([NAK])
        elif command == b"A0301":
            reply = format_text_reply((self.error_text,))
        elif command == b"S0000":
            raw_mm = self._raw_mm()
            if math.isfinite(raw_mm):
                self._zero_mm += self._quantise_mm(raw_mm - self._zero_mm)
            reply = bytes([ACK])
        elif command == b"F0000":
            self.ref_mode = not self.ref_mode
            reply = bytes([ACK])
        elif len(command) == 5 and command[:1] in (b"T", b"S") and command[1:].isdigit():
            reply = bytes([ACK])
        else:
            reply = bytes([NAK])
        self._queue(reply, now_s, arrival_s)

    @property
    def error_text(self) -> str:
        return FAULT_ERROR_TEXT if self.faults.unit_fault else NO_ERROR_TEXT

    def _raw_mm(self) -> float:
        return (float(self.position_source()) + self.faults.jump_m) * 1e3

    def _quantise_mm(self, value_mm: float) -> float:
        return round(value_mm / self.resolution_mm) * self._unit_counts / self._pow10

    def _display_counts(self, now_s: float) -> int | None:
        """The displayed value in units of its last digit, or None if not displayable."""
        value_mm = self._raw_mm() - self._zero_mm
        self.last_latch_s = now_s
        if not math.isfinite(value_mm):
            return None
        counts = round(value_mm / self.resolution_mm) * self._unit_counts
        return counts if abs(counts) <= 999_999_999 else None

    def _value_reply(self, now_s: float) -> bytes:
        faults = self.faults
        if faults.garbage:
            n = self._rng.randint(1, 2 * REPLY_CHARS)
            return bytes(self._rng.choices(_GARBAGE_BYTES, k=n)) + b"\r\n"
        counts = self._display_counts(now_s)
        if counts is None or faults.unit_fault:
            value_mm = math.nan if counts is None else counts / self._pow10
            self.last_value_mm = math.nan
            frame = format_reply(value_mm, self.decimals, unit=UNIT_FAULT,
                                 sorting=self.sorting, series=self.series)
        else:
            value_mm = counts / self._pow10
            self.last_value_mm = value_mm
            frame = format_reply(value_mm, self.decimals, unit=UNIT_MM,
                                 sorting=self.sorting, series=self.series)
        if faults.corrupt:
            i = self._rng.randrange(REPLY_CHARS - 2)
            frame = frame[:i] + b"\x00" + frame[i + 1:]
        if faults.truncate_to is not None:
            frame = frame[:max(0, faults.truncate_to)]
        return frame

    # -- real-time thread (pty) -----------------------------------------------------

    def start(self) -> None:
        """Serve the pty from a thread on the monotonic clock until :meth:`stop`."""
        if not isinstance(self._port, _PtyPort):
            raise DriverError("the service thread is for the pty transport; "
                              "lock-step runs call service() instead")
        if self._thread is not None:
            return
        self._wake_r, self._wake_w = os.pipe()
        self._stop_event.clear()
        self._thread = threading.Thread(target=self._serve, name="nd-readout-emulator",
                                        daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        port = self._port
        assert isinstance(port, _PtyPort) and self._wake_r is not None
        fds = [port.master, self._wake_r]
        try:
            while not self._stop_event.is_set():
                wait_s = min(max(self.next_ready_s() - time.monotonic(), 0.0), 0.05)
                select.select(fds, [], [], wait_s)
                self.service(time.monotonic())
        except DriverError as err:
            self.thread_error = err

    def stop(self) -> None:
        """Stop the service thread (if running) and wait for it."""
        thread = self._thread
        if thread is None:
            return
        self._stop_event.set()
        assert self._wake_w is not None and self._wake_r is not None
        os.write(self._wake_w, b"x")
        thread.join()
        os.close(self._wake_r)
        os.close(self._wake_w)
        self._thread = self._wake_r = self._wake_w = None

    def close(self) -> None:
        """Stop serving and release the transport (removes the pty link); idempotent."""
        self.stop()
        port, self._port = self._port, None
        if port is not None:
            port.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def stats(self) -> dict[str, Any]:
        return {
            "requests": self.requests,
            "replies": self.replies,
            "ignored_bytes": self.ignored_bytes,
            "dropped_replies": self.dropped_replies,
            "esc_commands": self.esc_commands,
            "held_replies": len(self._pending),
            "stopped": self._stopped,
            "thread_error": None if self.thread_error is None else str(self.thread_error),
            "last_latch_s": self.last_latch_s,
            "last_value_mm": self.last_value_mm,
        }
