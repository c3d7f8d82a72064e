"""The CiA 408 valve driver against the emulator and against hand-written frames.

Bring-up runs with the emulator in thread mode (bounded by the driver's own timeouts);
everything after it is lock-step with explicit times (:class:`Rig`).
"""

from __future__ import annotations

import math
import re

import pytest

from drivers import cia408_protocol as p
from drivers.base import ValveState, valve_class
from drivers.cia408 import Cia408Settings, Cia408Valve, settings_from_config
from drivers.emulators.cia408_valve import Cia408ValveEmulator
from drivers.errors import DeviceFaultError, DeviceTimeoutError, DriverConfigError, DriverError
from tests.unit.test_cia408_support import (
    NODE,
    Buses,
    Peer,
    Rig,
    buses,
    make_rig,
    rig,
    state_of,
)

__all__ = ["buses", "rig"]

NMT, SYNC, RPDO, TPDO, EMCY = 0x000, 0x080, 0x220, 0x1A0, 0x0A0
SDO_RX, SDO_TX, HEARTBEAT, MASTER = 0x620, 0x5A0, 0x720, 0x701


# --- bring-up --------------------------------------------------------------------------------

def test_start_brings_the_valve_to_active_with_standard_frames(buses: Buses) -> None:
    made = make_rig(buses)
    frames = made.peer.drain()
    assert state_of(made.emulator) is ValveState.ACTIVE
    assert made.emulator.nmt_state == p.NMT_STATE_OPERATIONAL
    sent = [(can_id, data) for can_id, data in frames if can_id in (SDO_RX, NMT, MASTER)]
    assert sent[0] == (SDO_RX, bytes([0x40, 0x00, 0x10, 0x00, 0, 0, 0, 0]))
    assert (NMT, bytes([0x80, NODE])) in sent
    assert (SDO_RX, bytes([0x2F, 0x42, 0x60, 0x00, 0x01, 0, 0, 0])) in sent
    assert (SDO_RX, bytes([0x2F, 0x43, 0x60, 0x00, 0x02, 0, 0, 0])) in sent
    words = [data for can_id, data in sent if data[:4] == bytes([0x2B, 0x40, 0x60, 0x00])]
    assert [w[4] for w in words] == [0x01, 0x03, 0x07]
    start = sent.index((NMT, bytes([0x01, NODE])))
    assert start < sent.index((SDO_RX, bytes([0x2B, 0x40, 0x60, 0x00, 0x07, 0, 0, 0])))
    assert sent.index((NMT, bytes([0x80, NODE]))) < sent.index(
        (SDO_RX, bytes([0x2F, 0x42, 0x60, 0x00, 0x01, 0, 0, 0])))
    assert sent[-1] == (MASTER, bytes([0x05]))
    assert (SDO_TX, bytes([0x43, 0x00, 0x10, 0x00, 0x98, 0x01, 0x00, 0x00])) in frames


def test_start_configures_rpdo_timeout_heartbeats_and_pdos_in_the_valve(buses: Buses) -> None:
    made = make_rig(buses, rpdo_timeout_s=0.25, valve_heartbeat_period_s=0.05,
                    master_heartbeat_timeout_s=0.4)
    sent = [data for can_id, data in made.peer.drain() if can_id == SDO_RX]
    assert bytes([0x2B, 0x00, 0x14, 0x05, 0xFA, 0x00, 0, 0]) in sent
    assert bytes([0x2B, 0x17, 0x10, 0x00, 0x32, 0x00, 0, 0]) in sent
    assert bytes([0x23, 0x16, 0x10, 0x01, 0x90, 0x01, 0x01, 0x00]) in sent
    assert bytes([0x23, 0x00, 0x16, 0x02, 0x10, 0x01, 0x00, 0x63]) in sent
    assert bytes([0x2F, 0x00, 0x18, 0x02, 0x01, 0, 0, 0]) in sent


def test_start_waits_for_a_valve_that_boots_later(buses: Buses) -> None:
    made = make_rig(buses, emulator_kwargs={"boot_delay_s": 0.2})
    assert state_of(made.emulator) is ValveState.ACTIVE
    ids = made.peer.ids()
    assert ids.index(HEARTBEAT) < ids.index(SDO_TX), "no answer before the boot-up"



def test_start_without_a_valve_times_out_naming_the_node(buses: Buses) -> None:
    valve = Cia408Valve(Cia408Settings(node_id=NODE, boot_timeout_s=0.2, sdo_timeout_s=0.05),
                        bus=buses.new())
    with pytest.raises(DeviceTimeoutError, match="valve node 32: no boot-up, heartbeat or SDO"):
        valve.start(0.0)


def test_start_rejects_a_device_that_is_not_cia408(buses: Buses) -> None:
    emulator = Cia408ValveEmulator(buses.new(), NODE, device_type=0x00020192)
    valve = Cia408Valve(Cia408Settings(node_id=NODE), bus=buses.new())
    with emulator.threaded(), pytest.raises(DriverError, match=r"profile 402\), expected CiA 408"):
        valve.start(0.0)
    assert state_of(emulator) is ValveState.INIT


def test_start_accepts_another_device_type_when_told_to(buses: Buses) -> None:
    made = make_rig(buses, emulator_kwargs={"device_type": 402}, expect_device_type=False)
    assert state_of(made.emulator) is ValveState.ACTIVE
    assert made.valve.stats()["device_type"] == 402


def test_start_reports_a_refused_sdo_write_with_object_and_abort(buses: Buses) -> None:
    emulator = Cia408ValveEmulator(buses.new(), NODE)
    emulator.refuse_sdo(0x08000021, {p.ObjectRef(0x6042)})
    valve = Cia408Valve(Cia408Settings(node_id=NODE), bus=buses.new())
    with emulator.threaded(), pytest.raises(
            DeviceFaultError, match=r"refused the SDO write 0x6042.00 \(device mode.*0x08000021"):
        valve.start(0.0)


def test_start_resets_a_valve_that_is_in_a_fault(buses: Buses) -> None:
    emulator = Cia408ValveEmulator(buses.new(), NODE)
    emulator.service(0.0)
    emulator.raise_fault(0x5000, now_s=0.0)
    emulator.service(0.01)
    assert state_of(emulator) is ValveState.FAULT_HOLD
    valve = Cia408Valve(Cia408Settings(node_id=NODE), bus=buses.new())
    with emulator.threaded():
        valve.start(0.0)
    assert state_of(emulator) is ValveState.ACTIVE


def test_start_fails_when_the_fault_reset_does_not_clear(buses: Buses) -> None:
    emulator = Cia408ValveEmulator(buses.new(), NODE)
    emulator.service(0.0)
    emulator.raise_fault(0x5000, latched=True, now_s=0.0)
    emulator.service(0.01)
    valve = Cia408Valve(Cia408Settings(node_id=NODE, state_timeout_s=0.1), bus=buses.new())
    with emulator.threaded(), pytest.raises(
            DeviceFaultError, match=r"stays in FAULT_HOLD after a fault reset \(status word "
                                    r"0x0003\); last error 0x5000 \(device hardware\), "
                                    r"error register 0x01"):
        valve.start(0.0)


def test_start_again_after_a_fault_returns_to_active(rig: Rig) -> None:
    rig.run(5, 0.2)
    rig.emulator.raise_fault(0x5000)
    status = rig.run(5, 0.2)
    assert status.state is ValveState.FAULT_HOLD
    with rig.emulator.threaded():
        rig.valve.start(rig.now_s)
    status = rig.run(3, 0.2)
    assert (status.state, status.fault) == (ValveState.ACTIVE, None)


# --- per cycle ---------------------------------------------------------------------------

def test_command_sends_one_setpoint_pdo_then_sync(rig: Rig) -> None:
    rig.valve.command(0.5, 0.0)
    assert rig.peer.drain() == [(RPDO, bytes([0x07, 0x00, 0x00, 0x20])), (SYNC, b"")]


@pytest.mark.parametrize(("u", "raw"), [(1.0, b"\x00\x40"), (-1.0, b"\x00\xc0"),
                                        (3.0, b"\x00\x40"), (-0.25, b"\x00\xf0"),
                                        (1e-5, b"\x00\x00"), (4e-5, b"\x01\x00")])
def test_command_scales_rounds_and_clamps_the_setpoint(rig: Rig, u: float, raw: bytes) -> None:
    rig.valve.command(u, 0.0)
    assert rig.peer.drain()[0] == (RPDO, b"\x07\x00" + raw)


def test_setpoint_reaches_the_spool_and_status_comes_back(rig: Rig) -> None:
    rig.cycle(0.3)
    assert rig.emulator.spool_setpoint == pytest.approx(0.3, abs=0.5 / 16384)
    status = rig.cycle(0.3)
    assert status.state is ValveState.ACTIVE
    assert status.spool_actual == pytest.approx(0.3, abs=0.5 / 16384)
    assert status.stamp_s == pytest.approx(rig.now_s - rig.period_s)
    assert status.fault is None


def test_safe_holds_the_valve_with_the_spool_centred_in_the_same_cycle(rig: Rig) -> None:
    rig.run(3, 0.8)
    rig.valve.safe(rig.now_s)
    assert rig.peer.drain()[-2:] == [(RPDO, bytes([0x03, 0x00, 0x00, 0x00])), (SYNC, b"")]
    rig.emulator.service(rig.now_s)
    assert (state_of(rig.emulator), rig.emulator.spool_setpoint) == (ValveState.HOLD, 0.0)


def test_non_finite_command_sends_the_safe_state_and_faults(rig: Rig) -> None:
    rig.run(2, 0.5)
    rig.valve.command(math.nan, rig.now_s)
    rig.emulator.service(rig.now_s)
    assert rig.emulator.spool_setpoint == 0.0
    status = rig.valve.poll(rig.now_s)
    assert status.fault == "non-finite valve command nan: sent the safe state (HOLD)"


def test_poll_decodes_a_hand_written_status_pdo(rig: Rig) -> None:
    rig.peer.send(TPDO, [0x0F, 0x00, 0x00, 0xE0])
    status = rig.valve.poll(0.5)
    assert (status.state, status.spool_actual, status.stamp_s) == (ValveState.ACTIVE, -0.5, 0.5)


def test_poll_returns_the_same_status_when_nothing_changed(rig: Rig) -> None:
    rig.peer.send(TPDO, [0x0F, 0x00, 0x00, 0x10])
    first = rig.valve.poll(0.01)
    assert rig.valve.poll(0.02) is first


@pytest.mark.parametrize(("reaction", "state", "word"), [
    ({"fault_reaction_s": math.inf}, ValveState.FAULT_REACTION, "0x0007"),
    ({}, ValveState.FAULT_HOLD, "0x0003"),
    ({"fault_reaction_state": ValveState.FAULT_DISABLED}, ValveState.FAULT_DISABLED, "0x0001")])
def test_every_fault_state_is_recognised_with_a_reason(buses: Buses, reaction: dict[str, object],
                                                       state: ValveState, word: str) -> None:
    made = make_rig(buses, emulator_kwargs=reaction)
    made.run(3, 0.4)
    made.peer.drain()
    made.peer.send(TPDO, [p.status_word_for(state), 0x00, 0x00, 0x00])
    status = made.valve.poll(made.now_s)
    assert status.state is state
    assert status.fault == f"valve in {state.name} (status word {word})"


def test_device_fault_from_the_emulator_reports_emcy_and_fault_states(buses: Buses) -> None:
    made = make_rig(buses, emulator_kwargs={"fault_reaction_state": ValveState.FAULT_DISABLED})
    made.run(3, 0.4)
    made.emulator.raise_fault(0x5000)
    states = [made.cycle(0.4).state for _ in range(3)]
    assert states[1:] == [ValveState.FAULT_REACTION, ValveState.FAULT_DISABLED]
    status = made.cycle(0.4)
    assert status.fault == "valve EMCY 0x5000 (device hardware), error register 0x01"
    assert made.emulator.spool_setpoint == 0.0
    stats = made.valve.stats()
    assert stats["emcy_count"] == 1 and "0x5000" in stats["last_emcy"]


def test_emcy_frame_faults_and_error_reset_does_not(rig: Rig) -> None:
    rig.peer.send(EMCY, bytes(8))
    assert rig.valve.poll(0.01).fault is None
    rig.peer.send(EMCY, [0x10, 0x42, 0x09, 0xAA, 0, 0, 0, 0])
    assert rig.valve.poll(0.02).fault == (
        "valve EMCY 0x4210 (temperature), error register 0x09, vendor aa 00 00 00 00")


def test_lost_valve_heartbeat_is_a_fault_with_its_age(rig: Rig) -> None:
    rig.run(20, 0.1)
    rig.emulator.stop_heartbeats()
    faults = [rig.cycle(0.1).fault for _ in range(40)]
    first = next(f for f in faults if f is not None)
    assert re.fullmatch(r"valve heartbeat lost for 0\.3\d s", first)
    assert faults.index(first) in range(20, 32)


def test_silent_valve_is_a_fault_naming_the_status_pdo(rig: Rig) -> None:
    rig.run(5, 0.1)
    rig.emulator.go_silent()
    status = rig.run(40, 0.1)
    assert re.fullmatch(r"valve status \(TPDO\) missing for 0\.3\d s", status.fault)


def test_rebooted_valve_is_a_fault(rig: Rig) -> None:
    rig.run(3, 0.1)
    rig.emulator.power_cycle()
    status = rig.run(3, 0.1)
    assert status.fault == "valve rebooted (boot-up message)"


def test_valve_sent_to_pre_operational_by_another_master_is_a_fault(rig: Rig) -> None:
    rig.run(3, 0.1)
    rig.peer.send(NMT, [0x80, NODE])
    status = rig.run(15, 0.1)
    assert status.fault == "valve left NMT operational: heartbeat 0x7F (pre-operational)"


def test_bus_off_error_frame_is_a_fault_and_other_error_frames_are_counted(rig: Rig) -> None:
    rig.peer.send(p.CAN_ERR_PROT, bytes(8), error=True)
    assert rig.valve.poll(0.01).fault is None
    rig.peer.send(p.CAN_ERR_BUSOFF, bytes(8), error=True)
    assert rig.valve.poll(0.02).fault == "CAN bus off"
    assert rig.valve.stats()["bus_errors"] == 2


def test_send_and_receive_errors_become_faults_without_raising(rig: Rig) -> None:
    rig.valve_bus.shutdown()
    rig.valve.command(0.2, 0.01)
    status = rig.valve.poll(0.02)
    assert status.fault is not None and status.fault.startswith("CAN send failed")
    stats = rig.valve.stats()
    assert stats["tx_errors"] >= 1 and stats["rx_errors"] == 1


def test_frames_from_other_nodes_are_counted_and_ignored(rig: Rig) -> None:
    for can_id in (0x1A1, 0x7FF, 0x5A0, 0x721):
        rig.peer.send(can_id, [0x0F, 0x00])
    rig.peer.send(TPDO, [0x0F, 0x00, 0x00, 0x10], extended=True)
    rig.peer.send(TPDO, [0x0F, 0x00, 0x00])
    status = rig.valve.poll(0.01)
    assert (status.fault, status.state) == (None, ValveState.ACTIVE)
    assert rig.valve.stats()["unknown_frames"] == 5
    assert rig.valve.stats()["malformed_frames"] == 1


def test_master_heartbeat_is_produced_at_its_period(rig: Rig) -> None:
    rig.run(100, 0.0)
    beats = [data for can_id, data in rig.peer.drain() if can_id == MASTER]
    assert beats == [b"\x05"] * 10


def test_reset_fault_returns_the_valve_to_active(rig: Rig) -> None:
    rig.run(3, 0.2)
    rig.emulator.raise_fault(0x5000)
    assert rig.run(3, 0.2).state is ValveState.FAULT_HOLD
    rig.valve.poll(rig.now_s)
    rig.valve.reset_fault(rig.now_s)
    rig.emulator.service(rig.now_s)
    assert state_of(rig.emulator) is ValveState.HOLD
    rig.now_s += rig.period_s
    status = rig.run(2, 0.2)
    assert (status.state, status.fault) == (ValveState.ACTIVE, None)
    assert rig.emulator.spool_setpoint == pytest.approx(0.2, abs=1e-4)


def test_killed_daemon_leaves_the_valve_to_its_own_fail_safe(rig: Rig) -> None:
    rig.run(10, 0.6)
    assert rig.emulator.spool_setpoint == pytest.approx(0.6, abs=1e-4)
    for k in range(1, 40):
        rig.emulator.service(rig.now_s + k * rig.period_s)
    assert state_of(rig.emulator) is ValveState.FAULT_HOLD
    assert rig.emulator.spool_setpoint == 0.0
    codes = {e.code for e in rig.emulator.stats.emcy_log}
    assert codes <= {p.EMCY_RPDO_TIMEOUT, p.EMCY_HEARTBEAT} and codes


def test_stop_holds_disables_and_stops_the_node(rig: Rig) -> None:
    rig.run(3, 0.5)
    rig.peer.drain()
    rig.valve.stop(rig.now_s)
    assert rig.peer.drain() == [(RPDO, bytes([0x03, 0, 0, 0])), (SYNC, b""),
                                (RPDO, bytes([0x01, 0, 0, 0])), (SYNC, b""),
                                (NMT, bytes([0x02, NODE]))]
    rig.emulator.service(rig.now_s)
    assert (state_of(rig.emulator), rig.emulator.nmt_state) == (ValveState.DISABLED,
                                                            p.NMT_STATE_STOPPED)
    for k in range(1, 100):
        rig.emulator.service(rig.now_s + k * 0.01)
    assert rig.emulator.stats.emcy_log == [], "a clean stop must not trip the valve's watchdog"
    with pytest.raises(DriverError, match="before start"):
        rig.valve.command(0.1, rig.now_s)


def test_start_after_stop_wakes_the_stopped_valve(rig: Rig) -> None:
    rig.run(3, 0.5)
    rig.valve.stop(rig.now_s)
    rig.emulator.service(rig.now_s)
    assert rig.emulator.nmt_state == p.NMT_STATE_STOPPED
    with rig.emulator.threaded():
        rig.valve.start(rig.now_s)
    assert state_of(rig.emulator) is ValveState.ACTIVE
    assert rig.run(3, 0.5).fault is None


def test_event_driven_status_pdo_without_sync(buses: Buses) -> None:
    made = make_rig(buses, sync=False, tpdo_event_period_s=0.02)
    made.peer.drain()
    made.valve.command(0.1, 0.0)
    assert [can_id for can_id, _ in made.peer.drain()] == [RPDO]
    made.run(10, 0.1)
    assert [can_id for can_id, _ in made.peer.drain()].count(TPDO) in (4, 5, 6)
    assert made.valve.poll(made.now_s).state is ValveState.ACTIVE


def test_other_pdo_numbers_and_entry_order(buses: Buses) -> None:
    refs = (p.ObjectRef(0x6300, 1), p.ObjectRef(0x6040))
    made = make_rig(buses, rpdo_number=4, tpdo_number=2, rpdo_mapping=refs)
    made.peer.drain()
    made.valve.command(-0.5, 0.0)
    assert made.peer.drain()[0] == (0x520, bytes([0x00, 0xE0, 0x07, 0x00]))
    made.emulator.service(0.0)
    assert made.emulator.spool_setpoint == -0.5
    assert 0x2A0 in made.peer.ids()
    assert made.valve.poll(0.01).state is ValveState.ACTIVE


# --- configuration -------------------------------------------------------------------------

def test_from_config_builds_a_valve_on_the_configured_bus(buses: Buses) -> None:
    valve = Cia408Valve.from_config({"driver": "cia408", "interface": "virtual",
                                     "channel": buses.channel, "node_id": 5,
                                     "rpdo_timeout_s": 0.2, "cob_ids": {"sync": 0x81}})
    assert valve.settings.node_id == 5 and valve.settings.rpdo_timeout_s == 0.2
    peer = Peer(buses.new())
    valve.safe(0.0)
    assert peer.drain() == [(0x205, bytes([0x03, 0, 0, 0])), (0x81, b"")]
    valve.close()
    valve.close()


def test_bus_follows_python_can_environment_configuration(buses: Buses,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", buses.channel)
    peer = Peer(buses.new())
    with Cia408Valve.from_config({}) as valve:
        valve.safe(0.0)
    assert peer.ids() == [RPDO, SYNC]


def test_registry_names_the_driver() -> None:
    assert valve_class("cia408") is Cia408Valve


@pytest.mark.parametrize(("mapping", "key", "reason"), [
    ({"nod_id": 3}, "valve.nod_id", "unknown key"),
    ({"node_id": "32"}, "valve.node_id", "expected a int"),
    ({"node_id": 0}, "valve.node_id", "1..127"),
    ({"master_node_id": 32}, "valve.master_node_id", "equals valve.node_id"),
    ({"heartbeat_timeout_s": 0.05}, "valve.heartbeat_timeout_s", "must exceed"),
    ({"rpdo_timeout_s": 70.0}, "valve.rpdo_timeout_s", "0..65.535 s"),
    ({"sync": 1}, "valve.sync", "expected a bool"),
    ({"rpdo_mapping": ["0x6040.00"]}, "valve.rpdo_mapping", "must map exactly"),
    ({"rpdo_mapping": ["spool"]}, "valve.rpdo_mapping", "not an object reference"),
    ({"tpdo_mapping": ["0x6301.01"]}, "valve.tpdo_mapping", "status word"),
    ({"cob_ids": {"pdo": 0x200}}, "valve.cob_ids.pdo", "unknown service"),
    ({"cob_ids": {"rpdo": 0x800}}, "valve.cob_ids.rpdo", "11-bit"),
    ({"rpdo_number": 5}, "valve.rpdo_number", "no predefined COB-ID"),
    ({"objects": {"spool": "0x6300.01"}}, "valve.objects.spool", "unknown object"),
    ({"stop_nmt": "off"}, "valve.stop_nmt", "choose one of"),
])
def test_bad_configuration_names_the_key(mapping: dict[str, object], key: str,
                                         reason: str) -> None:
    with pytest.raises(DriverConfigError, match=re.escape(reason)) as caught:
        settings_from_config(mapping)
    assert caught.value.key == key


def test_missing_eds_file_names_the_key(buses: Buses) -> None:
    with pytest.raises(DriverConfigError, match=r"cannot read /nonexistent\.eds") as caught:
        Cia408Valve(Cia408Settings(eds="/nonexistent.eds"), bus=buses.new())
    assert caught.value.key == "valve.eds"


def test_object_missing_from_the_eds_names_the_key(buses: Buses) -> None:
    objects = p.Cia408Objects(hold_setpoint=p.ObjectRef(0x2000, 1))
    with pytest.raises(DriverConfigError, match=r"0x2000\.01 is not in") as caught:
        Cia408Valve(Cia408Settings(objects=objects), bus=buses.new())
    assert caught.value.key == "valve.eds"
