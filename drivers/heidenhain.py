"""Heidenhain ND-series readout over RS-232: the encoder driver of the rig.

The ROD 426 encoder is counted by an ND readout, which the host polls: one STX
out, one 17-character value back (:mod:`drivers.nd_protocol`). The link budget
is a physical limit (198 bit times per sample at 7E2: 5.16 ms at 38400 baud), so
the driver is pipelined and never blocks the loop: each :meth:`read` consumes
whatever bytes have arrived, decodes complete replies, and sends the next STX
when no request is outstanding.

The port is opened with ``serial.serial_for_url``: a device path, a pty path,
``socket://``, ``spy://``, ``loop://`` or the in-process ``ndsim://NAME`` all work.

Sample semantics (what :meth:`read` returns):

- ``position_m`` is always the newest *accepted* value,
  ``offset_m + sign * scale_m_per_unit * value_mm`` (NaN before the first one).
  A malformed frame, a fault frame (unit ``?``), an inch frame under
  ``inch="reject"`` or an implausible jump never becomes the position.
- ``stamp_s`` is when that value was latched: the request's send time (the
  ``now_s`` of the read that sent it) plus one character time, when the STX has
  reached the readout. ``seq`` counts accepted values from 0.
- ``ok`` is False, with ``status`` saying why, when there is no accepted value
  yet; when the newest reply was bad (malformed, fault, rejected unit,
  implausible jump, unsolicited) until the next accepted value; after a serial
  I/O error until the next accepted value; or when the newest accepted value is
  older than ``stale_limit_s``. A request timeout alone does not clear ``ok``:
  the stale limit is the tolerance for missing replies.

Request/reply matching: at most one request is outstanding, and the first
complete line after it is its reply. A line with no request outstanding is
unsolicited (bad) and, like a timeout, starts a resync: the receive buffer is
dropped, one read passes without a request (anything arriving then is
discarded as a late reply), then polling resumes. Malformed bytes are dropped
up to the next LF; a run of more than 17 bytes without LF is one bad frame.
"""

from __future__ import annotations

import math
import termios
from collections.abc import Mapping
from typing import Any, Final

import serial

from drivers import serialurl
from drivers.base import NO_SAMPLE, Encoder, EncoderSample
from drivers.errors import DriverConfigError, DriverError
from drivers.nd_protocol import (
    MM_PER_INCH,
    REPLY_CHARS,
    REQUEST,
    UNIT_FAULT,
    UNIT_INCH,
    CharFrame,
    NdReply,
    char_time_s,
    decode_reply,
    exchange_time_s,
)

INCH_POLICIES: Final = ("reject", "convert")
CONFIG_KEYS: Final = frozenset({
    "driver", "port", "baud", "frame", "bytesize", "parity", "stopbits", "scale_m_per_unit",
    "offset_m", "sign", "request_timeout_s", "stale_limit_s", "inch", "max_speed_m_per_s",
    "parity_check",
})
"""Keys :meth:`HeidenhainNdEncoder.from_config` accepts (``driver`` is ignored)."""

_OK: Final = "ok"


class HeidenhainNdEncoder(Encoder):
    """Pipelined, non-blocking poller of a Heidenhain ND readout.

    Settings are SI. ``scale_m_per_unit`` is metres per readout unit (the
    readout reports mm: 1e-3); inch frames are multiplied by 25.4 first when
    ``inch="convert"``, rejected when ``"reject"``. ``max_speed_m_per_s``
    (optional) rejects a value farther from the last accepted one than that
    speed allows in the time between their latches (a digit hit by noise, a
    readout reset). ``parity_check`` turns on kernel parity checking (termios
    INPCK, which pyserial leaves off) on fd-based ports, so a character with a
    parity error reads as NUL and fails the strict parse instead of passing as
    a wrong digit.

    ``request_timeout_s`` defaults to max(30 ms, 4 exchange times), covering a
    USB adapter's 16 ms latency timer; ``stale_limit_s`` to twice the timeout
    plus one exchange, or two loop periods plus one exchange if longer, so one
    lost reply does not make the value stale. ``period_s``, when given, is
    checked with :meth:`check_period`.
    ``key_prefix`` names the configuration table in error messages.
    """

    def __init__(
        self,
        port: str,
        *,
        baud: int = 38400,
        bytesize: int = 7,
        parity: str = "E",
        stopbits: int = 2,
        scale_m_per_unit: float = 1e-3,
        offset_m: float = 0.0,
        sign: int = 1,
        request_timeout_s: float | None = None,
        stale_limit_s: float | None = None,
        inch: str = "reject",
        max_speed_m_per_s: float | None = None,
        parity_check: bool = True,
        period_s: float | None = None,
        key_prefix: str = "encoder",
    ) -> None:
        self._key_prefix = key_prefix
        if not isinstance(port, str) or not port:
            raise DriverConfigError(self._key("port"), f"must be a port path or URL, not {port!r}")
        if isinstance(baud, bool) or not isinstance(baud, int) or not 0 < baud <= 10_000_000:
            raise DriverConfigError(self._key("baud"), f"must be a positive integer, not {baud!r}")
        if isinstance(bytesize, bool) or bytesize not in (7, 8):
            raise DriverConfigError(self._key("bytesize"), f"must be 7 or 8, not {bytesize!r}")
        if isinstance(stopbits, bool) or stopbits not in (1, 2):
            raise DriverConfigError(self._key("stopbits"), f"must be 1 or 2, not {stopbits!r}")
        try:
            if not isinstance(parity, str):
                raise ValueError(f"parity must be a string, not {parity!r}")
            self._frame = CharFrame(bytesize, CharFrame.parity_letter(parity), stopbits)
        except ValueError as err:
            raise DriverConfigError(self._key("parity"), str(err)) from err
        self._baud = baud
        self._scale_m_per_unit = self._positive(scale_m_per_unit, "scale_m_per_unit")
        self._offset_m = self._finite(offset_m, "offset_m")
        if isinstance(sign, bool) or sign not in (1, -1):
            raise DriverConfigError(self._key("sign"), f"must be +1 or -1, not {sign!r}")
        self._sign = float(sign)
        if inch not in INCH_POLICIES:
            raise DriverConfigError(self._key("inch"), f"must be one of {INCH_POLICIES}, "
                                                       f"not {inch!r}")
        self._inch_factor = MM_PER_INCH if inch == "convert" else math.nan
        self._max_speed_m_per_s = (None if max_speed_m_per_s is None
                                   else self._positive(max_speed_m_per_s, "max_speed_m_per_s"))
        self._char_time_s = char_time_s(baud, self._frame)
        self._exchange_s = exchange_time_s(baud, self._frame)
        if request_timeout_s is None:
            request_timeout_s = max(0.030, 4.0 * self._exchange_s)
        self._timeout_s = self._positive(request_timeout_s, "request_timeout_s")
        if self._timeout_s < self._exchange_s:
            raise DriverConfigError(
                self._key("request_timeout_s"),
                f"{self._timeout_s:g} s is shorter than one request and reply take on the line "
                f"({self._exchange_s * 1e3:.2f} ms at {baud} baud {self._frame})")
        if stale_limit_s is None:
            # one lost reply must not make the value stale, at any loop period
            stale_limit_s = max(2.0 * self._timeout_s + self._exchange_s,
                                2.0 * period_s + self._exchange_s if period_s else 0.0)
        self._stale_limit_s = self._positive(stale_limit_s, "stale_limit_s")
        if self._stale_limit_s < self._exchange_s:
            raise DriverConfigError(
                self._key("stale_limit_s"),
                f"{self._stale_limit_s:g} s is shorter than one request and reply take on the "
                f"line ({self._exchange_s * 1e3:.2f} ms)")
        if period_s is not None:
            self.check_period(period_s)

        self._url = port
        self._rx = bytearray()
        self._skipping = False
        self._outstanding = False
        self._on_cue = False
        self._t_req_s = -math.inf
        self._resync = False
        self._has_value = False
        self._position_m = math.nan
        self._stamp_s = -math.inf
        self._seq = -1
        self._fault: str | None = None
        self._stale = False
        self._stale_status = f"stale: no accepted value for more than {self._stale_limit_s:g} s"
        self._sample = NO_SAMPLE
        self._last_now_s = -math.inf
        self._frames_good = 0
        self._frames_bad = 0
        self._frames_fault = 0
        self._frames_rejected = 0
        self._unsolicited = 0
        self._timeouts = 0
        self._requests = 0
        self._write_failures = 0
        self._io_errors = 0
        self._bytes_in = 0
        self._bytes_discarded = 0
        self._last_error: str | None = None
        self._port = self._open(port)
        self._parity_check = False
        self._parity_check_note = "off"
        if parity_check and self._frame.parity != "N":
            self._parity_check, self._parity_check_note = _enable_parity_check(self._port)
        self._publish()

    # -- configuration ------------------------------------------------------------

    @classmethod
    def from_config(cls, mapping: Mapping[str, Any], *, key_prefix: str = "encoder",
                    period_s: float | None = None) -> HeidenhainNdEncoder:
        """Build from a configuration table (e.g. ``[encoder]`` of the daemon's TOML).

        Keys: ``port`` (required), ``baud``, ``frame`` (``"7E2"``) or ``bytesize`` /
        ``parity`` / ``stopbits``, ``scale_m_per_unit``, ``offset_m``, ``sign``,
        ``request_timeout_s``, ``stale_limit_s``, ``inch``, ``max_speed_m_per_s``,
        ``parity_check``; ``driver`` is ignored. Unknown keys and bad values raise
        DriverConfigError naming ``<key_prefix>.<key>``.
        """
        def key(name: str) -> str:
            return f"{key_prefix}.{name}" if key_prefix else name

        for name in mapping:
            if name not in CONFIG_KEYS:
                raise DriverConfigError(key(name), f"unknown key; known: {sorted(CONFIG_KEYS)}")
        if "port" not in mapping:
            raise DriverConfigError(key("port"), "missing (a port path or URL)")
        kwargs: dict[str, Any] = {}
        for name, types in (("port", (str,)), ("baud", (int,)), ("bytesize", (int,)),
                            ("parity", (str,)), ("stopbits", (int,)), ("sign", (int,)),
                            ("inch", (str,)), ("parity_check", (bool,)),
                            ("scale_m_per_unit", (int, float)), ("offset_m", (int, float)),
                            ("request_timeout_s", (int, float)), ("stale_limit_s", (int, float)),
                            ("max_speed_m_per_s", (int, float))):
            if name not in mapping:
                continue
            value = mapping[name]
            if (isinstance(value, bool) and bool not in types) or not isinstance(value, types):
                expected = " or ".join(t.__name__ for t in types)
                raise DriverConfigError(key(name), f"must be {expected}, not {value!r}")
            kwargs[name] = float(value) if float in types else value
        if "frame" in mapping:
            if any(k in mapping for k in ("bytesize", "parity", "stopbits")):
                raise DriverConfigError(key("frame"),
                                        "give either frame or bytesize/parity/stopbits, not both")
            text = mapping["frame"]
            if not isinstance(text, str):
                raise DriverConfigError(key("frame"), f"must be a string like '7E2', not {text!r}")
            try:
                frame = CharFrame.parse(text)
            except ValueError as err:
                raise DriverConfigError(key("frame"), str(err)) from err
            kwargs.update(bytesize=frame.bytesize, parity=frame.parity, stopbits=frame.stopbits)
        return cls(**kwargs, period_s=period_s, key_prefix=key_prefix)

    def check_period(self, period_s: float, key: str = "controller.period_s") -> None:
        """Raise DriverConfigError if the link cannot deliver a fresh value every ``period_s``.

        Also rejects a stale limit shorter than the period (every value would be
        stale before the next one could arrive).
        """
        if not isinstance(period_s, (int, float)) or not math.isfinite(period_s) or period_s <= 0:
            raise DriverConfigError(key, f"must be a positive number of seconds, not {period_s!r}")
        min_s = self.min_period_s()
        if period_s < min_s * (1.0 - 1e-12):
            raise DriverConfigError(
                key,
                f"{period_s * 1e3:g} ms is faster than the encoder link can deliver: one STX and "
                f"its 17-character reply take {min_s * 1e3:.2f} ms at {self._baud} baud "
                f"{self._frame} ({self._frame.bits_per_char} bits per character, at most "
                f"{1.0 / min_s:.0f} samples/s); lengthen the period or raise the readout's "
                f"baud rate ({self._key('baud')})")
        if self._stale_limit_s < period_s:
            raise DriverConfigError(
                self._key("stale_limit_s"),
                f"{self._stale_limit_s:g} s is shorter than the loop period {period_s:g} s: "
                f"every value would be stale")

    def min_period_s(self) -> float:
        """One request plus one reply on the line: (1 + 17) x bits per character / baud."""
        return self._exchange_s

    @property
    def char_time_s(self) -> float:
        """Seconds per character on this link (the latch delay after a request)."""
        return self._char_time_s

    @property
    def frame(self) -> CharFrame:
        return self._frame

    @property
    def baud(self) -> int:
        return self._baud

    @property
    def port(self) -> Any:
        """The open pyserial port (diagnostics and tests; the driver owns it)."""
        return self._port

    @property
    def url(self) -> str:
        return self._url

    # -- the loop's call --------------------------------------------------------------

    def read(self, now_s: float) -> EncoderSample:
        """Consume arrived bytes, decode replies, send the next STX if due; never blocks."""
        if self._closed:
            raise DriverError(f"encoder on {self._url} is closed")
        self._last_now_s = now_s
        port = self._port
        resyncing = self._resync
        data = b""
        try:
            waiting = port.in_waiting
            if waiting:
                data = port.read(waiting)
        except (serial.SerialException, OSError) as err:
            self._io_error("read", err)
        if data:
            self._bytes_in += len(data)
            if resyncing:
                self._bytes_discarded += len(data)
            else:
                self._feed(data)
        if resyncing:
            self._resync = False
        elif self._outstanding and now_s - self._t_req_s > self._timeout_s:
            self._timeouts += 1
            partial = len(self._rx)
            self._last_error = (f"timeout: no complete reply {self._timeout_s:g} s after the "
                                f"request ({partial} bytes of a partial reply)")
            self._start_resync()
            if not self._has_value:
                self._publish()
        if not self._outstanding and not self._resync and not self._on_cue:
            self._send_request(now_s)
        if self._has_value:
            stale = now_s - self._stamp_s > self._stale_limit_s
            if stale != self._stale:
                self._stale = stale
                self._publish()
        return self._sample

    def prefetch(self, now_s: float) -> bool:
        """Request on cue from now on; send an STX now unless one is outstanding.

        The loop calls this ``lead`` seconds before each deadline; the reply (one
        exchange time later) is then read at the deadline, latched ``lead`` earlier.
        A request still outstanding is left to :meth:`read`'s timeout handling.
        """
        if self._closed:
            raise DriverError(f"encoder on {self._url} is closed")
        self._on_cue = True
        if not self._outstanding and not self._resync:
            self._send_request(now_s)
        return True

    # -- internals ------------------------------------------------------------------------

    def _send_request(self, now_s: float) -> None:
        try:
            written = self._port.write(REQUEST)
        except (serial.SerialException, OSError) as err:
            self._write_failures += 1
            self._io_error("write", err)
            return
        if written != 1:
            self._write_failures += 1
            self._last_error = "request not written (output buffer full)"
            return
        self._requests += 1
        self._outstanding = True
        self._t_req_s = now_s

    def _start_resync(self) -> None:
        self._outstanding = False
        self._resync = True
        self._bytes_discarded += len(self._rx)
        self._rx.clear()
        self._skipping = False

    def _feed(self, data: bytes) -> None:
        rx = self._rx
        if not rx and not self._skipping and len(data) == REPLY_CHARS \
                and data.find(b"\n") == REPLY_CHARS - 1:
            self._on_line(data)
            return
        rx += data
        while True:
            end = rx.find(b"\n")
            if end < 0:
                if self._skipping:
                    self._bytes_discarded += len(rx)
                    rx.clear()
                elif len(rx) > REPLY_CHARS:
                    self._skipping = True
                    self._bytes_discarded += len(rx)
                    self._on_bad(f"{len(rx)} bytes without LF")
                    rx.clear()
                return
            if self._skipping:
                self._skipping = False
                self._bytes_discarded += end + 1
                del rx[:end + 1]
                continue
            line = bytes(rx[:end + 1])
            del rx[:end + 1]
            self._on_line(line)
            if self._resync:
                return

    def _on_line(self, line: bytes) -> None:
        if not self._outstanding:
            self._unsolicited += 1
            self._frames_bad += 1
            self._last_error = f"unsolicited frame {line!r} (no request outstanding); resync"
            self._set_fault(f"bad frame: unsolicited {line!r}")
            self._start_resync()
            return
        result = decode_reply(line)
        if isinstance(result, str):
            self._on_bad(f"{result} in {line!r}")
        else:
            self._on_reply(result)

    def _on_bad(self, reason: str) -> None:
        self._outstanding = False
        self._frames_bad += 1
        self._last_error = f"bad frame: {reason}"
        self._set_fault(self._last_error)

    def _on_reply(self, reply: NdReply) -> None:
        self._outstanding = False
        if reply.unit == UNIT_FAULT:
            self._frames_fault += 1
            self._last_error = "device fault: the readout reports unit '?'"
            self._set_fault(self._last_error)
            return
        value_mm = reply.value
        if reply.unit == UNIT_INCH:
            value_mm *= self._inch_factor
            if math.isnan(value_mm):
                self._frames_rejected += 1
                self._last_error = (f"inch value {reply.value!r} rejected "
                                    f"({self._key('inch')} = 'reject')")
                self._set_fault(self._last_error)
                return
        position_m = self._offset_m + self._sign * self._scale_m_per_unit * value_mm
        stamp_s = self._t_req_s + self._char_time_s
        limit = self._max_speed_m_per_s
        if limit is not None and self._has_value:
            step_m = abs(position_m - self._position_m)
            if step_m > limit * (stamp_s - self._stamp_s):
                self._frames_rejected += 1
                self._last_error = (f"implausible jump of {step_m:.6g} m in "
                                    f"{stamp_s - self._stamp_s:.6g} s (limit {limit:g} m/s)")
                self._set_fault(self._last_error)
                return
        self._frames_good += 1
        self._has_value = True
        self._position_m = position_m
        self._stamp_s = stamp_s
        self._seq += 1
        self._fault = None
        self._stale = False
        self._publish()

    def _io_error(self, op: str, err: BaseException) -> None:
        self._io_errors += 1
        self._last_error = f"serial {op} error on {self._url}: {err}"
        self._set_fault(self._last_error)

    def _set_fault(self, reason: str) -> None:
        self._fault = reason
        self._publish()

    def _publish(self) -> None:
        if not self._has_value:
            status = "no value yet" if self._last_error is None else \
                f"no value yet: {self._last_error}"
            self._sample = EncoderSample(math.nan, -math.inf, -1, False, status)
            return
        if self._fault is not None:
            ok, status = False, self._fault
        elif self._stale:
            ok, status = False, self._stale_status
        else:
            ok, status = True, _OK
        self._sample = EncoderSample(self._position_m, self._stamp_s, self._seq, ok, status)

    def _open(self, url: str) -> Any:
        serialurl.register()
        try:
            port = serial.serial_for_url(
                url, do_not_open=True, baudrate=self._baud, bytesize=self._frame.bytesize,
                parity=self._frame.parity, stopbits=self._frame.stopbits, timeout=0,
                xonxoff=False, rtscts=False, dsrdtr=False)
            # fd-based ports: 0 makes write() non-blocking; loop:// and others treat 0
            # as "always time out", and never block on one byte anyway.
            port.write_timeout = 0 if isinstance(port, serial.Serial) else None
            port.open()
        except (serial.SerialException, OSError, ValueError) as err:
            raise DriverError(f"cannot open encoder port {url!r} ({self._baud} baud "
                              f"{self._frame}): {err}") from err
        return port

    def _close(self) -> None:
        try:
            self._port.close()
        except (serial.SerialException, OSError) as err:
            raise DriverError(f"closing encoder port {self._url!r} failed: {err}") from err

    def stats(self) -> dict[str, Any]:
        """Counters since open; ``last_sample_age_s`` is relative to the last read's ``now_s``."""
        return {
            "frames_good": self._frames_good,
            "frames_bad": self._frames_bad,
            "frames_fault": self._frames_fault,
            "frames_rejected": self._frames_rejected,
            "unsolicited": self._unsolicited,
            "timeouts": self._timeouts,
            "requests": self._requests,
            "write_failures": self._write_failures,
            "io_errors": self._io_errors,
            "bytes_in": self._bytes_in,
            "bytes_discarded": self._bytes_discarded,
            "last_error": self._last_error,
            "last_sample_age_s": (self._last_now_s - self._stamp_s if self._has_value
                                  else math.inf),
            "parity_check": self._parity_check,
            "parity_check_note": self._parity_check_note,
            "min_period_s": self._exchange_s,
        }

    # -- helpers ----------------------------------------------------------------------------

    def _key(self, name: str) -> str:
        return f"{self._key_prefix}.{name}" if self._key_prefix else name

    def _finite(self, value: float, name: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) \
                or not math.isfinite(value):
            raise DriverConfigError(self._key(name), f"must be a finite number, not {value!r}")
        return float(value)

    def _positive(self, value: float, name: str) -> float:
        value = self._finite(value, name)
        if value <= 0.0:
            raise DriverConfigError(self._key(name), f"must be > 0, not {value!r}")
        return value


def _enable_parity_check(port: Any) -> tuple[bool, str]:
    """Set termios INPCK (and clear IGNPAR, PARMRK, ISTRIP) on an fd-based port.

    With that, Linux delivers a character received with a parity error as NUL,
    which the strict parser rejects. Ports without a tty fd (``loop://``,
    ``ndsim://``, sockets) keep whatever they do; the reason is returned.
    """
    try:
        fd = port.fileno()
        attrs = termios.tcgetattr(fd)
        attrs[0] = (attrs[0] | termios.INPCK) & ~(termios.IGNPAR | termios.PARMRK
                                                  | termios.ISTRIP)
        termios.tcsetattr(fd, termios.TCSANOW, attrs)
    except (AttributeError, OSError, ValueError, termios.error) as err:
        return False, f"not available on this port: {err!r}"
    return True, "termios INPCK on"
