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
  :class:`RigControlServer` lets a test observe it and inject faults from outside the
  process (``asmcd rig --control-socket PATH``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import math
import threading
from collections import deque
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import can

from asmcd.clock import MonotonicClock, VirtualClock
from asmcd.commands import JsonLineServer
from asmcd.errors import SimulationError
from asmcd.loop import FixedPeriodLoop, Tick
from asmcd.sim.plant import Plant
from drivers.base import ValveState
from drivers.emulators.cia408_valve import Cia408ValveEmulator
from drivers.emulators.nd_readout import NdFaults, NdReadoutEmulator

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
        self._valve_state: ValveState | None = None
        self._rpdo_count = 0
        self.last_rpdo_s = math.nan
        """Rig time of the first step that saw a new setpoint PDO (step resolution)."""
        self.valve_transitions: deque[tuple[float, str]] = deque(maxlen=1000)
        """(rig time, new CiA 408 state) of each valve state change, seen at step resolution."""

    def _measured_position_m(self) -> float:
        with self._lock:
            return self.plant.measured_position_m()

    def _spool_position(self) -> float:
        with self._lock:
            return self.plant.spool_position

    def _step(self, tick: Tick) -> bool:
        valve = self.valve
        setpoint = valve.spool_setpoint
        with self._lock:
            self.plant.advance(setpoint, self.step_s)
        state = valve.state
        if state is not self._valve_state:
            self._valve_state = state
            self.valve_transitions.append((tick.wake_s, state.value))
        count = valve.stats.rpdo_count
        if count != self._rpdo_count:
            self._rpdo_count = count
            self.last_rpdo_s = tick.wake_s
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
        """A snapshot of the plant and both emulators (the control socket's ``status``)."""
        with self._lock:
            position_m = self.plant.position_m
            velocity_m_per_s = self.plant.velocity_m_per_s
        valve = self.valve
        stats = valve.stats
        return {"now_s": self.clock.now_s(), "position_m": position_m,
                "velocity_m_per_s": velocity_m_per_s, "valve_state": valve.state.value,
                "valve_nmt_state": valve.nmt_state, "control_word": valve.control_word,
                "spool_setpoint": valve.spool_setpoint,
                "valve_conditions": sorted(valve.conditions),
                "rpdo_count": stats.rpdo_count, "sync_count": stats.sync_count,
                "valve_frames_rx": stats.frames_rx, "valve_unknown_frames": stats.unknown_frames,
                "valve_malformed_frames": stats.malformed_frames,
                "emcy_codes": [emcy.code for emcy in list(stats.emcy_log)],
                "last_rpdo_s": self.last_rpdo_s,
                "valve_transitions": list(self.valve_transitions),
                "encoder_requests": self.encoder.requests, "encoder_replies": self.encoder.replies,
                "encoder_faults": dataclasses.asdict(self.encoder.faults),
                "steps": self.loop.cycles, "overruns": self.loop.overruns}

    def set_encoder_faults(self, changes: Mapping[str, Any]) -> dict[str, Any]:
        """Switch the readout's fault injection (:class:`NdFaults` fields); ``clear`` resets.

        Raises SimulationError naming an unknown field or a value of the wrong type.
        """
        faults = self.encoder.faults
        names = {f.name: f for f in dataclasses.fields(NdFaults)}
        updates: dict[str, Any] = {}
        for name, value in changes.items():
            if name == "clear":
                continue
            if name not in names:
                raise SimulationError(f"unknown encoder fault {name!r}; known: {sorted(names)}")
            if name == "truncate_to":
                ok = value is None or (isinstance(value, int) and not isinstance(value, bool))
            elif name == "jump_m":
                ok = (isinstance(value, int | float) and not isinstance(value, bool)
                      and math.isfinite(value))
            else:
                ok = isinstance(value, bool)
            if not ok:
                raise SimulationError(f"encoder fault {name}: bad value {value!r}")
            updates[name] = value
        if changes.get("clear"):
            faults.clear()
        for name, value in updates.items():
            setattr(faults, name, value)
        return dataclasses.asdict(faults)

    def close(self) -> None:
        self.valve.close()
        self.encoder.close()
        self._bus.shutdown()


class RigControlServer(JsonLineServer):
    """A Unix stream socket speaking JSON lines, to observe the rig and inject faults.

    One request object per line, one answer per line::

        -> {"cmd": "status"}
        <- {"ok": true, "result": {...RealtimeRig.status()...}}
        -> {"cmd": "encoder_faults", "garbage": true}       (fields of NdFaults; "clear": true)
        <- {"ok": true, "result": {"garbage": true, ...}}

    It is a test hook for a simulated rig (``asmcd rig --control-socket``), not a
    production interface: the socket file is created with mode 0600.
    """

    def __init__(self, path: Path, rig: RealtimeRig) -> None:
        self.rig = rig
        super().__init__(path, self.answer, mode=0o600, name="rig-control")

    def answer(self, line: bytes) -> dict[str, Any]:
        """The answer to one request line (errors are answers too, never exceptions)."""
        try:
            request = json.loads(line)
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            return {"ok": False, "error": f"request is not JSON: {err}"}
        if not isinstance(request, dict):
            return {"ok": False, "error": "request must be a JSON object"}
        cmd = request.pop("cmd", None)
        try:
            if cmd == "status":
                return {"ok": True, "result": self.rig.status()}
            if cmd == "encoder_faults":
                return {"ok": True, "result": self.rig.set_encoder_faults(request)}
        except SimulationError as err:
            return {"ok": False, "error": str(err)}
        return {"ok": False, "error": f"unknown command {cmd!r}; known: status, encoder_faults"}


