"""Driver interfaces, one per device kind, and the registry that names them.

An :class:`Encoder` yields its latest sample without ever blocking the control
loop; a :class:`Valve` takes one normalised command per cycle and has an explicit
safe state. Both follow python-can's template-method shape: the base class owns
the lifecycle (context manager, idempotent :meth:`close`), the concrete driver
implements a few ``_`` methods.

Drivers are looked up by name: built-ins in :data:`BUILTIN_ENCODERS` /
:data:`BUILTIN_VALVES` as ``"module:Class"`` strings (imported lazily), plus the
entry-point groups ``asmcd.encoders`` and ``asmcd.valves`` for third parties.
"""

from __future__ import annotations

import enum
import importlib
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from importlib.metadata import entry_points
from types import TracebackType
from typing import Any, Self, TypeVar

from drivers.errors import DriverConfigError, DriverError


@dataclass(frozen=True, slots=True)
class EncoderSample:
    """One position reading.

    ``stamp_s`` is the loop-clock time the position was latched (not when it was
    parsed), so its age is ``now_s - stamp_s``. ``seq`` increases by one per new
    reading; a repeated ``seq`` means no new value arrived. ``ok`` is False for a
    reading that must not be used (fault, no value yet); ``status`` says why.
    """

    position_m: float
    stamp_s: float
    seq: int
    ok: bool
    status: str = "ok"


NO_SAMPLE = EncoderSample(position_m=float("nan"), stamp_s=float("-inf"), seq=-1, ok=False,
                          status="no sample yet")


class ValveState(enum.Enum):
    """CiA 408 device states (status-word bits R M H D), plus UNKNOWN before the first status."""

    UNKNOWN = "unknown"
    NOT_READY = "not_ready"
    INIT = "init"
    DISABLED = "disabled"
    HOLD = "hold"
    ACTIVE = "active"
    FAULT_DISABLED = "fault_disabled"
    FAULT_HOLD = "fault_hold"
    FAULT_REACTION = "fault_reaction"

    @property
    def is_fault(self) -> bool:
        return self in (ValveState.FAULT_DISABLED, ValveState.FAULT_HOLD,
                        ValveState.FAULT_REACTION)


@dataclass(frozen=True, slots=True)
class ValveStatus:
    """What the valve last reported, and any fault the driver has seen.

    ``spool_actual`` is normalised like the command (+1 = +100 % spool stroke).
    ``fault`` is None while healthy, else a reason a rig engineer can act on
    ("heartbeat lost for 0.35 s", "EMCY 0x5000 register 0x01", "bus off").
    """

    state: ValveState
    spool_actual: float
    stamp_s: float
    fault: str | None = None


class _Device(ABC):
    """Lifecycle shared by every driver: open once, close idempotently, context manager."""

    _closed: bool = False

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        """Release the device; safe to call more than once."""
        if self._closed:
            return
        self._closed = True
        self._close()

    @abstractmethod
    def _close(self) -> None: ...


class Encoder(_Device):
    """A position sensor read from the control loop.

    :meth:`read` does only non-blocking I/O: it consumes whatever the device has
    sent, starts the next request if one is due, and returns the newest sample.
    """

    @classmethod
    def from_config(cls, mapping: Mapping[str, Any], *, period_s: float | None = None) -> Self:
        """Build from the ``[encoder]`` table (without ``driver``); errors name the key.

        ``period_s`` is the loop period the encoder must feed (checked against the link).
        """
        raise NotImplementedError(f"{cls.__name__} cannot be built from configuration")

    @abstractmethod
    def read(self, now_s: float) -> EncoderSample:
        """Service the link without blocking and return the latest sample."""

    def prefetch(self, now_s: float) -> bool:
        """Switch to requesting on cue and start a reading now (if the link is idle).

        For a polled link much faster than the loop period, the loop calls this a
        short lead before each deadline, so the sample used at the deadline is that
        lead old instead of a whole period. From the first call on, :meth:`read` no
        longer starts requests itself. Returns False if the driver cannot do this
        (the default): it then keeps pipelining.
        """
        return False

    @abstractmethod
    def min_period_s(self) -> float:
        """The shortest loop period the link can feed with a fresh value each cycle."""

    @abstractmethod
    def stats(self) -> dict[str, Any]:
        """Counters for status and telemetry (frames good/bad, timeouts, last error)."""


class Valve(_Device):
    """A servo valve commanded once per cycle with a normalised spool setpoint in [-1, 1]."""

    @classmethod
    def from_config(cls, mapping: Mapping[str, Any]) -> Self:
        """Build from the ``[valve]`` table (without ``driver``); errors name the key."""
        raise NotImplementedError(f"{cls.__name__} cannot be built from configuration")

    @abstractmethod
    def start(self, now_s: float) -> None:
        """Bring the valve from power-up to ACTIVE (blocking, before the loop starts).

        Raises DriverError subclasses with a clear reason when it cannot.
        """

    @abstractmethod
    def command(self, u: float, now_s: float) -> None:
        """Send one setpoint (clamped to [-1, 1]); non-blocking, one frame."""

    @abstractmethod
    def safe(self, now_s: float) -> None:
        """Put the valve in its safe state now (spool centred / HOLD); non-blocking."""

    def reset_fault(self, now_s: float) -> None:
        """Acknowledge a device fault (CiA 408: rising edge of control-word bit 3).

        Non-blocking; the status word shows the outcome on a later poll.
        """
        raise DriverError(f"{type(self).__name__} cannot reset device faults")

    @abstractmethod
    def poll(self, now_s: float) -> ValveStatus:
        """Consume received frames without blocking; supervise timeouts; return status."""

    @abstractmethod
    def stop(self, now_s: float) -> None:
        """Controlled shutdown: safe state, DISABLED, NMT stop (may block briefly)."""

    @abstractmethod
    def stats(self) -> dict[str, Any]:
        """Counters for status and telemetry (frames sent/received, errors, last fault)."""


BUILTIN_ENCODERS: dict[str, str] = {
    "heidenhain-nd": "drivers.heidenhain:HeidenhainNdEncoder",
}
BUILTIN_VALVES: dict[str, str] = {
    "cia408": "drivers.cia408:Cia408Valve",
}

_D = TypeVar("_D", bound=_Device)


def _resolve(kind: str, name: str, builtins: dict[str, str], group: str,
             base: type[_D]) -> type[_D]:
    target = builtins.get(name)
    if target is None:
        for ep in entry_points(group=group):
            if ep.name == name:
                target = ep.value
                break
    if target is None:
        known = sorted(set(builtins) | {ep.name for ep in entry_points(group=group)})
        raise DriverConfigError(f"{kind}.driver", f"unknown driver {name!r}; known: {known}")
    module_name, _, class_name = target.partition(":")
    try:
        cls = getattr(importlib.import_module(module_name), class_name)
    except (ImportError, AttributeError) as err:
        raise DriverError(f"cannot load {kind} driver {name!r} from {target}: {err}") from err
    if not (isinstance(cls, type) and issubclass(cls, base)):
        raise DriverError(f"{target} is not a {base.__name__}")
    return cls


def encoder_class(name: str) -> type[Encoder]:
    """The Encoder class registered as ``name``."""
    return _resolve("encoder", name, BUILTIN_ENCODERS, "asmcd.encoders",
                    Encoder)  # type: ignore[type-abstract]


def valve_class(name: str) -> type[Valve]:
    """The Valve class registered as ``name``."""
    return _resolve("valve", name, BUILTIN_VALVES, "asmcd.valves",
                    Valve)  # type: ignore[type-abstract]
