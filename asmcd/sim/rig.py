"""The simulated rig: a plant joined to the two device emulators.

The production drivers talk to it exactly as to the hardware: the Heidenhain driver
polls an :class:`~drivers.emulators.nd_readout.NdReadoutEmulator` whose position is
the plant's encoder reading, and the CiA 408 driver commands a
:class:`~drivers.emulators.cia408_valve.Cia408ValveEmulator` whose spool setpoint is
the plant's valve input. Two ways to run the same pieces:

* :class:`LockStepRig` (one process, ``asmcd demo``, ``asmcd sim --io drivers``, the
  SIL tests): CAN on python-can's ``virtual`` bus, the encoder on the in-process
  ``ndsim://`` serial transport, time from a :class:`~asmcd.clock.VirtualClock`
  whose ``on_advance`` is :meth:`LockStepRig.advance`. Each period the rig first lets
  the emulators handle what the loop sent at the start of the period (the STX is
  answered with the position latched *then*; the setpoint PDO and SYNC are taken
  then), then integrates the plant over the period with the valve's setpoint held.
  The reply to a request sent at ``t_k`` is readable at ``t_k`` plus its link time,
  i.e. at the next cycle when the period is longer than the link needs — as on the
  rig. Bit-for-bit repeatable.
* :class:`RealtimeRig` (``asmcd rig``, the HIL tests): CAN on any python-can
  interface (SocketCAN ``vcan0``), the encoder on a pty linked at a path, the plant
  integrated on the monotonic clock at a fixed step by the project's own
  :class:`~asmcd.loop.FixedPeriodLoop`; the emulators serve in their own threads.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import threading
from collections.abc import Iterator
from typing import Any

import can

from asmcd.clock import MonotonicClock, VirtualClock
from asmcd.loop import FixedPeriodLoop, Tick
from asmcd.sim.plant import Plant
from drivers.emulators.cia408_valve import Cia408ValveEmulator
from drivers.emulators.nd_readout import NdReadoutEmulator

_names = itertools.count()


class LockStepRig:
    """Plant + emulators in one process, advanced by a virtual clock (see module doc)."""

    def __init__(self, plant: Plant, clock: VirtualClock, *, node_id: int = 32,
                 baud: int = 38400, resolution_mm: float = 0.001,
                 name: str | None = None) -> None:
        self.plant = plant
        self.clock = clock
        self.node_id = node_id
        self.baud = baud
        tag = name or f"asmcd-rig-{next(_names)}"
        self.can_channel = tag
        self.encoder = NdReadoutEmulator(plant.measured_position_m, baud=baud,
                                         resolution_mm=resolution_mm)
        self.encoder_url = self.encoder.open_inprocess(tag, clock=clock.now_s)
        self._bus = can.Bus(interface="virtual", channel=tag, receive_own_messages=False)
        spool = getattr(plant, "spool_position", None)
        self.valve = Cia408ValveEmulator(
            self._bus, node_id,
            spool_actual_source=(lambda: plant.spool_position) if spool is not None
            and not math.isnan(spool) else None)
        self.cycles = 0
        clock.on_advance = self.advance

    def encoder_options(self) -> dict[str, Any]:
        """The ``[encoder]`` settings a driver needs to reach this rig."""
        return {"port": self.encoder_url, "baud": self.baud}

    def valve_options(self) -> dict[str, Any]:
        """The ``[valve]`` settings a driver needs to reach this rig."""
        return {"interface": "virtual", "channel": self.can_channel, "node_id": self.node_id}

    def advance(self, from_s: float, to_s: float) -> None:
        """One period: serve what the loop sent at ``from_s``, then integrate to ``to_s``."""
        self.encoder.service(from_s)
        self.valve.service(from_s)
        self.plant.advance(self.valve.spool_setpoint, to_s - from_s)
        self.cycles += 1

    @contextlib.contextmanager
    def serving(self) -> Iterator[None]:
        """Let the valve answer on its own thread (for a driver's blocking start-up).

        Virtual time does not move meanwhile; afterwards the emulator is stepped again.
        """
        self.valve.service(self.clock.now_s())
        with self.valve.threaded():
            yield

    def close(self) -> None:
        self.valve.close()
        self.encoder.close()
        self._bus.shutdown()


class RealtimeRig:
    """Plant + emulators as their own process on real time (``asmcd rig``)."""

    def __init__(self, plant: Plant, *, can_interface: str, can_channel: str, node_id: int,
                 encoder_pty: str, baud: int = 38400, step_s: float = 0.001,
                 resolution_mm: float = 0.001) -> None:
        self.plant = plant
        self.step_s = step_s
        self._lock = threading.Lock()
        self.encoder = NdReadoutEmulator(self._measured_position_m, baud=baud,
                                         resolution_mm=resolution_mm)
        self.encoder_path = self.encoder.open_pty(encoder_pty)
        self._bus = can.Bus(interface=can_interface, channel=can_channel,
                            receive_own_messages=False)
        self.valve = Cia408ValveEmulator(self._bus, node_id,
                                         spool_actual_source=self._spool_position)
        self.clock = MonotonicClock()
        self.loop = FixedPeriodLoop(self.clock, step_s, self._step, overrun_fault_streak=1000)

    def _measured_position_m(self) -> float:
        with self._lock:
            return self.plant.measured_position_m()

    def _spool_position(self) -> float:
        with self._lock:
            return self.plant.spool_position

    def _step(self, tick: Tick) -> bool:
        setpoint = self.valve.spool_setpoint
        with self._lock:
            self.plant.advance(setpoint, self.step_s)
        return True

    def run(self) -> None:
        """Serve until :meth:`stop` (the caller's signal handler)."""
        self.encoder.start()
        self.valve.start_thread(self.clock.now_s)
        try:
            self.loop.run()
        finally:
            self.valve.stop_thread()
            self.encoder.stop()

    def stop(self) -> None:
        self.loop.stop()

    def status(self) -> dict[str, Any]:
        with self._lock:
            position_m = self.plant.position_m
        return {"position_m": position_m, "valve_state": self.valve.state.value,
                "spool_setpoint": self.valve.spool_setpoint, "steps": self.loop.cycles,
                "overruns": self.loop.overruns}

    def close(self) -> None:
        self.valve.close()
        self.encoder.close()
        self._bus.shutdown()
