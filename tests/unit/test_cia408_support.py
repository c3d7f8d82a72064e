"""Shared helpers for the CiA 408 tests: virtual buses, a raw-frame peer, a started rig.

Every test gets its own python-can ``virtual`` channel, so tests never hear each other.
Frames on ``virtual`` are delivered inside ``send()``, so a frame sent is readable at once:
lock-step tests need no waiting at all.
"""

from __future__ import annotations

import itertools
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import can
import pytest

from drivers.base import ValveState
from drivers.cia408 import Cia408Settings, Cia408Valve
from drivers.emulators.cia408_valve import Cia408ValveEmulator

NODE = 32
_channels = itertools.count()


class Buses:
    """Creates virtual buses on one channel and shuts them all down at the end."""

    def __init__(self) -> None:
        self.channel = f"cia408-test-{next(_channels)}"
        self.opened: list[can.BusABC] = []

    def new(self) -> can.BusABC:
        bus = can.Bus(interface="virtual", channel=self.channel)
        self.opened.append(bus)
        return bus

    def close(self) -> None:
        for bus in self.opened:
            bus.shutdown()


@dataclass
class Peer:
    """A raw CAN node for tests: sends hand-written frames and collects what it hears."""

    bus: can.BusABC
    heard: list[tuple[int, bytes]] = field(default_factory=list)

    def send(self, can_id: int, data: bytes | list[int] = b"", *, extended: bool = False,
             remote: bool = False, error: bool = False, dlc: int | None = None) -> None:
        self.bus.send(can.Message(arbitration_id=can_id, data=bytes(data),
                                  is_extended_id=extended, is_remote_frame=remote,
                                  is_error_frame=error,
                                  dlc=len(bytes(data)) if dlc is None else dlc))

    def drain(self) -> list[tuple[int, bytes]]:
        """Frames received since the last drain, as (COB-ID, data)."""
        new = []
        while (msg := self.bus.recv(0.0)) is not None:
            new.append((msg.arbitration_id, bytes(msg.data)))
        self.heard.extend(new)
        return new

    def ids(self) -> list[int]:
        return [can_id for can_id, _ in self.drain()]


def state_of(emulator: Cia408ValveEmulator) -> ValveState:
    """The emulator's state, read afresh (mypy would keep an earlier ``assert`` narrowing)."""
    return emulator.state


def sdo_download_frame(index: int, subindex: int, value: int, size: int) -> bytes:
    """An expedited SDO download request (CiA 301): 0x23/0x2B/0x2F by size, LE data."""
    command = {1: 0x2F, 2: 0x2B, 4: 0x23}[size]
    data = value.to_bytes(size, "little", signed=value < 0)
    return struct.pack("<BHB", command, index, subindex) + data + bytes(4 - size)


def sdo_upload_frame(index: int, subindex: int) -> bytes:
    """An SDO upload request (CiA 301): 0x40, index LE, sub-index, 4 zero bytes."""
    return struct.pack("<BHB4x", 0x40, index, subindex)


@dataclass
class Rig:
    """A driver and an emulator on one virtual channel, plus a peer that sees every frame."""

    valve: Cia408Valve
    emulator: Cia408ValveEmulator
    peer: Peer
    valve_bus: can.BusABC
    now_s: float = 0.0
    period_s: float = 0.01

    def cycle(self, u: float | None = 0.0) -> Any:
        """One loop period in the lead's order: poll, command (or safe), emulator service."""
        status = self.valve.poll(self.now_s)
        if u is None:
            self.valve.safe(self.now_s)
        else:
            self.valve.command(u, self.now_s)
        self.emulator.service(self.now_s)
        self.now_s += self.period_s
        return status

    def run(self, cycles: int, u: float | None = 0.0) -> Any:
        status = None
        for _ in range(cycles):
            status = self.cycle(u)
        return status


def make_rig(buses: Buses, *, emulator_kwargs: dict[str, Any] | None = None,
             **settings: Any) -> Rig:
    """Emulator + driver on ``buses``; start() runs with the emulator in thread mode."""
    emulator = Cia408ValveEmulator(buses.new(), NODE, **(emulator_kwargs or {}))
    valve_bus = buses.new()
    valve = Cia408Valve(Cia408Settings(node_id=NODE, **settings), bus=valve_bus)
    peer = Peer(buses.new())
    with emulator.threaded():
        valve.start(0.0)
    return Rig(valve, emulator, peer, valve_bus)


@pytest.fixture
def buses() -> Iterator[Buses]:
    made = Buses()
    yield made
    made.close()


@pytest.fixture
def rig(buses: Buses) -> Rig:
    """A started rig whose peer has forgotten the bring-up traffic."""
    made = make_rig(buses)
    made.peer.drain()
    made.peer.heard.clear()
    return made
