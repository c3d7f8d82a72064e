"""The lock-step software-in-the-loop stack for the daemon-core tests.

What runs is the production stack: :class:`~asmcd.daemon.Daemon` with the Heidenhain
and CiA 408 drivers built from a :class:`~asmcd.config.DaemonConfig`, the axis, the
controller and the :class:`~asmcd.loop.FixedPeriodLoop`. Only the devices are
emulators, joined to the hydraulic plant by a :class:`~asmcd.sim.rig.LockStepRig`,
and time is a :class:`~asmcd.clock.VirtualClock`: every run is deterministic and
takes no wall-clock waiting.

:class:`SilStack` adds what the tests need to observe a cycle from both ends:

* a :class:`CycleRecord` per cycle, taken in the cycle itself (after the valve
  exchange, before the rig advances): axis state, output, what was sent to the
  valve (a spy on the driver's ``command`` / ``safe`` / ``reset_fault``), the true
  plant position; and, filled in by the rig's next advance, the valve emulator's
  state and spool setpoint once it has taken that cycle's frame;
* :meth:`SilStack.run_cycles` and :meth:`SilStack.run_until` (bounded), which run the
  daemon's real loop in chunks: each chunk is one ``Daemon.run`` that ends through the
  cycle body's own return value, and the next one starts on the next grid point;
* :attr:`SilStack.hook`, called in every cycle after the exchange (fault injection,
  virtual computation time via ``clock.advance``).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import can
import pytest

from asmcd.axis import Axis, AxisState, Command, Enable, Ticket
from asmcd.clock import VirtualClock
from asmcd.config import DaemonConfig, config_from_mapping
from asmcd.daemon import Daemon, open_drivers
from asmcd.loop import Tick
from asmcd.sim.params import RigParams, load_rig_params
from asmcd.sim.plant import Plant, make_plant
from asmcd.sim.rig import LockStepRig
from drivers import cia408_protocol as p
from drivers.base import Encoder, Valve, ValveState
from drivers.cia408 import Cia408Valve
from drivers.emulators.cia408_valve import Cia408ValveEmulator
from drivers.emulators.nd_readout import NdReadoutEmulator
from drivers.heidenhain import HeidenhainNdEncoder

PERIOD_S = 0.01
START_M = 0.05
COUNT_M = 5e-6
"""One count of the rig's encoder (rig-reference.toml, encoder.resolution_m)."""

BASE_AXIS: dict[str, Any] = {
    "min_position_m": 0.01, "max_position_m": 0.59, "max_speed_m_per_s": 0.1,
    "following_error_m": 0.005, "min_following_error_m": 0.002,
}


@lru_cache(maxsize=8)
def rig_params(**overrides: Any) -> RigParams:
    """The reference rig, with ``section__key=value`` overrides (cached: parsing costs)."""
    table: dict[str, dict[str, Any]] = {}
    for name, value in overrides.items():
        section, _, key = name.partition("__")
        table.setdefault(section, {})[key] = value
    return load_rig_params(table or None)


def merged(base: Mapping[str, Any], extra: Mapping[str, Any] | None) -> dict[str, Any]:
    return {**base, **(extra or {})}


@dataclass(slots=True)
class CycleRecord:
    """One cycle as seen from the daemon side, plus the emulator after that cycle's frame."""

    n: int
    """Cycle number since the stack was built (over all runs)."""
    t_s: float
    state: AxisState
    output_safe: bool
    output_u: float
    exchange: str
    """What the cycle sent the valve: "command", "safe", "reset_fault" or "" (nothing)."""
    true_position_m: float
    position_m: float
    x_d_m: float
    sample_ok: bool
    valve_state_after: ValveState | None = None
    """The emulator's state after the rig's next advance (it has taken this cycle's frame)."""
    spool_setpoint_after: float = math.nan


class LockStepDaemon(Daemon):
    """The daemon whose blocking valve start-up is served by the rig's emulator thread.

    ``LockStepRig.serving`` lets the valve emulator answer SDO in real time while
    virtual time stands still; everything else is :class:`Daemon` unchanged, so the
    service path (``run_until_stopped``) runs as in production.
    """

    def __init__(self, config: DaemonConfig, clock: VirtualClock, encoder: Encoder,
                 valve: Valve, rig: LockStepRig) -> None:
        super().__init__(config, clock, encoder, valve)
        self.rig = rig

    def start(self) -> None:
        with self.rig.serving():
            super().start()


class SilStack:
    """Plant, virtual clock, lock-step rig, configuration, drivers and daemon; see module doc."""

    def __init__(self, *, period_s: float = PERIOD_S, controller: Mapping[str, Any] | None = None,
                 axis: Mapping[str, Any] | None = None, loop: Mapping[str, Any] | None = None,
                 encoder: Mapping[str, Any] | None = None, valve: Mapping[str, Any] | None = None,
                 estimator: Mapping[str, Any] | None = None, plant: Plant | None = None,
                 start_m: float = START_M, seed: int = 1, start: bool = True,
                 sniff: bool = False) -> None:
        self.period_s = period_s
        self.clock = VirtualClock()
        if plant is None:
            plant = make_plant("hydraulic", rig_params(), seed=seed)
        plant.reset(start_m)
        self.plant = plant
        self.rig = LockStepRig(plant, self.clock)
        self.sniffer: can.BusABC | None = None
        if sniff:
            self.sniffer = can.Bus(interface="virtual", channel=self.rig.can_channel,
                                   receive_own_messages=False)
        self.tables: dict[str, Any] = {
            "loop": merged({"period_s": period_s}, loop),
            "encoder": merged({"driver": "heidenhain-nd", **self.rig.encoder_options()}, encoder),
            "valve": merged({"driver": "cia408", **self.rig.valve_options()}, valve),
            "controller": dict(controller or {"kind": "pid"}),
            "axis": merged(BASE_AXIS, axis),
        }
        if estimator is not None:
            self.tables["estimator"] = dict(estimator)
        self.config = config_from_mapping(self.tables, source="<sil>")
        encoder_driver, valve_driver = open_drivers(self.config)
        assert isinstance(encoder_driver, HeidenhainNdEncoder)
        assert isinstance(valve_driver, Cia408Valve)
        self.encoder: HeidenhainNdEncoder = encoder_driver
        self.valve: Cia408Valve = valve_driver
        self.daemon = LockStepDaemon(self.config, self.clock, encoder_driver, valve_driver,
                                     self.rig)
        self.records: list[CycleRecord] = []
        self.hook: Callable[[SilStack], None] | None = None
        self._exchange = ""
        self._awaiting: CycleRecord | None = None
        self._stop_when: Callable[[SilStack], bool] = _never
        self._next_start_s: float | None = None
        self._closed = False
        for name in ("command", "safe", "reset_fault"):
            self._spy(name)
        self.clock.on_advance = self._advance
        self.daemon.cycle.on_cycle = self._on_cycle
        if start:
            self.daemon.start()

    # --- views -----------------------------------------------------------------------------

    @property
    def axis(self) -> Axis:
        return self.daemon.axis

    @property
    def emulator(self) -> Cia408ValveEmulator:
        return self.rig.valve

    @property
    def nd(self) -> NdReadoutEmulator:
        """The ND readout emulator (``.faults`` switches its fault injection)."""
        return self.rig.encoder

    def axis_state(self) -> AxisState:
        """The axis state now (a call, so a type checker does not keep an earlier narrowing)."""
        return self.daemon.axis.state

    def valve_state(self) -> ValveState:
        """The valve emulator's state now (see :meth:`axis_state`)."""
        return self.rig.valve.state

    @property
    def cycles(self) -> int:
        return len(self.records)

    @property
    def last(self) -> CycleRecord:
        return self.records[-1]

    def since(self, n: int) -> list[CycleRecord]:
        """Records of cycle ``n`` onwards."""
        return self.records[n:]

    # --- running ---------------------------------------------------------------------------

    def run_cycles(self, n: int) -> None:
        """Run exactly ``n`` more cycles of the daemon loop."""
        if n <= 0:
            return
        end = self.cycles + n
        self._run(lambda s: s.cycles >= end)

    def run_until(self, predicate: Callable[[SilStack], bool], max_cycles: int,
                  what: str = "condition") -> int:
        """Run until ``predicate`` holds after a cycle; return how many cycles that took.

        The predicate is checked in the cycle (after its exchange), so the cycle it first
        holds in is :attr:`last`. Fails the test after ``max_cycles`` cycles without it.
        """
        first = self.cycles
        end = first + max_cycles
        self._run(lambda s: predicate(s) or s.cycles >= end)
        if not predicate(self):
            fault = self.axis.fault
            raise AssertionError(
                f"{what} not reached within {max_cycles} cycles: axis {self.axis.state.value}, "
                f"fault {fault.as_dict() if fault else None}, valve {self.emulator.state}")
        return self.cycles - first

    def request(self, command: Command, max_cycles: int = 5) -> Ticket:
        """Queue ``command`` and run until the loop has resolved its ticket."""
        ticket: Ticket = self.axis.request(command)
        self.run_until(lambda s: ticket.done, max_cycles, f"ticket of {command}")
        return ticket

    def enable(self) -> None:
        """Run until the axis is DISABLED (if starting), then enable it: HOLDING."""
        self.run_until(lambda s: s.axis.state is not AxisState.STARTING, 20, "DISABLED")
        ticket = self.request(Enable())
        assert ticket.error is None, ticket.error
        assert self.axis.state is AxisState.HOLDING

    def _run(self, stop_when: Callable[[SilStack], bool]) -> None:
        self._stop_when = stop_when
        self.daemon.cycle.stop_requested = False
        start_s = self._next_start_s if self._next_start_s is not None else self.clock.now_s()
        try:
            self.daemon.run(start_s=start_s)
        finally:
            self._stop_when = _never
            tick = self.daemon.loop.tick
            late_s = self.clock.now_s() - tick.deadline_s
            self._next_start_s = tick.deadline_s + self.period_s * (
                1 + math.floor(late_s / self.period_s + 1e-9))

    def _on_cycle(self, tick: Tick) -> None:
        axis = self.daemon.axis
        sample = self.daemon.cycle.sample
        record = CycleRecord(
            n=len(self.records), t_s=tick.wake_s, state=axis.state,
            output_safe=axis.output_safe, output_u=axis.output_u, exchange=self._exchange,
            true_position_m=self.plant.position_m, position_m=axis.position_m,
            x_d_m=axis.x_d_m, sample_ok=sample.ok if sample is not None else False)
        self._exchange = ""
        self.records.append(record)
        self._awaiting = record
        if self.hook is not None:
            self.hook(self)
        if self._stop_when(self):
            self.daemon.cycle.stop_requested = True

    def _advance(self, from_s: float, to_s: float) -> None:
        self.rig.advance(from_s, to_s)
        record = self._awaiting
        if record is not None:
            record.valve_state_after = self.rig.valve.state
            record.spool_setpoint_after = self.rig.valve.spool_setpoint
            self._awaiting = None

    def _spy(self, name: str) -> None:
        original = getattr(self.valve, name)

        def spy(*args: Any) -> Any:
            self._exchange = name
            return original(*args)

        setattr(self.valve, name, spy)

    # --- after the loop -----------------------------------------------------------------------

    def serve_emulator(self) -> None:
        """Let the valve emulator take what was sent since the last advance (time unchanged)."""
        self.rig.valve.service(self.clock.now_s())

    def sniffed(self) -> list[can.Message]:
        """Every frame seen on the CAN channel since the last call (needs ``sniff=True``)."""
        assert self.sniffer is not None, "build the stack with sniff=True"
        frames = []
        while (msg := self.sniffer.recv(0.0)) is not None:
            frames.append(msg)
        return frames

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.daemon.shutdown()
        finally:
            if self.sniffer is not None:
                self.sniffer.shutdown()
            self.rig.close()


class DisturbedPlant:
    """The rig's plant with a switchable valve null shift (a disturbance the axis must see)."""

    def __init__(self, plant: Plant) -> None:
        self.inner = plant
        self.valve_offset = 0.0

    def reset(self, position_m: float) -> None:
        self.inner.reset(position_m)

    def advance(self, u: float, duration_s: float) -> None:
        self.inner.advance(u + self.valve_offset, duration_s)

    @property
    def position_m(self) -> float:
        return self.inner.position_m

    @property
    def velocity_m_per_s(self) -> float:
        return self.inner.velocity_m_per_s

    @property
    def spool_position(self) -> float:
        return self.inner.spool_position

    def measured_position_m(self) -> float:
        return self.inner.measured_position_m()

    def telemetry(self) -> dict[str, float]:
        return self.inner.telemetry()


def _never(stack: SilStack) -> bool:
    return False


RPDO_COB_ID = p.CobIds.for_node(32).rpdo
NMT_COB_ID = p.CobIds.for_node(32).nmt
_RPDO = struct.Struct("<Hh")


def setpoint_frames(frames: list[can.Message]) -> list[tuple[int, int]]:
    """(control word, setpoint raw) of each setpoint RPDO among ``frames``."""
    return [_RPDO.unpack(bytes(m.data)) for m in frames if m.arbitration_id == RPDO_COB_ID]


@pytest.fixture
def make_stack() -> Iterator[Callable[..., SilStack]]:
    """Build lock-step stacks (keyword arguments of :class:`SilStack`); closed after the test."""
    stacks: list[SilStack] = []

    def make(**kwargs: Any) -> SilStack:
        stack = SilStack(**kwargs)
        stacks.append(stack)
        return stack

    yield make
    for stack in stacks:
        stack.close()


@pytest.fixture
def stack(make_stack: Callable[..., SilStack]) -> SilStack:
    """The default stack: PID at 10 ms, valve started (ACTIVE), axis not yet enabled."""
    return make_stack()
