"""The adaptive sliding-mode controller (ASMC) of the paper, eq. 5-9.

Consistent form (paper-notes.md; Slotine & Li 1987), errors and the sliding
variable first::

    e = x - x_d,   s = e' + lambda e                         (the paper's E)
    x_r' = x_d' - lambda e,   x_r'' = x_d'' - lambda e'       (eq. 6)
    u = m^ x_r'' + d^ x_r' + F^c+ eta - F^c- (1 - eta) - K_D s  (eq. 5)
      = Y p^ - K_D s,   Y = [x_r'', x_r', eta, -(1 - eta)]
    p^' = -Gamma Y^T s                                         (eq. 9)

On the model ``m x'' + d x' + F_c+ eta - F_c- (1 - eta) = u`` this gives
``m s' + (K_D + d) s = Y p~`` (eq. 7) and, with ``V = 1/2 m s^2 + 1/2 p~^T
Gamma^-1 p~`` (eq. 8), ``V' = -(K_D + d) s^2 <= 0``.

eta convention: ``eta = 1`` when moving positive, ``0`` when moving negative, ``1/2``
at exactly zero velocity (or ``(1 + sat(w / Phi)) / 2`` with a boundary layer);
``F^c+`` and ``F^c-`` are non-negative magnitudes. Which velocity ``w`` decides it is
:attr:`AsmcConfig.eta_source` (default: the desired velocity ``x_d'``).

Discretisation (period ``T``): explicit forward Euler. Cycle ``k`` computes ``Y_k``
and ``s_k`` from the samples, outputs ``u_k = Y_k p^_k - K_D s_k`` (clipped to the
output limit) with the estimates of the previous cycle, then steps
``p^_(k+1) = proj(p^_k - T Gamma Y_k^T s_k)`` (projection = clipping to the box of
each estimate, exact for a diagonal Gamma) unless the output was clipped in this cycle
(``freeze_on_saturation``) or ``|s_k|`` is inside the adaptation dead zone.

Extensions (switchable, off by default; see :class:`AsmcConfig`): ``velocity_asymmetry``
appends ``sigma x_r'`` to Y (``sigma = 2 eta - 1``), ``rest_offset`` appends
``1 - |sigma|``; both adapt by the same law.

Hot path: :meth:`AsmcController.update` is plain float arithmetic on slot
attributes: no allocation beyond the float results, no logging.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from asmcd.control.presets import AsmcConfig
from asmcd.errors import ConfigError, ControlError

_ETA_MODES = {"desired": 0, "reference": 1, "measured": 2}


def check_period(period_s: float) -> float:
    """The loop period as a float; non-finite or non-positive is a ConfigError."""
    if isinstance(period_s, bool) or not isinstance(period_s, int | float):
        raise ConfigError("controller.period_s", f"must be a number, got {period_s!r}")
    if not (math.isfinite(period_s) and period_s > 0.0):
        raise ConfigError("controller.period_s", f"must be finite and > 0, got {period_s!r}")
    return float(period_s)


class AsmcController:
    """Slotine-Li adaptive PD with friction compensation (eq. 5-9) on one axis."""

    __slots__ = (
        "_asym", "_d", "_da", "_dead_zone", "_desired", "_e", "_eta", "_eta_mode", "_fn",
        "_fp", "_freeze", "_g_d", "_g_da", "_g_fn", "_g_fp", "_g_m", "_g_u0", "_inv_phi",
        "_k_d", "_kd_s", "_lam", "_limit", "_m", "_offset", "_s", "_u", "_u0", "_u_unsat",
        "_yp", "config", "period_s", "saturated",
    )

    def __init__(self, config: AsmcConfig, period_s: float) -> None:
        self.period_s = check_period(period_s)
        self.config = config.validate()
        c = self.config
        self._k_d = c.k_d
        self._lam = c.lambda_per_s
        self._g_m = c.gamma_m * self.period_s
        self._g_d = c.gamma_d * self.period_s
        self._g_fp = c.gamma_fc_pos * self.period_s
        self._g_fn = c.gamma_fc_neg * self.period_s
        self._g_da = c.gamma_d_asym * self.period_s
        self._g_u0 = c.gamma_offset * self.period_s
        self._asym = c.velocity_asymmetry
        self._offset = c.rest_offset
        self._desired = c.desired_compensation
        self._freeze = c.freeze_on_saturation
        self._dead_zone = c.adapt_dead_zone_m_per_s
        self._eta_mode = _ETA_MODES[c.eta_source]
        self._inv_phi = 1.0 / c.eta_boundary_m_per_s if c.eta_boundary_m_per_s > 0.0 else 0.0
        self._limit = c.output_limit
        self._m = self._d = self._fp = self._fn = self._da = self._u0 = 0.0
        self.reset_params()
        self.saturated = False
        self._e = self._s = self._yp = self._kd_s = self._u = self._u_unsat = 0.0
        self._eta = 0.5

    def update(self, x_d_m: float, v_d_m_per_s: float, a_d_m_per_s2: float,
               position_m: float, velocity_m_per_s: float) -> float:
        """One control cycle: the command ``u`` (eq. 5), then one adaptation step (eq. 9)."""
        lam = self._lam
        e = position_m - x_d_m
        de = velocity_m_per_s - v_d_m_per_s
        s = de + lam * e
        v_r = v_d_m_per_s - lam * e
        if self._desired:
            y_a = a_d_m_per_s2
            y_v = v_d_m_per_s
        else:
            y_a = a_d_m_per_s2 - lam * de
            y_v = v_r
        mode = self._eta_mode
        w = v_d_m_per_s if mode == 0 else (v_r if mode == 1 else velocity_m_per_s)
        if self._inv_phi > 0.0:
            sigma = w * self._inv_phi
            if sigma > 1.0:
                sigma = 1.0
            elif sigma < -1.0:
                sigma = -1.0
        else:
            sigma = 1.0 if w > 0.0 else (-1.0 if w < 0.0 else 0.0)
        eta = 0.5 + 0.5 * sigma
        yp = self._m * y_a + self._d * y_v + self._fp * eta - self._fn * (1.0 - eta)
        if self._asym:
            yp += self._da * sigma * y_v
        rest = 1.0 - (sigma if sigma >= 0.0 else -sigma)
        if self._offset:
            yp += self._u0 * rest
        kd_s = self._k_d * s
        u_unsat = yp - kd_s
        if u_unsat - u_unsat != 0.0:
            raise ControlError(
                f"ASMC command is not finite (u={u_unsat!r}) from x_d={x_d_m!r}, "
                f"v_d={v_d_m_per_s!r}, a_d={a_d_m_per_s2!r}, x={position_m!r}, "
                f"v={velocity_m_per_s!r}")
        limit = self._limit
        if u_unsat > limit:
            u = limit
            saturated = True
        elif u_unsat < -limit:
            u = -limit
            saturated = True
        else:
            u = u_unsat
            saturated = False
        self.saturated = saturated
        self._e = e
        self._s = s
        self._eta = eta
        self._yp = yp
        self._kd_s = kd_s
        self._u = u
        self._u_unsat = u_unsat
        if saturated and self._freeze:
            return u
        dz = self._dead_zone
        if s > dz:
            s_a = s - dz
        elif s < -dz:
            s_a = s + dz
        else:
            return u
        c = self.config
        m = self._m - self._g_m * y_a * s_a
        self._m = c.m_hat_min if m < c.m_hat_min else (c.m_hat_max if m > c.m_hat_max else m)
        d = self._d - self._g_d * y_v * s_a
        self._d = c.d_hat_min if d < c.d_hat_min else (c.d_hat_max if d > c.d_hat_max else d)
        lo = c.fc_hat_min
        hi = c.fc_hat_max
        fp = self._fp - self._g_fp * eta * s_a
        self._fp = lo if fp < lo else (hi if fp > hi else fp)
        fn = self._fn + self._g_fn * (1.0 - eta) * s_a
        self._fn = lo if fn < lo else (hi if fn > hi else fn)
        if self._asym:
            bound = c.d_asym_hat_limit
            da = self._da - self._g_da * sigma * y_v * s_a
            self._da = -bound if da < -bound else (bound if da > bound else da)
        if self._offset:
            bound = c.offset_hat_limit
            u0 = self._u0 - self._g_u0 * rest * s_a
            self._u0 = -bound if u0 < -bound else (bound if u0 > bound else u0)
        return u

    def reset(self) -> None:
        """Clear the transient state (last output, saturation); the estimates are kept."""
        self.saturated = False
        self._e = self._s = self._yp = self._kd_s = self._u = self._u_unsat = 0.0
        self._eta = 0.5

    def components(self) -> dict[str, float]:
        """Telemetry of the last update: e, s, eta, yp (Y p^), kd_s (K_D s), u, u_unsat, p^."""
        return {"e": self._e, "s": self._s, "eta": self._eta, "yp": self._yp,
                "kd_s": self._kd_s, "u": self._u, "u_unsat": self._u_unsat, **self.params()}

    def params(self) -> dict[str, float]:
        """The adaptive estimates by name (the extensions' only when switched on)."""
        values = {"m_hat": self._m, "d_hat": self._d, "fc_pos_hat": self._fp,
                  "fc_neg_hat": self._fn}
        if self._asym:
            values["d_asym_hat"] = self._da
        if self._offset:
            values["offset_hat"] = self._u0
        return values

    def set_params(self, values: Mapping[str, float]) -> None:
        """Restore persisted estimates (any subset); each must be finite and in its box."""
        bounds = self._bounds()
        checked: dict[str, float] = {}
        for name, value in values.items():
            key = f"params.{name}"
            if name not in bounds:
                raise ConfigError(key, f"unknown estimate; known: {sorted(bounds)}")
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(key, f"must be a number, got {value!r}")
            low, high = bounds[name]
            if not (math.isfinite(value) and low <= value <= high):
                raise ConfigError(key, f"must be finite and in [{low!r}, {high!r}], got {value!r}")
            checked[name] = float(value)
        for name, value in checked.items():
            setattr(self, _PARAM_SLOTS[name], value)

    def reset_params(self) -> None:
        """Back to the preset's initial estimates."""
        c = self.config
        self._m = c.m_hat_init
        self._d = c.d_hat_init
        self._fp = c.fc_pos_hat_init
        self._fn = c.fc_neg_hat_init
        self._da = c.d_asym_hat_init if self._asym else 0.0
        self._u0 = c.offset_hat_init if self._offset else 0.0

    def _bounds(self) -> dict[str, tuple[float, float]]:
        c = self.config
        bounds = {"m_hat": (c.m_hat_min, c.m_hat_max), "d_hat": (c.d_hat_min, c.d_hat_max),
                  "fc_pos_hat": (c.fc_hat_min, c.fc_hat_max),
                  "fc_neg_hat": (c.fc_hat_min, c.fc_hat_max)}
        if self._asym:
            bounds["d_asym_hat"] = (-c.d_asym_hat_limit, c.d_asym_hat_limit)
        if self._offset:
            bounds["offset_hat"] = (-c.offset_hat_limit, c.offset_hat_limit)
        return bounds


_PARAM_SLOTS = {"m_hat": "_m", "d_hat": "_d", "fc_pos_hat": "_fp", "fc_neg_hat": "_fn",
                "d_asym_hat": "_da", "offset_hat": "_u0"}
