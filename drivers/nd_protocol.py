"""The Heidenhain ND-readout RS-232 protocol, shared by the driver and the emulator.

One description of the bytes on the wire, so the host side
(:mod:`drivers.heidenhain`) and the device side
(:mod:`drivers.emulators.nd_readout`) cannot drift apart. Pure functions only:
no I/O, no clock.

Source: ND 281B user manual, data interface chapter (summarised in
``/work/shared/reference/protocols.md`` section 1).

The value reply to STX is 17 characters::

    index  0      sign, ``+`` or ``-``
           1-10   the value with its decimal point, leading zeros as blanks
           11     one blank
           12     unit: blank = mm, ``"`` = inch, ``?`` = fault
           13     sorting status ``<``, ``=``, ``>``, ``?`` or blank
           14     series flag ``S`` (MIN), ``A`` (actual), ``G`` (MAX), ``D`` (DIFF) or blank
           15-16  CR LF

e.g. -5.23 mm with status ``=`` and flag ``A`` is ``b"-      5.23  =A\\r\\n"``.

Parsing is strict: a frame is accepted only if every character is one the
manual allows at its position, and the value field holds blanks, then digits
with exactly one decimal point (at least one digit, no inner blanks). A frame
whose unit is ``?`` is a device fault; its value field is not a position and is
not interpreted.

The ``ESC A0200`` reply (``STX`` sign, 9 digits without decimal point, CR LF,
13 characters) is described here too, for the emulator and for a host that
prefers integer counts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

from drivers.errors import ProtocolError

STX: Final = 0x02
"""Request: send the current value."""
ENQ: Final = 0x05
"""Request: send the error message."""
ACK: Final = 0x06
NAK: Final = 0x15
DC1: Final = 0x11
"""Resume output (XON)."""
DC3: Final = 0x13
"""Stop output (XOFF)."""
ESC: Final = 0x1B
CR: Final = 0x0D
LF: Final = 0x0A

REQUEST: Final = b"\x02"
"""The one-character value request the driver sends."""
REQUEST_CHARS: Final = 1
REPLY_CHARS: Final = 17
"""Characters in a value reply, CR LF included."""
VALUE_FIELD_CHARS: Final = 10
COUNTS_REPLY_CHARS: Final = 13
"""Characters in an ``ESC A0200`` reply: STX, sign, 9 digits, CR LF."""

UNIT_MM: Final = " "
UNIT_INCH: Final = '"'
UNIT_FAULT: Final = "?"
SORTING_CHARS: Final = " <=>?"
SERIES_CHARS: Final = " SAGD"

MM_PER_INCH: Final = 25.4

ESC_IDENTIFY: Final = b"\x1bA0000\r"
ESC_COUNTS: Final = b"\x1bA0200\r"
ESC_ERROR_TEXT: Final = b"\x1bA0301\r"
ESC_TOGGLE_REF: Final = b"\x1bF0000\r"
ESC_RESET_COUNTER: Final = b"\x1bS0000\r"

_PLUS: Final = 0x2B
_MINUS: Final = 0x2D
_BLANK: Final = 0x20
_UNIT_BYTES: Final = b' "?'
_SORTING_BYTES: Final = SORTING_CHARS.encode("ascii")
_SERIES_BYTES: Final = SERIES_CHARS.encode("ascii")
_PARITY_LETTERS: Final = {"N": "N", "E": "E", "O": "O", "NONE": "N", "EVEN": "E", "ODD": "O"}


@dataclass(frozen=True, slots=True)
class CharFrame:
    """An asynchronous character frame: data bits, parity, stop bits (``7E2``).

    ``parity`` is a pyserial letter: ``"N"``, ``"E"`` or ``"O"``.
    """

    bytesize: int = 7
    parity: str = "E"
    stopbits: int = 2

    def __post_init__(self) -> None:
        if self.bytesize not in (7, 8):
            raise ValueError(f"bytesize must be 7 or 8, not {self.bytesize!r}")
        if self.parity not in ("N", "E", "O"):
            raise ValueError(f"parity must be 'N', 'E' or 'O', not {self.parity!r}")
        if self.stopbits not in (1, 2):
            raise ValueError(f"stopbits must be 1 or 2, not {self.stopbits!r}")

    @property
    def bits_per_char(self) -> int:
        """Bit times on the line per character: 1 start + data + parity + stop."""
        return 1 + self.bytesize + (0 if self.parity == "N" else 1) + self.stopbits

    @classmethod
    def parse(cls, text: str) -> CharFrame:
        """``"7E2"`` -> CharFrame(7, "E", 2); raises ValueError naming the text."""
        t = text.strip().upper()
        if len(t) != 3 or not t[0].isdigit() or not t[2].isdigit():
            raise ValueError(f"character frame {text!r} is not like '7E2'")
        return cls(int(t[0]), t[1], int(t[2]))

    @staticmethod
    def parity_letter(text: str) -> str:
        """Normalise ``"even"``/``"E"``/... to the pyserial letter; ValueError otherwise."""
        letter = _PARITY_LETTERS.get(text.strip().upper())
        if letter is None:
            raise ValueError(f"parity {text!r} is not one of N, E, O (none, even, odd)")
        return letter

    def __str__(self) -> str:
        return f"{self.bytesize}{self.parity}{self.stopbits}"


ND_DEFAULT_FRAME: Final = CharFrame(7, "E", 2)
"""ND 2xx readouts: 7 data bits, even parity, 2 stop bits."""
ND1100_FRAME: Final = CharFrame(8, "N", 2)


def char_time_s(baud: int, frame: CharFrame) -> float:
    """Seconds one character occupies the line."""
    return frame.bits_per_char / baud


def link_time_s(baud: int, frame: CharFrame, n_chars: int) -> float:
    """Seconds ``n_chars`` characters occupy the line, back to back."""
    return n_chars * frame.bits_per_char / baud


def exchange_time_s(baud: int, frame: CharFrame) -> float:
    """One STX request plus its 17-character reply: the link budget per sample.

    198 bit times at 7E2: 5.16 ms at 38400 baud, 20.6 ms at 9600, 1.72 ms at 115200.
    """
    return link_time_s(baud, frame, REQUEST_CHARS + REPLY_CHARS)


@dataclass(frozen=True, slots=True)
class NdReply:
    """A decoded value reply.

    ``value`` is signed, in the readout's display unit (mm, or inch when
    ``unit`` is ``'"'``); NaN when ``unit`` is ``'?'`` (fault: the value field
    is not a position).
    """

    value: float
    unit: str
    sorting: str
    series: str

    @property
    def is_fault(self) -> bool:
        return self.unit == UNIT_FAULT


def decode_reply(line: bytes) -> NdReply | str:
    """Decode one 17-byte value reply; return the reply, or the reason it is not one.

    Never raises: the hot-path form of :func:`parse_reply`. The reason names the
    offending byte and its index.
    """
    n = len(line)
    if n != REPLY_CHARS:
        return f"length {n}, expected {REPLY_CHARS}"
    if line[15] != CR or line[16] != LF:
        return f"missing CR LF at the end (got {bytes(line[15:])!r})"
    sign = line[0]
    if sign == _MINUS:
        negative = True
    elif sign == _PLUS:
        negative = False
    else:
        return f"bad sign byte 0x{sign:02x} at index 0"
    if line[11] != _BLANK:
        return f"expected a blank at index 11, got byte 0x{line[11]:02x}"
    unit = line[12]
    if unit not in _UNIT_BYTES:
        return f"bad unit byte 0x{unit:02x} at index 12"
    sorting = line[13]
    if sorting not in _SORTING_BYTES:
        return f"bad sorting status byte 0x{sorting:02x} at index 13"
    series = line[14]
    if series not in _SERIES_BYTES:
        return f"bad series flag byte 0x{series:02x} at index 14"
    if unit == 0x3F:
        return NdReply(math.nan, UNIT_FAULT, chr(sorting), chr(series))
    field = bytes(line[1:11])
    digits = field.lstrip(b" ")
    if digits.count(b".") != 1 or not digits.replace(b".", b"").isdigit():
        return f"bad value field {field!r}"
    value = float(digits)
    return NdReply(-value if negative else value, chr(unit), chr(sorting), chr(series))


def parse_reply(line: bytes) -> NdReply:
    """Decode one value reply strictly; raise ProtocolError with the reason otherwise."""
    result = decode_reply(line)
    if isinstance(result, str):
        raise ProtocolError(f"ND value reply {bytes(line)!r}: {result}")
    return result


def format_value_field(value: float, decimals: int) -> tuple[str, str]:
    """``(sign, 10-character field)`` for ``value`` shown with ``decimals`` decimals.

    A value that rounds to zero is sent as ``+``. Raises ProtocolError when the
    value does not fit in 10 characters (the readout would show an overflow).
    """
    if not 1 <= decimals <= 8:
        raise ProtocolError(f"decimals must be 1..8, not {decimals}")
    if not math.isfinite(value):
        raise ProtocolError(f"value {value!r} cannot be displayed")
    text = f"{abs(value):.{decimals}f}"
    if len(text) > VALUE_FIELD_CHARS:
        raise ProtocolError(f"value {value!r} does not fit in {VALUE_FIELD_CHARS} characters")
    sign = "-" if value < 0 and text.strip("0.") else "+"
    return sign, text.rjust(VALUE_FIELD_CHARS)


def format_reply(value: float, decimals: int, *, unit: str = UNIT_MM, sorting: str = " ",
                 series: str = " ") -> bytes:
    """The 17-byte value reply for ``value`` (display unit) with ``decimals`` decimals.

    For ``unit='?'`` (fault) ``value`` may be NaN; the field then shows zero.
    """
    if unit not in (UNIT_MM, UNIT_INCH, UNIT_FAULT):
        raise ProtocolError(f"unit {unit!r} is not blank, '\"' or '?'")
    if len(sorting) != 1 or sorting not in SORTING_CHARS:
        raise ProtocolError(f"sorting status {sorting!r} is not one of {SORTING_CHARS!r}")
    if len(series) != 1 or series not in SERIES_CHARS:
        raise ProtocolError(f"series flag {series!r} is not one of {SERIES_CHARS!r}")
    if unit == UNIT_FAULT and not math.isfinite(value):
        value = 0.0
    sign, field = format_value_field(value, decimals)
    return f"{sign}{field} {unit}{sorting}{series}\r\n".encode("ascii")


def format_counts_reply(counts: int) -> bytes:
    """The ``ESC A0200`` reply: STX, sign, 9 digits with leading zeros, CR LF."""
    if abs(counts) > 999_999_999:
        raise ProtocolError(f"count {counts} does not fit in 9 digits")
    sign = "-" if counts < 0 else "+"
    return b"\x02" + f"{sign}{abs(counts):09d}\r\n".encode("ascii")


def decode_counts_reply(line: bytes) -> int | str:
    """Decode an ``ESC A0200`` reply to its signed count, or the reason it is not one."""
    n = len(line)
    if n != COUNTS_REPLY_CHARS:
        return f"length {n}, expected {COUNTS_REPLY_CHARS}"
    if line[0] != STX:
        return f"expected STX at index 0, got byte 0x{line[0]:02x}"
    if line[11] != CR or line[12] != LF:
        return "missing CR LF at the end"
    sign = line[1]
    if sign not in (_PLUS, _MINUS):
        return f"bad sign byte 0x{sign:02x} at index 1"
    digits = bytes(line[2:11])
    if not digits.isdigit():
        return f"bad digits {digits!r}"
    value = int(digits)
    return -value if sign == _MINUS else value


def format_text_reply(lines: tuple[str, ...]) -> bytes:
    """A text reply (identification, error text): STX, then each line ending CR LF."""
    body = b"".join(line.encode("ascii") + b"\r\n" for line in lines)
    return b"\x02" + body
