"""The baseline: PID + velocity/acceleration feed-forward, LinuxCNC ``pid`` semantics.

With the project's error ``e = x - x_d`` (LinuxCNC's ``error = command - feedback``
is ``-e``; the gains keep LinuxCNC's signs)::

    e_db = deadband(e)        0 inside +-deadband_m, shifted toward 0 by it outside
    int  += e_db T            unless the last output was clipped and e_db pushes further
                              into that limit (LinuxCNC: ``error * limit_state <= 0``)
    int   = clip(int, +-max_error_i)                    (when max_error_i > 0)
    u     = bias + ff1 x_d' + ff2 x_d'' - (p_gain e_db + i_gain int + d_gain e')

``e' = x' - x_d'`` uses the velocity estimate (LinuxCNC differences the error; on a
5 um encoder that difference is useless at slow speed). LinuxCNC's ``ff0`` (position
feed-forward) has no use on a valve (a flow command) and is left out; ``ff1`` is
the velocity feed-forward, ``ff2`` the acceleration feed-forward. The integrator
is updated before the output of the same cycle, as in LinuxCNC.
"""

from __future__ import annotations

from collections.abc import Mapping

from asmcd.control.asmc import check_period
from asmcd.control.presets import PidConfig
from asmcd.errors import ConfigError, ControlError


class PidController:
    """PID + FF position controller with deadband, output limit and anti-windup."""

    __slots__ = (
        "_bias", "_d", "_d_gain", "_deadband", "_e", "_ff1", "_ff2", "_ff_a", "_ff_v",
        "_i", "_i_gain", "_integral", "_limit", "_limit_state", "_max_i", "_p", "_p_gain",
        "_u", "_u_unsat", "config", "period_s", "saturated",
    )

    def __init__(self, config: PidConfig, period_s: float) -> None:
        self.period_s = check_period(period_s)
        self.config = config.validate()
        c = self.config
        self._p_gain = c.p_gain
        self._i_gain = c.i_gain
        self._d_gain = c.d_gain
        self._ff1 = c.ff1
        self._ff2 = c.ff2
        self._bias = c.bias
        self._deadband = c.deadband_m
        self._max_i = c.max_error_i
        self._limit = c.output_limit
        self._integral = 0.0
        self._limit_state = 0
        self.saturated = False
        self._e = self._p = self._i = self._d = self._ff_v = self._ff_a = 0.0
        self._u = self._u_unsat = 0.0

    def update(self, x_d_m: float, v_d_m_per_s: float, a_d_m_per_s2: float,
               position_m: float, velocity_m_per_s: float) -> float:
        """One control cycle; returns the clipped command ``u``."""
        e = position_m - x_d_m
        db = self._deadband
        if e > db:
            e_db = e - db
        elif e < -db:
            e_db = e + db
        else:
            e_db = 0.0
        if e_db * self._limit_state >= 0.0:
            integral = self._integral + e_db * self.period_s
            max_i = self._max_i
            if max_i > 0.0:
                integral = max_i if integral > max_i else (-max_i if integral < -max_i
                                                           else integral)
            self._integral = integral
        p = -self._p_gain * e_db
        i = -self._i_gain * self._integral
        d = -self._d_gain * (velocity_m_per_s - v_d_m_per_s)
        ff_v = self._ff1 * v_d_m_per_s
        ff_a = self._ff2 * a_d_m_per_s2
        u_unsat = self._bias + ff_v + ff_a + p + i + d
        if (u_unsat - u_unsat) + (e - e) != 0.0:
            raise ControlError(
                f"PID command is not finite (u={u_unsat!r}) from x_d={x_d_m!r}, "
                f"v_d={v_d_m_per_s!r}, a_d={a_d_m_per_s2!r}, x={position_m!r}, "
                f"v={velocity_m_per_s!r}")
        limit = self._limit
        if u_unsat > limit:
            u = limit
            self._limit_state = 1
        elif u_unsat < -limit:
            u = -limit
            self._limit_state = -1
        else:
            u = u_unsat
            self._limit_state = 0
        self.saturated = self._limit_state != 0
        self._e = e
        self._p = p
        self._i = i
        self._d = d
        self._ff_v = ff_v
        self._ff_a = ff_a
        self._u = u
        self._u_unsat = u_unsat
        return u

    def reset(self) -> None:
        """Clear the integrator, the limit state and the last output."""
        self._integral = 0.0
        self._limit_state = 0
        self.saturated = False
        self._e = self._p = self._i = self._d = self._ff_v = self._ff_a = 0.0
        self._u = self._u_unsat = 0.0

    def components(self) -> dict[str, float]:
        """Telemetry of the last update: e, p, i, d, ff_v, ff_a (contributions to u), u, u_unsat."""
        return {"e": self._e, "p": self._p, "i": self._i, "d": self._d, "ff_v": self._ff_v,
                "ff_a": self._ff_a, "u": self._u, "u_unsat": self._u_unsat}

    def params(self) -> dict[str, float]:
        """No adaptive estimates."""
        return {}

    def set_params(self, values: Mapping[str, float]) -> None:
        """Accepts only an empty mapping (the PID has nothing to restore)."""
        for name in values:
            raise ConfigError(f"params.{name}", "the PID controller has no adaptive estimates")

    def reset_params(self) -> None:
        """Nothing to reset: the PID has no adaptive estimates."""
