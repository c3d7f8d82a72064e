"""The telemetry schema: the ordered columns of one per-cycle record, with units.

Every column is a little-endian float64 (``<f8``): one dtype keeps the file a plain
2-D array (``np.frombuffer(...).reshape(-1, width)``) and float64 holds the small
integer codes (``state``, ``flags``, ``tick``...) exactly (all below 2**53).

The columns are fixed (:data:`BASE_COLUMNS`: time, timing, state, reference, estimate,
measurement, error, command) followed by the controller's own: its transient
components of the last update (the ASMC's ``s``, ``u_unsat``, ``eta``, ``Y p^``,
``K_D s``; the PID's contributions) and one ``p_<name>`` column per adaptive estimate
(``p_m_hat``...). :meth:`TelemetrySchema.for_controller` builds it once at start from
the controller's ``components()`` and ``params()`` names; the file header carries it
(:meth:`TelemetrySchema.as_json`), so a reader never needs this module.

Controller components are NaN in cycles where the controller did not run (the
output was the safe state); the adaptive estimates are always recorded.
"""

from __future__ import annotations

import enum
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from asmcd.axis import AxisState
from asmcd.errors import AsmcdError
from drivers.base import ValveState

if TYPE_CHECKING:
    from asmcd.control import Controller

DTYPE = "<f8"
"""The dtype of every column (little-endian float64)."""

ITEM_BYTES = 8


class TelemetryError(AsmcdError):
    """Telemetry cannot be set up as asked (schema mismatch, bad run id...)."""


class Flag(enum.IntFlag):
    """Bits of the ``flags`` column."""

    OUTPUT_SAFE = 1
    """The valve got its safe state this cycle (not a controller command)."""
    SATURATED = 2
    """The controller's output was clipped to its limit (only when not safe)."""
    ENCODER_OK = 4
    """The encoder sample was valid (``EncoderSample.ok``)."""
    VALVE_FAULT = 8
    """The valve reported a fault state or the driver a fault reason."""
    OVERRUN_FAULT = 16
    """The loop's overrun streak reached its fault threshold."""
    SKIPPED = 32
    """Ticks were skipped before this one (the previous cycle overran)."""
    VALVE_RESET = 64
    """The axis asked the valve to acknowledge a fault this cycle."""
    VALVE_ACTIVE = 128
    """The valve reported ACTIVE."""
    DRIVER_ERROR = 256
    """A driver call raised during this cycle (``ControlCycle.driver_errors`` grew)."""


STATE_CODES: Mapping[AxisState, int] = {state: code for code, state in enumerate(AxisState)}
"""Axis state -> ``state`` column code (declaration order of :class:`AxisState`)."""

VALVE_STATE_CODES: Mapping[ValveState, int] = {
    state: code for code, state in enumerate(ValveState)}
"""Valve state -> ``valve_state`` column code (declaration order of :class:`ValveState`)."""


@dataclass(frozen=True, slots=True)
class Column:
    """One column: its name (unit suffix where it has one), unit and meaning."""

    name: str
    unit: str
    description: str

    def as_json(self) -> dict[str, str]:
        return {"name": self.name, "unit": self.unit, "description": self.description}


BASE_COLUMNS: tuple[Column, ...] = (
    Column("t_s", "s", "loop-clock time of the cycle (the tick's wake-up time)"),
    Column("tick", "1", "loop tick index (counts skipped ticks: a jump > 1 is an overrun)"),
    Column("lateness_s", "s", "wake-up lateness behind the absolute deadline"),
    Column("prev_exec_s", "s", "execution time of the PREVIOUS cycle's body (this one's is "
                               "measured after the record is written)"),
    Column("state", "code", "axis state, codes in header 'codes.state'"),
    Column("flags", "bits", "bit field, bits in header 'codes.flags'"),
    Column("valve_state", "code", "valve state, codes in header 'codes.valve_state'"),
    Column("move_index", "1", "index of the move in the running program (-1: none yet)"),
    Column("x_d_m", "m", "desired position x_d (trajectory, eq. 10)"),
    Column("v_d_m_per_s", "m/s", "desired velocity x_d'"),
    Column("a_d_m_per_s2", "m/s^2", "desired acceleration x_d''"),
    Column("x_m", "m", "position estimate at the control instant (controller input)"),
    Column("v_m_per_s", "m/s", "velocity estimate (controller input)"),
    Column("x_meas_m", "m", "raw encoder reading of this cycle (NaN: none)"),
    Column("sample_age_s", "s", "age of the encoder sample: t_s - latch time"),
    Column("e_m", "m", "following error e = x - x_d as the axis last computed it"),
    Column("u", "1", "command sent to the valve, normalised (0 when safe)"),
    Column("spool_actual", "1", "spool position the valve reported, normalised"),
)

_COMPONENT_COLUMNS: Mapping[str, Column] = {
    "s": Column("s_m_per_s", "m/s", "sliding variable s = e' + lambda e (eq. 5-7)"),
    "u_unsat": Column("u_unsat", "1", "controller output before clipping to its limit"),
    "eta": Column("eta", "1", "friction switch eta (1 moving +, 0 moving -, eq. 5)"),
    "yp": Column("yp", "1", "Y p^: the adaptive model part of u (eq. 5)"),
    "kd_s": Column("kd_s", "1", "K_D s: the feedback part of u (eq. 5)"),
    "p": Column("pid_p", "1", "PID proportional contribution to u"),
    "i": Column("pid_i", "1", "PID integral contribution to u"),
    "d": Column("pid_d", "1", "PID derivative contribution to u"),
    "ff_v": Column("ff_v", "1", "velocity feed-forward contribution to u"),
    "ff_a": Column("ff_a", "1", "acceleration feed-forward contribution to u"),
}

_COMPONENTS_RECORDED_ELSEWHERE = frozenset({"e", "u"})
"""Components the base columns already hold (``e_m``, ``u``)."""

_PARAM_UNITS: Mapping[str, tuple[str, str]] = {
    "m_hat": ("s^2/m", "mass estimate m^ (u per m/s^2, eq. 9)"),
    "d_hat": ("s/m", "damping estimate d^ (u per m/s, eq. 9)"),
    "fc_pos_hat": ("1", "Coulomb friction estimate F^c+ (eq. 9)"),
    "fc_neg_hat": ("1", "Coulomb friction estimate F^c- (eq. 9)"),
    "d_asym_hat": ("s/m", "velocity asymmetry estimate d^a (extension)"),
    "offset_hat": ("1", "command offset estimate u^0 (extension)"),
}

_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")


def component_column(key: str) -> Column:
    """The column recording controller component ``key`` (unknown keys: ``c_<key>``)."""
    column = _COMPONENT_COLUMNS.get(key)
    return column if column is not None else Column(f"c_{key}", "", f"controller component {key}")


def param_column(name: str) -> Column:
    """The column recording adaptive estimate ``name``: ``p_<name>``."""
    unit, description = _PARAM_UNITS.get(name, ("", f"adaptive estimate {name}"))
    return Column(f"p_{name}", unit, description)


def recorded_components(controller: Controller) -> tuple[str, ...]:
    """The controller components that get a column, in ``components()`` order."""
    params = controller.params()
    return tuple(key for key in controller.components()
                 if key not in _COMPONENTS_RECORDED_ELSEWHERE and key not in params)


class TelemetrySchema:
    """The ordered columns of a record; immutable, built once at start."""

    __slots__ = ("_index", "columns", "component_keys", "controller", "param_names")

    def __init__(self, columns: Sequence[Column], *, controller: str = "",
                 component_keys: Sequence[str] = (), param_names: Sequence[str] = ()) -> None:
        seen: dict[str, int] = {}
        for i, column in enumerate(columns):
            if not _NAME.match(column.name):
                raise TelemetryError(f"column {i}: {column.name!r} is not an identifier")
            if column.name in seen:
                raise TelemetryError(f"column {column.name!r} appears twice")
            seen[column.name] = i
        if not columns:
            raise TelemetryError("a schema needs at least one column")
        self.columns = tuple(columns)
        self.controller = controller
        self.component_keys = tuple(component_keys)
        self.param_names = tuple(param_names)
        self._index = seen

    @classmethod
    def for_controller(cls, controller: Controller) -> TelemetrySchema:
        """Base columns + the controller's components + one column per adaptive estimate."""
        keys = recorded_components(controller)
        params = tuple(controller.params())
        columns = (*BASE_COLUMNS, *(component_column(k) for k in keys),
                   *(param_column(p) for p in params))
        return cls(columns, controller=type(controller).__name__, component_keys=keys,
                   param_names=params)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.columns)

    @property
    def width(self) -> int:
        """Columns per row."""
        return len(self.columns)

    @property
    def row_bytes(self) -> int:
        return len(self.columns) * ITEM_BYTES

    def index(self, name: str) -> int:
        """The position of column ``name``; KeyError naming the known columns if absent."""
        try:
            return self._index[name]
        except KeyError:
            raise KeyError(f"no telemetry column {name!r}; columns: {list(self._index)}") from None

    def __iter__(self) -> Iterator[Column]:
        return iter(self.columns)

    def __len__(self) -> int:
        return len(self.columns)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, TelemetrySchema) and self.columns == other.columns

    def __hash__(self) -> int:
        return hash(self.columns)

    def __repr__(self) -> str:
        return f"TelemetrySchema({self.controller or '?'}: {', '.join(self.names)})"

    def as_json(self) -> dict[str, Any]:
        """The schema part of the file header (see :mod:`asmcd.telemetry.fileformat`)."""
        return {
            "dtype": DTYPE,
            "columns": [c.as_json() for c in self.columns],
            "controller": self.controller,
            "codes": {
                "state": {s.value: code for s, code in STATE_CODES.items()},
                "valve_state": {s.value: code for s, code in VALVE_STATE_CODES.items()},
                "flags": {f.name.lower(): int(f.value) for f in Flag if f.name},
            },
        }

    @classmethod
    def from_json(cls, header: Mapping[str, Any]) -> TelemetrySchema:
        """The schema a file header describes; TelemetryError naming what is wrong."""
        if header.get("dtype") != DTYPE:
            raise TelemetryError(f"header 'dtype': expected {DTYPE!r}, got {header.get('dtype')!r}")
        raw = header.get("columns")
        if not isinstance(raw, list):
            raise TelemetryError("header 'columns': expected a list")
        columns: list[Column] = []
        for i, entry in enumerate(raw):
            if not (isinstance(entry, dict) and isinstance(entry.get("name"), str)):
                raise TelemetryError(f"header 'columns[{i}]': expected an object with a name")
            columns.append(Column(entry["name"], str(entry.get("unit", "")),
                                  str(entry.get("description", ""))))
        return cls(columns, controller=str(header.get("controller", "")))

