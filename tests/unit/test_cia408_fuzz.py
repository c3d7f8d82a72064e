"""Arbitrary CAN frames against both sides: nothing raises, no invalid frame moves the spool."""

from __future__ import annotations

import can
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.base import ValveState
from drivers.emulators.cia408_valve import Cia408ValveEmulator
from tests.unit.test_cia408_support import NODE, Buses, Peer, Rig, buses, rig

__all__ = ["buses", "rig"]

NODE_IDS = [0x000, 0x080, 0x0A0, 0x1A0, 0x220, 0x5A0, 0x620, 0x701, 0x720]


@st.composite
def frames(draw: st.DrawFn) -> can.Message:
    extended = draw(st.booleans())
    if extended:
        can_id = draw(st.integers(0, 0x1FFFFFFF))
    else:
        can_id = draw(st.sampled_from(NODE_IDS) | st.integers(0, 0x7FF))
    data = draw(st.binary(max_size=8))
    remote = draw(st.booleans())
    error = draw(st.booleans())
    return can.Message(arbitration_id=can_id, data=b"" if remote else data, dlc=len(data),
                       is_extended_id=extended, is_remote_frame=remote, is_error_frame=error)


@st.composite
def invalid_frames(draw: st.DrawFn) -> can.Message:
    """Frames the valve must not act on: wrong lengths, RTR, error, 29-bit, other nodes."""
    kind = draw(st.sampled_from(["rpdo_length", "sdo_length", "nmt_length", "remote",
                                 "error", "extended", "other_node", "sync_length"]))
    if kind == "rpdo_length":
        data = draw(st.binary(max_size=8).filter(lambda d: len(d) != 4))
        return can.Message(arbitration_id=0x220, data=data, is_extended_id=False)
    if kind == "sdo_length":
        data = draw(st.binary(max_size=7))
        return can.Message(arbitration_id=0x620, data=data, is_extended_id=False)
    if kind == "nmt_length":
        data = draw(st.binary(max_size=8).filter(lambda d: len(d) != 2))
        return can.Message(arbitration_id=0x000, data=data, is_extended_id=False)
    if kind == "sync_length":
        data = draw(st.binary(min_size=2, max_size=8))
        return can.Message(arbitration_id=0x080, data=data, is_extended_id=False)
    if kind == "remote":
        can_id = draw(st.sampled_from(NODE_IDS))
        return can.Message(arbitration_id=can_id, is_remote_frame=True, dlc=draw(
            st.integers(0, 8)), is_extended_id=False)
    if kind == "error":
        return can.Message(arbitration_id=draw(st.integers(0, 0x1FF)),
                           data=draw(st.binary(max_size=8)), is_error_frame=True)
    if kind == "extended":
        can_id = draw(st.sampled_from(NODE_IDS) | st.integers(0, 0x1FFFFFFF))
        return can.Message(arbitration_id=can_id, data=draw(st.binary(max_size=8)),
                           is_extended_id=True)
    other = draw(st.integers(1, 127).filter(lambda n: n != NODE))
    base = draw(st.sampled_from([0x200, 0x600]))
    if base == 0x600:
        data = draw(st.binary(min_size=8, max_size=8))
    else:
        data = draw(st.binary(min_size=4, max_size=4))
    return can.Message(arbitration_id=base + other, data=data, is_extended_id=False)


def active_emulator(buses: Buses) -> tuple[Cia408ValveEmulator, Peer]:
    emulator = Cia408ValveEmulator(buses.new(), NODE)
    peer = Peer(buses.new())
    emulator.service(0.0)
    peer.send(0x000, [0x01, NODE])
    peer.send(0x220, [0x07, 0x00, 0x00, 0x20])
    emulator.service(0.0)
    assert (emulator.state, emulator.spool_setpoint) == (ValveState.ACTIVE, 0.5)
    return emulator, peer


@settings(max_examples=100, derandomize=True, deadline=None)
@given(st.lists(frames(), max_size=30))
def test_emulator_survives_arbitrary_frames(batch: list[can.Message]) -> None:
    made = Buses()
    try:
        emulator, peer = active_emulator(made)
        for msg in batch:
            peer.bus.send(msg)
        emulator.service(0.0)
        emulator.service(0.001)
    finally:
        made.close()


@settings(max_examples=100, derandomize=True, deadline=None)
@given(st.lists(invalid_frames(), min_size=1, max_size=30))
def test_invalid_frames_never_move_the_emulated_spool(batch: list[can.Message]) -> None:
    made = Buses()
    try:
        emulator, peer = active_emulator(made)
        for msg in batch:
            peer.bus.send(msg)
        emulator.service(0.0)
        assert emulator.state is ValveState.ACTIVE
        assert (emulator.spool_setpoint, emulator.setpoint_raw) == (0.5, 8192)
    finally:
        made.close()


@settings(max_examples=100, derandomize=True, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(frames(), max_size=30))
def test_driver_poll_survives_arbitrary_frames_and_sends_no_setpoint(
        rig: Rig, batch: list[can.Message]) -> None:
    sender = rig.peer
    for msg in batch:
        sender.bus.send(msg)
    rig.now_s += 0.01
    status = rig.valve.poll(rig.now_s)
    assert isinstance(status.state, ValveState)
    sent = {can_id for can_id, _ in sender.drain()}
    assert sent <= {0x701}, "poll() sends nothing but the master heartbeat"
