"""The shared CiA 408 protocol description against numbers written from CiA 301 / CiA 408."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers import cia408_protocol as p
from drivers.base import ValveState
from drivers.errors import ProtocolError


def test_cob_ids_for_node_32_follow_the_predefined_connection_set() -> None:
    ids = p.CobIds.for_node(32, master_node_id=1)
    assert (ids.nmt, ids.sync, ids.emcy) == (0x000, 0x080, 0x0A0)
    assert (ids.tpdo, ids.rpdo) == (0x1A0, 0x220)
    assert (ids.sdo_tx, ids.sdo_rx) == (0x5A0, 0x620)
    assert (ids.heartbeat, ids.master_heartbeat) == (0x720, 0x701)


@pytest.mark.parametrize(("number", "tpdo", "rpdo"),
                         [(1, 0x1A0, 0x220), (2, 0x2A0, 0x320), (3, 0x3A0, 0x420),
                          (4, 0x4A0, 0x520)])
def test_pdo_numbers_one_to_four_have_their_cia301_cob_ids(number: int, tpdo: int,
                                                           rpdo: int) -> None:
    ids = p.CobIds.for_node(32, rpdo_number=number, tpdo_number=number)
    assert (ids.tpdo, ids.rpdo) == (tpdo, rpdo)


def test_cob_id_overrides_replace_single_services() -> None:
    ids = p.CobIds.for_node(32, rpdo_number=7, rpdo=0x321, sync=0x081)
    assert (ids.rpdo, ids.sync, ids.tpdo) == (0x321, 0x081, 0x1A0)


def test_nmt_and_heartbeat_payloads_are_byte_exact() -> None:
    assert p.nmt_payload(p.NMT_START, 32) == bytes([0x01, 0x20])
    assert p.nmt_payload(p.NMT_STOP, 32) == bytes([0x02, 0x20])
    assert p.nmt_payload(p.NMT_PRE_OPERATIONAL, 32) == bytes([0x80, 0x20])
    assert p.heartbeat_payload(p.NMT_STATE_OPERATIONAL) == bytes([0x05])
    assert p.heartbeat_payload(p.NMT_STATE_PRE_OPERATIONAL) == bytes([0x7F])


def test_control_words_enable_disabled_hold_active() -> None:
    assert (p.CONTROL_WORD_DISABLED, p.CONTROL_WORD_HOLD, p.CONTROL_WORD_ACTIVE) == (
        0b0001, 0b0011, 0b0111)
    assert p.control_word_target(0b0111) is ValveState.ACTIVE
    assert p.control_word_target(0b1011) is ValveState.HOLD
    assert p.control_word_target(0b0101) is None


@pytest.mark.parametrize(("bits", "state"), [
    (0b0000, ValveState.NOT_READY), (0b1000, ValveState.INIT), (0b1001, ValveState.DISABLED),
    (0b1011, ValveState.HOLD), (0b1111, ValveState.ACTIVE),
    (0b0001, ValveState.FAULT_DISABLED), (0b0011, ValveState.FAULT_HOLD),
    (0b0111, ValveState.FAULT_REACTION)])
def test_status_word_bits_rmhd_decode_to_every_cia408_state(bits: int,
                                                            state: ValveState) -> None:
    assert p.state_from_status_word(bits) is state
    extra = p.STATUS_RAMP_RUNNING | p.STATUS_LIMIT_TOUCHED | p.STATUS_CONTROL_DEVIATION
    assert p.state_from_status_word(bits | extra) is state
    assert p.status_word_for(state) == bits


@pytest.mark.parametrize("bits", [0b0010, 0b0100, 0b0101, 0b0110, 0b1010, 0b1100, 0b1101,
                                  0b1110])
def test_status_word_without_a_state_decodes_to_unknown(bits: int) -> None:
    assert p.state_from_status_word(bits) is ValveState.UNKNOWN


@pytest.mark.parametrize(("fraction", "raw"), [
    (1.0, 16384), (-1.0, -16384), (0.5, 8192), (0.0, 0), (1.5, 16384), (-7.0, -16384),
    (math.inf, 16384), (-math.inf, -16384),
    (0.5 / 16384, 1), (-0.5 / 16384, -1), (1.49 / 16384, 1), (1.51 / 16384, 2),
    (-1.51 / 16384, -2), (0.49 / 16384, 0)])
def test_int16_scaling_rounds_half_away_from_zero_and_clamps(fraction: float,
                                                            raw: int) -> None:
    assert p.fraction_to_raw(fraction) == raw


def test_int16_scaling_rejects_nan() -> None:
    with pytest.raises(ValueError, match="NaN"):
        p.fraction_to_raw(math.nan)


@given(st.floats(min_value=-4.0, max_value=4.0))
def test_int16_scaling_round_trip_is_within_half_a_count(fraction: float) -> None:
    raw = p.fraction_to_raw(fraction)
    assert -16384 <= raw <= 16384
    assert abs(p.raw_to_fraction(raw) - max(-1.0, min(1.0, fraction))) <= 0.5 / 16384 + 1e-15
    assert p.fraction_to_raw(-fraction) == -raw


def test_emcy_decodes_code_register_and_vendor_bytes() -> None:
    emcy = p.decode_emcy(bytes([0x50, 0x82, 0x11, 0x01, 0x02, 0x03, 0x04, 0x05]))
    assert (emcy.code, emcy.register, emcy.vendor) == (0x8250, 0x11, bytes([1, 2, 3, 4, 5]))
    assert "RPDO timeout" in str(emcy) and "0x8250" in str(emcy)
    assert not emcy.is_error_reset
    assert p.decode_emcy(bytes(8)).is_error_reset


def test_emcy_encodes_to_the_same_bytes() -> None:
    assert p.encode_emcy(p.Emcy(0x5000, 0x01)) == bytes([0x00, 0x50, 0x01, 0, 0, 0, 0, 0])


@pytest.mark.parametrize("length", [0, 1, 7, 9])
def test_emcy_of_wrong_length_is_a_protocol_error(length: int) -> None:
    with pytest.raises(ProtocolError, match=f"{length} bytes"):
        p.decode_emcy(bytes(length))


def test_error_register_marks_communication_errors() -> None:
    assert p.error_register_for(p.EMCY_RPDO_TIMEOUT) == 0x11
    assert p.error_register_for(p.EMCY_HEARTBEAT) == 0x11
    assert p.error_register_for(p.EMCY_DEVICE_HARDWARE) == 0x01
    assert p.error_register_for(0x4210) == 0x09
    assert p.error_register_for(p.EMCY_ERROR_RESET) == 0


def test_pdo_mapping_entries_are_index_sub_bits() -> None:
    entry = p.PdoEntry(p.ObjectRef(0x6300, 1), 16)
    assert entry.encode() == 0x63000110
    assert p.PdoEntry.decode(0x60400010) == p.PdoEntry(p.ObjectRef(0x6040, 0), 16)


def test_pdo_layout_packs_control_word_then_setpoint_little_endian() -> None:
    layout = p.PdoLayout(p.default_rpdo_mapping(), ("H", "h"))
    assert layout.size == 4
    assert layout.packer.pack(0x0007, -8192) == bytes([0x07, 0x00, 0x00, 0xE0])
    assert layout.position(p.ObjectRef(0x6300, 1)) == 1
    with pytest.raises(ValueError, match="bits"):
        p.PdoLayout(p.default_rpdo_mapping(), ("H", "i"))


def test_object_refs_parse_eds_and_dotted_spellings() -> None:
    assert p.ObjectRef.parse("0x6300.01") == p.ObjectRef(0x6300, 1)
    assert p.ObjectRef.parse("6300sub1") == p.ObjectRef(0x6300, 1)
    assert p.ObjectRef.parse("0x6040") == p.ObjectRef(0x6040, 0)
    assert str(p.ObjectRef(0x6300, 1)) == "0x6300.01"
    with pytest.raises(ValueError, match=r"like '0x6300\.01'"):
        p.ObjectRef.parse("spool")


def test_error_frames_fault_only_on_bus_off_or_error_passive() -> None:
    assert p.describe_error_frame(p.CAN_ERR_BUSOFF, b"") == ("CAN bus off", True)
    assert p.describe_error_frame(p.CAN_ERR_CRTL, bytes([0, p.CAN_ERR_CRTL_TX_PASSIVE]))[1]
    text, fatal = p.describe_error_frame(p.CAN_ERR_PROT | p.CAN_ERR_ACK, bytes(8))
    assert not fatal and "no ACK" in text and "protocol violation" in text
