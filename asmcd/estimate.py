"""Position and velocity from quantised, timestamped encoder samples.

The encoder counts 5 um steps; at 100 mm/min and 1 kHz a count arrives every 3 ms,
so the plain difference of two samples is 0 or 5 mm/s -- useless. The estimator is a
critically damped alpha-beta (g-h) tracking filter, i.e. the discrete form of a
second-order tracking observer with both poles at ``exp(-omega T)``::

    predict:  x_p = x^ + dt v^
    correct:  r = x_meas - x_p,  x^ = x_p + alpha r,  v^ = v^ + (beta / dt) r
    theta = exp(-omega dt),  alpha = 1 - theta^2,  beta = (1 - theta)^2

Why this one: it is type 2 (zero steady-state error on a ramp, so the position
estimate interpolates between counts instead of lagging), it has one tuning knob, a
bandwidth ``omega`` with a direct meaning, it accepts any sample interval ``dt`` (the
ND readout delivers at most ~190 samples/s over RS-232, so at 1 kHz most cycles see a
repeated sample), and an update is a dozen float operations. A least-squares window
costs more per cycle and has a fixed delay; a "time since the last count change"
estimator is exact on slow ramps but needs ad-hoc logic at standstill and at
reversals.

Default bandwidth (:func:`default_bandwidth_rad_s`): ``min(100 rad/s, 0.5 / T)``.
At 1 kHz 100 rad/s, a third of the ~300 rad/s oil-column mode: measured on the
hydraulic plant with tuned-1ms, 200 rad/s lets the velocity feedback excite that mode
on the heavier changed plant (mass x3: sine-20mm max error 487 um at 200 rad/s, 211 um
at 100 rad/s; fast-100mm 63 vs 42 um), while gaining only 11-15 % on the nominal plant
(sine 84 vs 94 um, fast 14 vs 17 um).
At 10 Hz 5 rad/s (``theta = 0.61``): the paper's gains in the mm-percent reading have
``K_D Kv ~ 9``, and a velocity loop sampled at 100 ms is unstable for ``K_D Kv > 1``
on a near-raw difference (15 rad/s diverged; 5 rad/s tracks paper-100mm within 74 um).

Samples:

* a sample whose ``stamp_s`` is not later than the last accepted one is *stale*
  (the readout has not delivered a new value, or a NaN stamp): the state is not
  touched and the last estimate is returned; :attr:`VelocityEstimator.stale_count`
  counts them;
* a newer sample with a non-finite position is *invalid*: the filter predicts to
  ``stamp_s`` without correction (coasts at the estimated velocity);
  :attr:`VelocityEstimator.invalid_count` counts them (the supervisor faults the
  axis on a stale or invalid encoder, not the estimator).

Measured on a quantised ramp at 100 mm/min, 5 um counts, default bandwidth, second
half of a 20 s run (:func:`ramp_figures`, asserted in tests/unit/test_estimate.py):
at 1 kHz velocity error RMS 7.8 um/s (0.5 % of the speed), position error max 0.28 um;
at 10 Hz velocity error RMS 1.8 um/s, position error max 0.99 um.
"""

from __future__ import annotations

import math
from typing import Any

from asmcd.errors import ConfigError

MAX_BANDWIDTH_RAD_S = 100.0
"""Upper bound of the default bandwidth (a third of the oil-column mode of the rig)."""
BANDWIDTH_PERIODS = 0.5
"""Default bandwidth at slow rates: this many radians per loop period."""
OPTIONS = ("bandwidth_rad_s",)
"""The keyword options of :class:`VelocityEstimator`."""


def default_bandwidth_rad_s(period_s: float) -> float:
    """``min(MAX_BANDWIDTH_RAD_S, BANDWIDTH_PERIODS / period_s)``."""
    return min(MAX_BANDWIDTH_RAD_S, BANDWIDTH_PERIODS / period_s)


def _positive(key: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(key, f"must be a number, got {value!r}")
    if not (math.isfinite(value) and value > 0.0):
        raise ConfigError(key, f"must be finite and > 0, got {value!r}")
    return float(value)


class VelocityEstimator:
    """Critically damped alpha-beta tracking filter over timestamped position samples."""

    __slots__ = ("_alpha", "_beta_over_dt", "_dt", "_omega", "_position", "_stamp",
                 "_velocity", "bandwidth_rad_s", "invalid_count", "period_s", "resolution_m",
                 "stale_count")

    def __init__(self, period_s: float, resolution_m: float, **options: Any) -> None:
        """``options``: ``bandwidth_rad_s`` (default :func:`default_bandwidth_rad_s`).

        An unknown option or a bad value is a ConfigError naming ``estimator.<key>``, so
        the options can come straight from a configuration table.
        """
        self.period_s = _positive("estimator.period_s", period_s)
        self.resolution_m = _positive("estimator.resolution_m", resolution_m)
        unknown = sorted(set(options) - set(OPTIONS))
        if unknown:
            raise ConfigError(f"estimator.{unknown[0]}", f"unknown option; known: {list(OPTIONS)}")
        bandwidth_rad_s = options.get("bandwidth_rad_s")
        self.bandwidth_rad_s = (default_bandwidth_rad_s(self.period_s) if bandwidth_rad_s is None
                                else _positive("estimator.bandwidth_rad_s", bandwidth_rad_s))
        self._omega = self.bandwidth_rad_s
        self._dt = 0.0
        self._alpha = 1.0
        self._beta_over_dt = 0.0
        self._set_interval(self.period_s)
        self._position = math.nan
        self._velocity = 0.0
        self._stamp = -math.inf
        self.stale_count = 0
        self.invalid_count = 0

    def _set_interval(self, dt: float) -> None:
        theta = math.exp(-self._omega * dt)
        self._dt = dt
        self._alpha = 1.0 - theta * theta
        self._beta_over_dt = (1.0 - theta) * (1.0 - theta) / dt

    def reset(self, position_m: float) -> None:
        """Start at rest at ``position_m``; the next sample (any stamp) initialises the time."""
        if not math.isfinite(position_m):
            raise ConfigError("estimator.position_m", f"must be finite, got {position_m!r}")
        self._position = float(position_m)
        self._velocity = 0.0
        self._stamp = -math.inf

    def update(self, position_m: float, stamp_s: float) -> tuple[float, float]:
        """Fold in one sample; return (position m, velocity m/s) estimated at ``stamp_s``."""
        last = self._stamp
        if not stamp_s > last:
            self.stale_count += 1
            return self._position, self._velocity
        self._stamp = stamp_s
        if last == -math.inf:
            if position_m - position_m == 0.0:
                self._position = position_m
            else:
                self.invalid_count += 1
                self._stamp = last
            return self._position, self._velocity
        dt = stamp_s - last
        if dt != self._dt:
            self._set_interval(dt)
        predicted = self._position + dt * self._velocity
        if position_m - position_m != 0.0:
            self.invalid_count += 1
            self._position = predicted
            return predicted, self._velocity
        residual = position_m - predicted
        self._position = predicted + self._alpha * residual
        self._velocity += self._beta_over_dt * residual
        return self._position, self._velocity

    @property
    def position_m(self) -> float:
        """The last position estimate."""
        return self._position

    @property
    def velocity_m_per_s(self) -> float:
        """The last velocity estimate."""
        return self._velocity


def ramp_figures(period_s: float, speed_m_per_s: float = 1.0 / 600.0,
                 resolution_m: float = 5e-6, duration_s: float = 20.0,
                 bandwidth_rad_s: float | None = None) -> dict[str, float]:
    """Errors of the estimator on a quantised ramp, over the second half of the run.

    Returns ``velocity_rms_m_per_s``, ``velocity_max_m_per_s`` and ``position_max_m``
    (estimate minus the true, unquantised ramp).
    """
    est = VelocityEstimator(period_s, resolution_m, bandwidth_rad_s=bandwidth_rad_s)
    start_m = 0.0501234
    est.reset(round(start_m / resolution_m) * resolution_m)
    steps = round(duration_s / period_s)
    v_sq = 0.0
    v_max = 0.0
    x_max = 0.0
    counted = 0
    for k in range(steps + 1):
        t = k * period_s
        true_m = start_m + speed_m_per_s * t
        x, v = est.update(round(true_m / resolution_m) * resolution_m, t)
        if 2 * k >= steps:
            v_err = v - speed_m_per_s
            v_sq += v_err * v_err
            v_max = max(v_max, abs(v_err))
            x_max = max(x_max, abs(x - true_m))
            counted += 1
    return {"velocity_rms_m_per_s": math.sqrt(v_sq / counted), "velocity_max_m_per_s": v_max,
            "position_max_m": x_max}

