"""Position controllers: the paper's ASMC (eq. 5-9) and a PID + feed-forward baseline.

Both are pure cores: no I/O, no clock; the loop passes in the reference (position,
velocity, acceleration) and the estimated state each cycle, and gets back the
normalised spool command ``u`` in [-1, 1]. Build them with :func:`make_controller`:

>>> ctl = make_controller("asmc", 0.001)                 # nearest tuned preset
>>> u = ctl.update(0.05, 0.0, 0.0, 0.05, 0.0)

A non-finite input or result raises :class:`~asmcd.errors.ControlError`; invalid
gains or unknown override keys raise :class:`~asmcd.errors.ConfigError` naming the
key (``controller.gamma_m``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol

from asmcd.control.asmc import AsmcController, check_period
from asmcd.control.pid import PidController
from asmcd.control.presets import (
    NOMINAL_RIG,
    PAPER_UNIT_READINGS,
    AsmcConfig,
    PidConfig,
    PidRule,
    Preset,
    RigNumbers,
    apply_overrides,
    kind_presets,
    nearest_tuned_preset,
    paper_gains,
    pid_gains,
    rig_numbers,
)
from asmcd.errors import ConfigError

__all__ = [
    "NOMINAL_RIG", "PAPER_UNIT_READINGS", "AsmcConfig", "AsmcController", "Controller",
    "PidConfig", "PidController", "PidRule", "Preset", "RigNumbers", "make_controller",
    "paper_gains", "pid_gains", "preset_names", "resolve_preset", "rig_numbers",
]

KINDS = ("asmc", "pid")


class Controller(Protocol):
    """What the loop, the runner and the daemon call on any controller."""

    period_s: float
    saturated: bool
    """The last output was clipped to the output limit."""

    def update(self, x_d_m: float, v_d_m_per_s: float, a_d_m_per_s2: float,
               position_m: float, velocity_m_per_s: float) -> float:
        """One cycle: the command ``u`` for the reference and the estimated state."""
        ...

    def reset(self) -> None:
        """Clear transient state (integrators, last output); adaptive estimates are kept."""
        ...

    def components(self) -> dict[str, float]:
        """Telemetry of the last update (built only when asked)."""
        ...

    def params(self) -> dict[str, float]:
        """Adaptive estimates by name (the PID: empty)."""
        ...

    def set_params(self, values: Mapping[str, float]) -> None:
        """Restore persisted estimates."""
        ...

    def reset_params(self) -> None:
        """Back to the preset's initial estimates."""
        ...


def preset_names(kind: str) -> list[str]:
    """The preset names of a controller kind, sorted."""
    return sorted(kind_presets(kind))


def resolve_preset(kind: str, period_s: float, preset: str | None = None) -> Preset:
    """The preset ``make_controller`` would use (``None``: the nearest tuned one)."""
    period_s = check_period(period_s)
    presets = kind_presets(kind)
    name = nearest_tuned_preset(kind, period_s) if preset is None else preset
    try:
        return presets[name]
    except KeyError:
        raise ConfigError("controller.preset", f"unknown {kind} preset {name!r}; known: "
                                               f"{sorted(presets)}") from None


def make_controller(kind: str, period_s: float, preset: str | None = None,
                    overrides: Mapping[str, Any] | None = None) -> Controller:
    """Build a controller of ``kind`` ("asmc" | "pid") for a loop of ``period_s``.

    ``preset=None`` picks the ``tuned-*`` preset nearest ``period_s`` in log-distance
    (a tie goes to the slower preset); ``overrides`` replace any configuration key of
    the kind (:class:`AsmcConfig` / :class:`PidConfig` field names).
    """
    chosen = resolve_preset(kind, period_s, preset)
    if kind == "asmc":
        asmc_config = apply_overrides(AsmcConfig(**chosen.values), overrides)
        return AsmcController(asmc_config, period_s)
    pid_config = apply_overrides(PidConfig(**chosen.values), overrides)
    return PidController(pid_config, period_s)
