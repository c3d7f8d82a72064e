"""The loop thread's side of telemetry: one row per control cycle, packed in place.

:class:`CycleRecorder` is the daemon's ``recorder``: ``ControlCycle`` calls
``record(tick, cycle)`` once per cycle after the valve exchange. It reads the tick,
the axis, the sample and valve status of the cycle and the controller's last
components, and packs them with one ``struct.pack_into`` call straight into the
ring's next slot, then publishes the row. No allocation beyond the float and tuple
temporaries of the call, no lock, no I/O, no formatting (cost: ``benchmarks/
bench_telemetry.py``).

The controller's components are read from its slot attributes through one
``operator.attrgetter`` built at start, for the two controllers of the project
(:class:`~asmcd.control.AsmcController`, :class:`~asmcd.control.PidController`);
``tests/unit/test_telemetry_recorder.py`` checks those reads equal ``components()``
and ``params()``. Any other controller is read through ``components()`` /
``params()`` (correct, a few microseconds dearer).
"""

from __future__ import annotations

import math
import operator
import struct
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

from asmcd.control import AsmcController, PidController
from asmcd.telemetry.ring import TelemetryRing
from asmcd.telemetry.schema import (
    BASE_COLUMNS,
    STATE_CODES,
    VALVE_STATE_CODES,
    Flag,
    TelemetryError,
    TelemetrySchema,
)
from drivers.base import ValveState

if TYPE_CHECKING:
    from asmcd.control import Controller
    from asmcd.daemon import ControlCycle
    from asmcd.loop import Tick

Getter = Callable[[object], tuple[float, ...]]

_SLOTS: dict[type, dict[str, str]] = {
    AsmcController: {"e": "_e", "s": "_s", "eta": "_eta", "yp": "_yp", "kd_s": "_kd_s",
                     "u": "_u", "u_unsat": "_u_unsat", "m_hat": "_m", "d_hat": "_d",
                     "fc_pos_hat": "_fp", "fc_neg_hat": "_fn", "d_asym_hat": "_da",
                     "offset_hat": "_u0"},
    PidController: {"e": "_e", "p": "_p", "i": "_i", "d": "_d", "ff_v": "_ff_v",
                    "ff_a": "_ff_a", "u": "_u", "u_unsat": "_u_unsat"},
}
"""Component / estimate name -> slot attribute, for the controllers read directly."""

_VALVE_FAULT_CODES = frozenset(VALVE_STATE_CODES[s] for s in ValveState if s.is_fault)
_VALVE_ACTIVE_CODE = VALVE_STATE_CODES[ValveState.ACTIVE]
_OUTPUT_SAFE = int(Flag.OUTPUT_SAFE)
_SATURATED = int(Flag.SATURATED)
_ENCODER_OK = int(Flag.ENCODER_OK)
_VALVE_FAULT = int(Flag.VALVE_FAULT)
_OVERRUN_FAULT = int(Flag.OVERRUN_FAULT)
_SKIPPED = int(Flag.SKIPPED)
_VALVE_RESET = int(Flag.VALVE_RESET)
_VALVE_ACTIVE = int(Flag.VALVE_ACTIVE)
_DRIVER_ERROR = int(Flag.DRIVER_ERROR)


def _tuple_getter(names: Sequence[str]) -> Getter:
    if not names:
        empty: tuple[float, ...] = ()
        return lambda obj: empty
    if len(names) == 1:
        single = operator.attrgetter(names[0])
        return lambda obj: (single(obj),)
    return operator.attrgetter(*names)  # a tuple for more than one name


def _slot_getters(controller: Controller, keys: Sequence[str],
                  params: Sequence[str]) -> tuple[Getter, Getter] | None:
    slots = _SLOTS.get(type(controller))
    if slots is None or not all(k in slots for k in (*keys, *params)):
        return None
    return (_tuple_getter([slots[k] for k in keys]), _tuple_getter([slots[p] for p in params]))


def _generic_getters(keys: Sequence[str], params: Sequence[str]) -> tuple[Getter, Getter]:
    def components(controller: object) -> tuple[float, ...]:
        values = controller.components()  # type: ignore[attr-defined]
        return tuple(float(values.get(k, math.nan)) for k in keys)

    def estimates(controller: object) -> tuple[float, ...]:
        values = controller.params()  # type: ignore[attr-defined]
        return tuple(float(values.get(p, math.nan)) for p in params)

    return components, estimates


class CycleRecorder:
    """Fill one ring row per control cycle from the cycle's objects (see module docstring)."""

    __slots__ = ("_axis_code", "_axis_state", "_buffer", "_components", "_controller",
                 "_driver_errors", "_estimates", "_nan_components", "_pack", "_ring",
                 "_row_bytes", "_slots", "_valve_code", "_valve_state", "direct", "schema")

    def __init__(self, ring: TelemetryRing, controller: Controller) -> None:
        expected = TelemetrySchema.for_controller(controller)
        if expected != ring.schema:
            raise TelemetryError(
                f"the ring's schema does not fit {type(controller).__name__}: ring columns "
                f"{list(ring.schema.names)}, the controller's {list(expected.names)}")
        if ring.schema.columns[:len(BASE_COLUMNS)] != BASE_COLUMNS:
            raise TelemetryError("the ring's schema does not start with the base columns")
        self.schema = ring.schema
        keys = expected.component_keys
        params = expected.param_names
        getters = _slot_getters(controller, keys, params)
        self.direct = getters is not None
        """True when the controller is read from its slots (the cheap path)."""
        self._components, self._estimates = getters or _generic_getters(keys, params)
        self._nan_components = (math.nan,) * len(keys)
        self._controller = controller
        self._ring = ring
        self._buffer = ring.buffer
        self._slots = ring.slots
        self._row_bytes = ring.schema.row_bytes
        self._pack = struct.Struct(f"<{ring.schema.width}d").pack_into
        self._driver_errors = 0
        # the last state seen and its code: an Enum dict lookup costs ~0.2 us, states
        # change rarely, an identity test is nearly free
        self._axis_state: object = None
        self._axis_code = 0
        self._valve_state: object = None
        self._valve_code = 0

    def record(self, tick: Tick, cycle: ControlCycle) -> None:
        """Pack this cycle's row into the ring and publish it (loop thread)."""
        axis = cycle.axis
        controller = self._controller
        now_s = tick.wake_s
        safe = axis.output_safe
        if safe:
            flags = _OUTPUT_SAFE
            components = self._nan_components
        else:
            flags = _SATURATED if controller.saturated else 0
            components = self._components(controller)
        sample = cycle.sample
        if sample is None:
            x_meas_m = math.nan
            age_s = math.inf
        else:
            x_meas_m = sample.position_m
            age_s = now_s - sample.stamp_s
            if sample.ok:
                flags |= _ENCODER_OK
        status = cycle.valve_status
        if status is None:
            valve_code = 0
            spool = math.nan
        else:
            valve_state = status.state
            if valve_state is self._valve_state:
                valve_code = self._valve_code
            else:
                self._valve_state = valve_state
                self._valve_code = valve_code = VALVE_STATE_CODES[valve_state]
            spool = status.spool_actual
            if status.fault is not None or valve_code in _VALVE_FAULT_CODES:
                flags |= _VALVE_FAULT
            elif valve_code == _VALVE_ACTIVE_CODE:
                flags |= _VALVE_ACTIVE
        if tick.overrun_fault:
            flags |= _OVERRUN_FAULT
        if tick.missed_before:
            flags |= _SKIPPED
        if axis.valve_reset_requested:
            flags |= _VALVE_RESET
        errors = cycle.driver_errors
        if errors != self._driver_errors:
            self._driver_errors = errors
            flags |= _DRIVER_ERROR
        state = axis.state
        if state is self._axis_state:
            state_code = self._axis_code
        else:
            self._axis_state = state
            self._axis_code = state_code = STATE_CODES[state]
        ring = self._ring
        head = ring.head
        self._pack(
            self._buffer, (head % self._slots) * self._row_bytes,
            now_s, tick.index, tick.lateness_s, tick.last_exec_s, state_code, flags,
            valve_code, axis.move_index, axis.x_d_m, axis.v_d_m_per_s, axis.a_d_m_per_s2,
            axis.position_m, axis.velocity_m_per_s, x_meas_m, age_s, axis.following_error_m,
            axis.output_u, spool, *components, *self._estimates(controller))
        ring.head = head + 1
