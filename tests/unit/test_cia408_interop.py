"""Independent checks: canopen's own master against the emulator, and the driver against
canopen's own device (a LocalNode from the shipped EDS).

canopen runs its receive thread here, so the waits are canopen's bounded waits (a
condition variable with a timeout), never sleeps.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import canopen
import pytest

from drivers.base import ValveState
from drivers.cia408 import Cia408Settings, Cia408Valve
from drivers.cia408_protocol import DEFAULT_EDS_PATH
from drivers.emulators.cia408_valve import Cia408ValveEmulator
from tests.unit.test_cia408_support import NODE, Buses, buses

__all__ = ["buses"]


@pytest.fixture
def network(buses: Buses) -> Iterator[canopen.Network]:
    net = canopen.Network()
    net.NOTIFIER_CYCLE = 0.05
    net.connect(interface="virtual", channel=buses.channel)
    yield net
    net.disconnect()


def test_canopen_remote_node_reads_and_drives_the_emulator(buses: Buses,
                                                           network: canopen.Network) -> None:
    node: Any = network.add_node(NODE, str(DEFAULT_EDS_PATH))
    node.sdo.RESPONSE_TIMEOUT = 2.0
    emulator = Cia408ValveEmulator(buses.new(), NODE)
    with emulator.threaded():
        assert node.sdo[0x1000].raw == 408
        node.sdo[0x1017].raw = 20
        assert node.nmt.wait_for_heartbeat(2.0) == "PRE-OPERATIONAL"
        node.tpdo.read()
        node.rpdo.read()
        node.nmt.state = "OPERATIONAL"
        assert node.nmt.wait_for_heartbeat(2.0) == "OPERATIONAL"

        node.rpdo[1][0x6040].raw = 0x0007
        node.rpdo[1][0x6300].raw = 8192
        node.rpdo[1].transmit()
        network.sync.transmit()
        assert node.tpdo[1].wait_for_reception(2.0) is not None
        assert node.tpdo[1][0x6041].raw == 0x000F
        assert node.tpdo[1][0x6301].raw == 8192
        assert node.sdo[0x6041].raw == 0x000F
    assert emulator.state is ValveState.ACTIVE
    assert emulator.spool_setpoint == 0.5


def test_canopen_remote_node_reads_the_rpdo_timeout_as_event_timer(
        buses: Buses, network: canopen.Network) -> None:
    node: Any = network.add_node(NODE, str(DEFAULT_EDS_PATH))
    node.sdo.RESPONSE_TIMEOUT = 2.0
    emulator = Cia408ValveEmulator(buses.new(), NODE)
    with emulator.threaded():
        node.sdo[0x1400][5].raw = 250
        node.rpdo.read()
    assert node.rpdo[1].event_timer == 250
    assert node.rpdo[1].cob_id == 0x220


def test_driver_brings_up_a_canopen_local_node_built_from_the_eds(
        buses: Buses, network: canopen.Network) -> None:
    device: Any = network.create_node(NODE, str(DEFAULT_EDS_PATH))
    device.sdo[0x6041].raw = 0x0008

    def follow_control_word(index: int, subindex: int, od: object, data: bytes) -> None:
        if index == 0x6040:
            word = int.from_bytes(data, "little")
            device.sdo[0x6041].raw = (word & 0x7) | 0x8

    device.add_write_callback(follow_control_word)
    device.rpdo.read(from_od=True)
    device.tpdo.read(from_od=True)
    valve = Cia408Valve(Cia408Settings(node_id=NODE), bus=buses.new())
    try:
        valve.start(0.0)
        assert device.nmt.state == "OPERATIONAL"
        assert device.sdo[0x6042].raw == 1 and device.sdo[0x6043].raw == 2
        assert device.sdo[0x1400][5].raw == 300
        assert device.sdo[0x1016][1].raw == 0x0001012C

        valve.command(-0.25, 0.0)
        assert device.rpdo[1].wait_for_reception(2.0) is not None
        assert device.rpdo[1][0x6040].raw == 0x0007
        assert device.rpdo[1][0x6300].raw == -4096

        device.tpdo[1][0x6041].raw = 0x000F
        device.tpdo[1][0x6301].raw = -4096
        device.tpdo[1].transmit()
        status = valve.poll(0.01)
        assert (status.state, status.spool_actual) == (ValveState.ACTIVE, -0.25)
    finally:
        device.nmt.stop_heartbeat()
        valve.close()
