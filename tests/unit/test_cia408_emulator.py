"""The CiA 408 valve emulator in lock-step, driven by hand-written frames from CiA 301 / 408.

Every frame a test sends is spelled out in bytes; every time is an explicit ``now_s``.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from dataclasses import dataclass

import pytest

from drivers import cia408_protocol as p
from drivers.base import ValveState
from drivers.emulators.cia408_valve import Cia408ValveEmulator
from drivers.errors import DriverError
from tests.unit.test_cia408_support import (
    NODE,
    Buses,
    Peer,
    buses,
    sdo_download_frame,
    sdo_upload_frame,
    state_of,
)

__all__ = ["buses"]

NMT, SYNC, RPDO, TPDO, EMCY = 0x000, 0x080, 0x220, 0x1A0, 0x0A0
SDO_RX, SDO_TX, HEARTBEAT, MASTER = 0x620, 0x5A0, 0x720, 0x701


@dataclass
class Bench:
    emulator: Cia408ValveEmulator
    peer: Peer

    def step(self, now_s: float, *frames: tuple[int, bytes | list[int]]) -> list[tuple[int, bytes]]:
        """Send ``frames``, let the emulator service at ``now_s``, return what it sent."""
        for can_id, data in frames:
            self.peer.send(can_id, data)
        self.emulator.service(now_s)
        return self.peer.drain()

    def sdo_write(self, now_s: float, index: int, subindex: int, value: int,
                  size: int) -> bytes:
        (reply,) = self.step(now_s, (SDO_RX, sdo_download_frame(index, subindex, value, size)))
        assert reply[0] == SDO_TX
        return reply[1]

    def to_active(self, now_s: float, setpoint_raw: int = 0) -> None:
        """NMT start, then DISABLED -> HOLD -> ACTIVE by setpoint PDO (RPDO1)."""
        sp = setpoint_raw.to_bytes(2, "little", signed=True)
        self.step(now_s, (NMT, [0x01, NODE]), (RPDO, bytes([0x01, 0x00]) + sp),
                  (RPDO, bytes([0x03, 0x00]) + sp), (RPDO, bytes([0x07, 0x00]) + sp))
        assert state_of(self.emulator) is ValveState.ACTIVE


def make_bench(buses: Buses, **kwargs: object) -> Bench:
    emulator = Cia408ValveEmulator(buses.new(), NODE, **kwargs)  # type: ignore[arg-type]
    peer = Peer(buses.new())
    return Bench(emulator, peer)


@pytest.fixture
def bench(buses: Buses) -> Iterator[Bench]:
    made = make_bench(buses)
    assert made.step(0.0) == [(HEARTBEAT, bytes([0x00]))]
    yield made


def test_first_service_sends_boot_up_and_enters_pre_operational_init(buses: Buses) -> None:
    made = make_bench(buses)
    assert state_of(made.emulator) is ValveState.NOT_READY
    assert made.step(0.0) == [(HEARTBEAT, bytes([0x00]))]
    assert made.emulator.nmt_state == p.NMT_STATE_PRE_OPERATIONAL
    assert state_of(made.emulator) is ValveState.INIT


def test_boot_up_waits_for_the_boot_delay(buses: Buses) -> None:
    made = make_bench(buses, boot_delay_s=0.05)
    assert made.step(0.0) == []
    assert made.step(0.04, (SDO_RX, sdo_upload_frame(0x1000, 0))) == []
    assert made.step(0.05) == [(HEARTBEAT, bytes([0x00]))]


def test_sdo_upload_of_device_type_is_an_expedited_four_byte_reply(bench: Bench) -> None:
    reply = bench.step(0.01, (SDO_RX, [0x40, 0x00, 0x10, 0x00, 0, 0, 0, 0]))
    assert reply == [(SDO_TX, bytes([0x43, 0x00, 0x10, 0x00, 0x98, 0x01, 0x00, 0x00]))]


def test_sdo_download_of_device_mode_is_confirmed(bench: Bench) -> None:
    reply = bench.step(0.01, (SDO_RX, [0x2F, 0x42, 0x60, 0x00, 0x01, 0, 0, 0]))
    assert reply == [(SDO_TX, bytes([0x60, 0x42, 0x60, 0x00, 0, 0, 0, 0]))]


def test_sdo_download_of_an_invalid_device_mode_is_aborted_value_range(bench: Bench) -> None:
    reply = bench.sdo_write(0.01, 0x6042, 0, 5, 1)
    assert reply == bytes([0x80, 0x42, 0x60, 0x00, 0x30, 0x00, 0x09, 0x06])


def test_device_mode_cannot_change_while_active(bench: Bench) -> None:
    bench.to_active(0.01)
    reply = bench.sdo_write(0.02, 0x6042, 0, 2, 1)
    assert reply == bytes([0x80, 0x42, 0x60, 0x00, 0x22, 0x00, 0x00, 0x08])


def test_heartbeat_producer_runs_at_its_period_with_the_nmt_state(bench: Bench) -> None:
    bench.sdo_write(0.0, 0x1017, 0, 100, 2)
    heard = {round(t, 2): bench.step(t) for t in (0.05, 0.1, 0.15, 0.2)}
    assert heard == {0.05: [], 0.1: [(HEARTBEAT, b"\x7f")], 0.15: [],
                     0.2: [(HEARTBEAT, b"\x7f")]}
    bench.step(0.21, (NMT, [0x01, NODE]))
    assert bench.step(0.3) == [(HEARTBEAT, b"\x05")]


def test_nmt_commands_to_other_nodes_are_ignored_and_broadcasts_obeyed(bench: Bench) -> None:
    bench.step(0.01, (NMT, [0x01, NODE + 1]))
    assert bench.emulator.nmt_state == p.NMT_STATE_PRE_OPERATIONAL
    bench.step(0.02, (NMT, [0x01, 0x00]))
    assert bench.emulator.nmt_state == p.NMT_STATE_OPERATIONAL


def test_a_stopped_node_does_not_answer_sdo(bench: Bench) -> None:
    bench.step(0.01, (NMT, [0x02, NODE]))
    assert bench.emulator.nmt_state == p.NMT_STATE_STOPPED
    assert bench.step(0.02, (SDO_RX, sdo_upload_frame(0x1000, 0))) == []


def test_control_words_walk_the_state_machine_and_tpdo_reports_each_state(
        bench: Bench) -> None:
    bench.step(0.01, (NMT, [0x01, NODE]))
    reported = []
    for word in (0x0001, 0x0003, 0x0007, 0x0003, 0x0001, 0x0000):
        frames = bench.step(0.02, (RPDO, [word, 0x00, 0x00, 0x00]), (SYNC, []))
        assert frames[0][0] == TPDO
        reported.append(frames[0][1][:2])
    assert reported == [b"\x09\x00", b"\x0b\x00", b"\x0f\x00", b"\x0b\x00", b"\x09\x00",
                        b"\x08\x00"]


def test_invalid_control_word_leaves_the_state(bench: Bench) -> None:
    bench.to_active(0.01)
    bench.step(0.02, (RPDO, [0x05, 0x00, 0x00, 0x20]))
    assert state_of(bench.emulator) is ValveState.ACTIVE
    assert bench.emulator.stats.invalid_control_words == 1


def test_setpoint_reaches_the_spool_only_in_active(bench: Bench) -> None:
    bench.step(0.01, (NMT, [0x01, NODE]))
    bench.step(0.02, (RPDO, [0x03, 0x00, 0x00, 0x20]))
    assert state_of(bench.emulator) is ValveState.HOLD
    assert bench.emulator.spool_setpoint == 0.0
    bench.step(0.03, (RPDO, [0x07, 0x00, 0x00, 0x20]))
    assert bench.emulator.spool_setpoint == 0.5
    bench.step(0.04, (RPDO, [0x07, 0x00, 0x00, 0xE0]))
    assert bench.emulator.spool_setpoint == -0.5
    bench.step(0.05, (RPDO, [0x01, 0x00, 0x00, 0xE0]))
    assert bench.emulator.spool_setpoint == 0.0


def test_hold_follows_the_hold_setpoint(bench: Bench) -> None:
    bench.sdo_write(0.01, 0x6314, 1, 1638, 2)
    bench.step(0.02, (NMT, [0x01, NODE]), (RPDO, [0x03, 0x00, 0x00, 0x20]))
    assert bench.emulator.spool_setpoint == pytest.approx(0.1, abs=1e-4)


def test_local_device_mode_ignores_the_bus_setpoint(bench: Bench) -> None:
    bench.sdo_write(0.01, 0x6042, 0, 2, 1)
    bench.to_active(0.02, setpoint_raw=8192)
    assert bench.emulator.spool_setpoint == 0.0


def test_setpoint_limits_clamp_and_set_limit_touched(bench: Bench) -> None:
    bench.sdo_write(0.01, 0x6320, 1, 4096, 2)
    bench.to_active(0.02, setpoint_raw=8192)
    assert bench.emulator.spool_setpoint == 0.25
    (frame,) = bench.step(0.03, (SYNC, []))
    assert frame[1][:2] == bytes([0x0F, 0x04])


def test_rpdo_is_ignored_before_nmt_start(bench: Bench) -> None:
    bench.step(0.01, (RPDO, [0x07, 0x00, 0x00, 0x20]))
    assert state_of(bench.emulator) is ValveState.INIT
    assert bench.emulator.setpoint_raw == 0


@pytest.mark.parametrize(("data", "code"), [([0x07, 0x00, 0x00], 0x8210),
                                           ([0x07, 0x00, 0x00, 0x20, 0x00], 0x8220)])
def test_rpdo_of_wrong_length_is_rejected_with_emcy(bench: Bench, data: list[int],
                                                    code: int) -> None:
    bench.to_active(0.01)
    frames = bench.step(0.02, (RPDO, data))
    assert bench.emulator.setpoint_raw == 0
    assert frames == [(EMCY, code.to_bytes(2, "little") + bytes([0x11, 0, 0, 0, 0, 0]))]


def test_tpdo_carries_the_plant_spool_position(buses: Buses) -> None:
    made = make_bench(buses, spool_actual_source=lambda: -0.25)
    made.step(0.0)
    made.step(0.01, (NMT, [0x01, NODE]))
    assert made.step(0.02, (SYNC, [])) == [(TPDO, bytes([0x08, 0x00, 0x00, 0xF0]))]


def test_missing_setpoint_pdo_faults_the_valve_with_the_spool_centred(bench: Bench) -> None:
    bench.sdo_write(0.0, 0x1400, 5, 100, 2)
    bench.to_active(0.01, setpoint_raw=8192)
    assert bench.emulator.spool_setpoint == 0.5
    assert bench.step(0.11) == []
    frames = bench.step(0.12)
    assert frames == [(EMCY, bytes([0x50, 0x82, 0x11, 0, 0, 0, 0, 0]))]
    assert state_of(bench.emulator) is ValveState.FAULT_REACTION
    assert bench.emulator.spool_setpoint == 0.0
    bench.step(0.13)
    assert state_of(bench.emulator) is ValveState.FAULT_HOLD
    assert bench.emulator.spool_setpoint == 0.0


def test_setpoint_pdos_in_time_keep_the_valve_active(bench: Bench) -> None:
    bench.sdo_write(0.0, 0x1400, 5, 100, 2)
    bench.to_active(0.01)
    for k in range(2, 60):
        bench.step(k * 0.01, (RPDO, [0x07, 0x00, 0x00, 0x10]))
    assert state_of(bench.emulator) is ValveState.ACTIVE
    assert bench.emulator.spool_setpoint == 0.25


def test_lost_master_heartbeat_faults_the_valve(bench: Bench) -> None:
    bench.sdo_write(0.0, 0x1016, 1, (1 << 16) | 300, 4)
    bench.to_active(0.01, setpoint_raw=8192)
    bench.step(2.0)
    assert state_of(bench.emulator) is ValveState.ACTIVE, "monitoring starts at the first heartbeat"
    bench.step(2.1, (MASTER, [0x05]))
    bench.step(2.4, (MASTER, [0x05]))
    assert bench.step(2.7) == []
    frames = bench.step(2.71)
    assert frames == [(EMCY, bytes([0x30, 0x81, 0x11, 0, 0, 0, 0, 0]))]
    assert state_of(bench.emulator) is ValveState.FAULT_REACTION
    assert bench.emulator.spool_setpoint == 0.0
    assert "master heartbeat lost" in bench.emulator.conditions


def test_fault_reset_needs_a_rising_edge_of_bit_3_and_no_cause(bench: Bench) -> None:
    bench.to_active(0.01)
    bench.emulator.raise_fault(0x5000, latched=True, now_s=0.01)
    bench.step(0.02)
    assert state_of(bench.emulator) is ValveState.FAULT_HOLD
    bench.step(0.03, (RPDO, [0x0B, 0x00, 0x00, 0x00]))
    assert state_of(bench.emulator) is ValveState.FAULT_HOLD, "cause still present"
    bench.emulator.clear_fault()
    bench.step(0.04, (RPDO, [0x0B, 0x00, 0x00, 0x00]))
    assert state_of(bench.emulator) is ValveState.FAULT_HOLD, "bit 3 was already set: no edge"
    frames = bench.step(0.05, (RPDO, [0x03, 0x00, 0x00, 0x00]),
                        (RPDO, [0x0B, 0x00, 0x00, 0x00]))
    assert state_of(bench.emulator) is ValveState.HOLD
    assert frames == [(EMCY, bytes(8))]
    bench.step(0.06, (RPDO, [0x07, 0x00, 0x00, 0x20]))
    assert state_of(bench.emulator) is ValveState.ACTIVE


def test_fault_reaction_can_end_in_fault_disabled(buses: Buses) -> None:
    made = make_bench(buses, fault_reaction_state=ValveState.FAULT_DISABLED)
    made.step(0.0)
    made.to_active(0.01, setpoint_raw=8192)
    made.emulator.raise_fault(0x3210)
    frames = made.step(0.02, (SYNC, []))
    assert frames == [(EMCY, bytes([0x10, 0x32, 0x05, 0, 0, 0, 0, 0])),
                      (TPDO, bytes([0x07, 0x00, 0x00, 0x00]))]
    frames = made.step(0.03, (SYNC, []))
    assert frames == [(TPDO, bytes([0x01, 0x00, 0x00, 0x00]))]
    assert made.emulator.spool_setpoint == 0.0
    assert made.emulator.stats.emcy_log[-1] == p.Emcy(0x3210, 0x05)


def test_fault_injection_silences_tpdo_and_heartbeat(bench: Bench) -> None:
    bench.sdo_write(0.0, 0x1017, 0, 10, 2)
    bench.to_active(0.001)
    bench.emulator.go_silent()
    bench.emulator.stop_heartbeats()
    assert bench.step(0.05, (SYNC, [])) == []
    bench.emulator.go_silent(False)
    bench.emulator.resume_heartbeats()
    assert [can_id for can_id, _ in bench.step(0.06, (SYNC, []))] == [TPDO, HEARTBEAT]


def test_refused_sdo_answers_with_the_abort_code(bench: Bench) -> None:
    bench.emulator.refuse_sdo(0x08000020)
    reply = bench.step(0.01, (SDO_RX, sdo_upload_frame(0x1000, 0)))
    assert reply == [(SDO_TX, bytes([0x80, 0x00, 0x10, 0x00, 0x20, 0x00, 0x00, 0x08]))]


def test_error_history_keeps_the_newest_fault_first(bench: Bench) -> None:
    bench.emulator.raise_fault(0x5000, now_s=0.0)
    bench.emulator.raise_fault(0x4210, now_s=0.0)
    bench.peer.drain()
    assert bench.step(0.01, (SDO_RX, sdo_upload_frame(0x1003, 0)))[0][1][4] == 2
    reply = bench.step(0.02, (SDO_RX, sdo_upload_frame(0x1003, 1)))
    assert reply == [(SDO_TX, bytes([0x43, 0x03, 0x10, 0x01, 0x10, 0x42, 0x00, 0x00]))]
    assert bench.sdo_write(0.03, 0x1003, 0, 0, 1)[0] == 0x60
    assert bench.step(0.04, (SDO_RX, sdo_upload_frame(0x1003, 1)))[0][1][0] == 0x80


def test_wrong_device_type_is_reported(bench: Bench) -> None:
    bench.emulator.device_type = 402
    reply = bench.step(0.01, (SDO_RX, sdo_upload_frame(0x1000, 0)))
    assert reply == [(SDO_TX, bytes([0x43, 0x00, 0x10, 0x00, 0x92, 0x01, 0x00, 0x00]))]


def test_mapping_a_valid_pdo_is_refused(bench: Bench) -> None:
    reply = bench.sdo_write(0.01, 0x1600, 0, 1, 1)
    assert reply[0] == 0x80 and reply[4:] == (0x08000022).to_bytes(4, "little")


def test_reset_node_reboots_with_defaults(bench: Bench) -> None:
    bench.sdo_write(0.0, 0x1017, 0, 10, 2)
    bench.to_active(0.01)
    frames = bench.step(0.02, (NMT, [0x81, NODE]))
    assert frames == [(HEARTBEAT, b"\x00")]
    assert state_of(bench.emulator) is ValveState.INIT
    assert bench.step(0.5) == [], "heartbeat producer back to its default 0 (off)"


def test_switching_from_thread_to_lock_step_shifts_the_timers(bench: Bench) -> None:
    bench.sdo_write(0.0, 0x1400, 5, 100, 2)
    bench.to_active(0.05)
    serviced = threading.Event()

    def frozen_clock() -> float:
        serviced.set()
        return 1000.0

    with bench.emulator.threaded(clock=frozen_clock):
        assert serviced.wait(5.0)
    bench.step(0.50)
    assert state_of(bench.emulator) is ValveState.ACTIVE, "the gap between modes does not count"
    bench.step(0.60)
    assert state_of(bench.emulator) is ValveState.ACTIVE
    bench.step(0.61)
    assert state_of(bench.emulator) is ValveState.FAULT_REACTION


def test_service_is_refused_while_the_thread_runs(bench: Bench) -> None:
    with bench.emulator.threaded(), pytest.raises(DriverError, match="thread mode"):
        bench.emulator.service(1.0)
