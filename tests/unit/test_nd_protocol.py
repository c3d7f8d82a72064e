"""The ND-readout frame format, against frames written by hand from the manual's field list."""

from __future__ import annotations

import math
import re

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.errors import ProtocolError
from drivers.nd_protocol import (
    ND1100_FRAME,
    ND_DEFAULT_FRAME,
    REPLY_CHARS,
    CharFrame,
    NdReply,
    char_time_s,
    decode_counts_reply,
    decode_reply,
    exchange_time_s,
    format_counts_reply,
    format_reply,
    format_text_reply,
    parse_reply,
)

# Written by hand from the field list: sign, 10-char value, blank, unit, status, series, CR LF.
MINUS_5_23_EQ_A = b"-      5.23  =A\r\n"
PLUS_12_345 = b"+    12.345    \r\n"
INCH_FRAME = b'+    1.5000 "<S\r\n'
FAULT_FRAME = b"+     0.000 ?? \r\n"

# An independent reading of the manual's frame, for the property tests.
_VALID = re.compile(rb'[+-] *(?=[0-9.]*[0-9])[0-9]*\.[0-9]* ["? ][ <=>?][ SAGD]\r\n\Z', re.S)


def _independent_value(line: bytes) -> float | None:
    """The value of a valid non-fault frame per the regex, else None."""
    if len(line) != 17 or not _VALID.match(line) or line[12:13] == b"?":
        return None
    value = float(line[1:11].strip())
    return -value if line[:1] == b"-" else value


class TestFrameBytes:
    def test_hand_written_frames_are_seventeen_bytes(self) -> None:
        for frame in (MINUS_5_23_EQ_A, PLUS_12_345, INCH_FRAME, FAULT_FRAME):
            assert len(frame) == REPLY_CHARS == 17

    def test_format_minus_5_23_mm_with_status_and_series_is_byte_exact(self) -> None:
        assert format_reply(-5.23, 2, sorting="=", series="A") == MINUS_5_23_EQ_A

    def test_format_pads_value_with_leading_blanks_and_blank_flags(self) -> None:
        assert format_reply(12.345, 3) == PLUS_12_345

    def test_format_inch_frame_carries_the_quote_unit(self) -> None:
        assert format_reply(1.5, 4, unit='"', sorting="<", series="S") == INCH_FRAME

    def test_format_zero_after_rounding_is_sent_as_plus(self) -> None:
        assert format_reply(-0.0004, 3) == b"+     0.000    \r\n"

    def test_format_fault_frame_with_nan_value_shows_zero(self) -> None:
        assert format_reply(math.nan, 3, unit="?", sorting="?") == FAULT_FRAME

    def test_format_rejects_value_that_does_not_fit_ten_characters(self) -> None:
        assert len(format_reply(999999.999, 3)) == 17
        with pytest.raises(ProtocolError, match="does not fit"):
            format_reply(1000000.0, 3)

    def test_format_rejects_flags_the_manual_does_not_list(self) -> None:
        with pytest.raises(ProtocolError, match="unit"):
            format_reply(1.0, 3, unit="m")
        with pytest.raises(ProtocolError, match="sorting"):
            format_reply(1.0, 3, sorting="!")
        with pytest.raises(ProtocolError, match="series"):
            format_reply(1.0, 3, series="X")


class TestParse:
    def test_parse_minus_5_23_reads_every_field(self) -> None:
        assert parse_reply(MINUS_5_23_EQ_A) == NdReply(-5.23, " ", "=", "A")

    def test_parse_inch_frame_keeps_unit(self) -> None:
        reply = parse_reply(INCH_FRAME)
        assert (reply.value, reply.unit, reply.sorting, reply.series) == (1.5, '"', "<", "S")

    def test_fault_unit_is_not_a_position(self) -> None:
        reply = parse_reply(FAULT_FRAME)
        assert reply.is_fault and math.isnan(reply.value)

    def test_fault_unit_value_field_is_not_interpreted(self) -> None:
        reply = decode_reply(b"+ --------- ?  \r\n")
        assert isinstance(reply, NdReply) and reply.is_fault

    def test_value_without_leading_zero_is_accepted(self) -> None:
        assert parse_reply(b"+      .500    \r\n").value == 0.5

    @pytest.mark.parametrize(("line", "reason"), [
        (MINUS_5_23_EQ_A[:-1], "length 16"),
        (b" " + MINUS_5_23_EQ_A, "length 18"),
        (b"-      5.23  =A\n\n", "missing CR LF"),
        (b"-      5.23  =A\r\r", "missing CR LF"),
        (b"*      5.23  =A\r\n", "sign byte 0x2a at index 0"),
        (b"-    5.2.3   =A\r\n", "value field"),
        (b"-      5230  =A\r\n", "value field"),
        (b"-    5 .23   =A\r\n", "value field"),
        (b"-     5.23   =A\r\n", "value field"),
        (b"-         .  =A\r\n", "value field"),
        (b"-    -5.23   =A\r\n", "value field"),
        (b"-      5.23x =A\r\n", "blank at index 11"),
        (b"-      5.23 m=A\r\n", "unit byte 0x6d at index 12"),
        (b"-      5.23  !A\r\n", "sorting status byte 0x21"),
        (b"-      5.23  =X\r\n", "series flag byte 0x58"),
        (b"-      5.\x003  =A\r\n", "value field"),
    ])
    def test_malformed_frame_is_rejected_with_reason(self, line: bytes, reason: str) -> None:
        result = decode_reply(line)
        assert isinstance(result, str) and reason in result
        with pytest.raises(ProtocolError, match=re.escape(reason)):
            parse_reply(line)

    def test_parity_bit_read_as_data_is_rejected(self) -> None:
        # 7E2 read as 8 data bits: even parity puts bit 7 on characters with odd popcount.
        def with_parity(b: int) -> int:
            return b | 0x80 if bin(b).count("1") % 2 else b
        garbled = bytes(with_parity(b) for b in PLUS_12_345)
        assert garbled != PLUS_12_345
        assert isinstance(decode_reply(garbled), str)

    @given(st.integers(-999_999_999, 999_999_999), st.integers(1, 8))
    def test_format_then_parse_returns_the_displayed_value(self, n: int, decimals: int) -> None:
        value = n / 10**decimals
        text = f"{abs(value):.{decimals}f}"
        if len(text) > 10:
            return
        frame = format_reply(value, decimals)
        assert len(frame) == 17 and frame.endswith(b"\r\n")
        assert parse_reply(frame).value == pytest.approx(float(text) * (1 if n >= 0 else -1),
                                                         rel=0, abs=0)

    @given(st.binary(max_size=40))
    def test_decode_never_raises_and_accepts_only_manual_frames(self, line: bytes) -> None:
        result = decode_reply(line)
        if isinstance(result, NdReply) and not result.is_fault:
            assert _independent_value(line) == result.value

    @given(st.binary(min_size=17, max_size=17).map(lambda b: b[:15] + b"\r\n"))
    def test_decode_of_crlf_terminated_noise_agrees_with_independent_reading(
            self, line: bytes) -> None:
        result = decode_reply(line)
        expected = _independent_value(line)
        if expected is None:
            assert isinstance(result, str) or result.is_fault
        else:
            assert isinstance(result, NdReply) and result.value == expected


class TestCountsAndText:
    def test_counts_reply_is_stx_sign_nine_digits_crlf(self) -> None:
        assert format_counts_reply(123456789) == b"\x02+123456789\r\n"
        assert format_counts_reply(-42) == b"\x02-000000042\r\n"

    def test_counts_reply_round_trips(self) -> None:
        assert decode_counts_reply(b"\x02-000000042\r\n") == -42
        assert isinstance(decode_counts_reply(b"\x02-00000004x\r\n"), str)
        assert isinstance(decode_counts_reply(b"+000000042\r\n"), str)

    def test_counts_reply_rejects_ten_digit_counts(self) -> None:
        with pytest.raises(ProtocolError):
            format_counts_reply(1_000_000_000)

    def test_text_reply_starts_with_stx_and_ends_lines_with_crlf(self) -> None:
        assert format_text_reply(("ND-281B",)) == b"\x02ND-281B\r\n"


class TestLinkBudget:
    def test_bits_per_character_count_start_data_parity_stop(self) -> None:
        assert ND_DEFAULT_FRAME.bits_per_char == 11
        assert ND1100_FRAME.bits_per_char == 11
        assert CharFrame(8, "N", 1).bits_per_char == 10

    @pytest.mark.parametrize(("baud", "expected_ms"), [
        (38400, 5.15625), (9600, 20.625), (115200, 1.71875)])
    def test_request_and_reply_take_198_bit_times_at_7e2(self, baud: int,
                                                          expected_ms: float) -> None:
        assert exchange_time_s(baud, ND_DEFAULT_FRAME) * 1e3 == pytest.approx(expected_ms)

    def test_char_time_is_bits_over_baud(self) -> None:
        assert char_time_s(38400, ND_DEFAULT_FRAME) == pytest.approx(11 / 38400)

    def test_frame_parses_from_text_and_prints_back(self) -> None:
        assert CharFrame.parse("8n2") == ND1100_FRAME
        assert str(ND_DEFAULT_FRAME) == "7E2"
        with pytest.raises(ValueError, match="7E2"):
            CharFrame.parse("7-E-2")
        with pytest.raises(ValueError, match="bytesize"):
            CharFrame(9, "N", 1)
