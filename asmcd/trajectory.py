"""Reference trajectories: rest-to-rest moves, programs of moves, a ramped sine.

The controller tracks ``x_d(t)`` and needs its first two derivatives (eq. 6 uses
``x_d'``, the control law of eq. 5 ``x_d''``), so every reference here yields
position, velocity and acceleration at any time ``t_s`` (seconds from the start of
the reference; time is passed in, never read). Before ``t = 0`` a reference holds
its start position; after its end it holds its final position with zero velocity
and acceleration.

* :class:`Move` is one rest-to-rest motion to an absolute target, given either a
  duration or an average speed, followed by an optional dwell. Profiles:

  - ``"cubic"`` -- eq. 10, ``x_d = x0 + x1 t + x2 t^2 + x3 t^3`` with ``x(0) = x0``,
    ``x(tf) = xf``, ``v(0) = v(tf) = 0``; so ``x1 = 0``, ``x2 = 3 D / tf^2``,
    ``x3 = -2 D / tf^3`` (``D = xf - x0``) and the peak velocity, at ``tf / 2``, is
    1.5 x the mean. The acceleration steps at both ends (``6 D / tf^2``).
  - ``"quintic"`` -- also zero acceleration at both ends; peak velocity 1.875 x the
    mean, acceleration continuous everywhere.

* :class:`Program` chains moves from a start position; a move of zero length is a
  dwell. Each move *with its dwell* is one segment for per-move metrics
  (:meth:`Program.segment_index`).
* :class:`SineReference` is ``center + amplitude * r(t) * sin(2 pi f t)`` whose
  envelope ``r`` rises from 0 to 1 over ``ramp_s`` and falls back to 0 over the
  last ``ramp_s`` along the smoothstep ``10 s^3 - 15 s^4 + 6 s^5``. ``r``, ``r'``
  and ``r''`` vanish where the envelope meets 0 or 1, so position, velocity and
  acceleration are continuous at the start, at both envelope corners and at the
  end, where the reference comes to rest at ``center_m``.

``sample`` is on the control loop's hot path: a ``bisect`` over precomputed segment
start times and a few multiplications; it allocates nothing but the returned tuple.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass
from typing import Protocol

from asmcd.errors import ConfigError
from asmcd.tables import Table

PROFILES = ("cubic", "quintic")
"""Names accepted by :attr:`Move.profile`."""

Sample = tuple[float, float, float]
"""(position_m, velocity_m_per_s, acceleration_m_per_s2)."""


class Reference(Protocol):
    """What the runner and the loop need from any reference trajectory."""

    @property
    def start_position_m(self) -> float:
        """Where the reference starts (and holds before ``t = 0``)."""
        ...

    @property
    def final_position_m(self) -> float:
        """Where the reference ends (and holds after :attr:`duration_s`)."""
        ...

    @property
    def duration_s(self) -> float:
        """Total length, dwells included."""
        ...

    @property
    def segment_end_times_s(self) -> tuple[float, ...]:
        """End time of each segment (a move with its dwell); the last is ``duration_s``."""
        ...

    @property
    def segment_targets_m(self) -> tuple[float, ...]:
        """Target position of each segment (for reports)."""
        ...

    def sample(self, t_s: float) -> Sample:
        """Position, velocity and acceleration of the reference at ``t_s``."""
        ...

    def segment_index(self, t_s: float) -> int:
        """Index of the segment active at ``t_s`` (clamped to the first and last)."""
        ...


def _finite(key: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(key, f"must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(key, f"must be finite, got {value!r}")
    return float(value)


@dataclass(frozen=True, slots=True)
class Move:
    """A rest-to-rest motion to ``to_m``, then ``dwell_s`` at rest.

    Exactly one of ``duration_s`` (> 0) and ``average_speed_m_per_s`` (> 0) says how
    fast. Errors name the field (a :class:`Program` prefixes ``moves[i].``).
    """

    to_m: float
    duration_s: float | None = None
    average_speed_m_per_s: float | None = None
    profile: str = "cubic"
    dwell_s: float = 0.0

    def __post_init__(self) -> None:
        _finite("to_m", self.to_m)
        if self.duration_s is not None and self.average_speed_m_per_s is not None:
            raise ConfigError("average_speed_m_per_s", "give either duration_s or "
                                                       "average_speed_m_per_s, not both")
        if self.duration_s is None and self.average_speed_m_per_s is None:
            raise ConfigError("", "give one of duration_s and average_speed_m_per_s")
        if self.duration_s is not None and _finite("duration_s", self.duration_s) <= 0.0:
            raise ConfigError("duration_s", f"must be > 0, got {self.duration_s!r}")
        if (self.average_speed_m_per_s is not None
                and _finite("average_speed_m_per_s", self.average_speed_m_per_s) <= 0.0):
            raise ConfigError("average_speed_m_per_s",
                              f"must be > 0, got {self.average_speed_m_per_s!r}")
        if self.profile not in PROFILES:
            raise ConfigError("profile", f"must be one of {', '.join(PROFILES)}, "
                                         f"got {self.profile!r}")
        if _finite("dwell_s", self.dwell_s) < 0.0:
            raise ConfigError("dwell_s", f"must be >= 0, got {self.dwell_s!r}")

    def motion_duration_s(self, from_m: float) -> float:
        """Time the motion from ``from_m`` takes (0 for a zero-length move by speed)."""
        if self.duration_s is not None:
            return float(self.duration_s)
        assert self.average_speed_m_per_s is not None
        return abs(self.to_m - from_m) / self.average_speed_m_per_s


def read_move(table: Table) -> Move:
    """One ``[[moves]]`` table (scenarios, ``asmcd program`` files); errors name the key."""
    to_m = table.number("to_m")
    duration_s = table.number("duration_s") if "duration_s" in table else None
    speed = (table.number("average_speed_m_per_s")
             if "average_speed_m_per_s" in table else None)
    profile = table.text("profile", "cubic")
    dwell_s = table.number("dwell_s", 0.0)
    table.finish()
    try:
        return Move(to_m=to_m, duration_s=duration_s, average_speed_m_per_s=speed,
                    profile=profile, dwell_s=dwell_s)
    except ConfigError as err:
        key = f"{table.path}.{err.key}" if err.key else table.path
        raise ConfigError(key, err.reason) from err


@dataclass(frozen=True, slots=True)
class _Motion:
    """One polynomial motion: ``x = x0 + D s(tau)``, ``tau = (t - t0) / T``."""

    t0_s: float
    t1_s: float
    inv_duration_per_s: float
    from_m: float
    distance_m: float
    velocity_scale_m_per_s: float      # D / T
    accel_scale_m_per_s2: float        # D / T^2
    quintic: bool
    end: Sample


class Program:
    """A sequence of :class:`Move` from ``start_position_m``; see the module docstring.

    Segment ``i`` (for :meth:`segment_index`) is move ``i`` followed by its dwell.
    """

    __slots__ = ("_before", "_duration_s", "_ends_s", "_final_m", "_motions", "_moves",
                 "_start_m", "_starts_s", "_targets_m")

    def __init__(self, start_position_m: float, moves: tuple[Move, ...] | list[Move]) -> None:
        self._start_m = _finite("start_position_m", start_position_m)
        if not moves:
            raise ConfigError("moves", "at least one move is needed")
        self._moves = tuple(moves)
        motions: list[_Motion] = []
        ends: list[float] = []
        t_s = 0.0
        position_m = self._start_m
        for i, move in enumerate(self._moves):
            duration_s = move.motion_duration_s(position_m)
            distance_m = move.to_m - position_m
            if duration_s > 0.0 and distance_m != 0.0:
                if not math.isfinite(duration_s):
                    raise ConfigError(f"moves[{i}].average_speed_m_per_s",
                                      "gives an infinite duration")
                motions.append(_Motion(
                    t0_s=t_s,
                    t1_s=t_s + duration_s,
                    inv_duration_per_s=1.0 / duration_s,
                    from_m=position_m,
                    distance_m=distance_m,
                    velocity_scale_m_per_s=distance_m / duration_s,
                    accel_scale_m_per_s2=distance_m / (duration_s * duration_s),
                    quintic=move.profile == "quintic",
                    end=(move.to_m, 0.0, 0.0),
                ))
            t_s += duration_s + move.dwell_s
            ends.append(t_s)
            position_m = move.to_m
        self._motions = tuple(motions)
        self._starts_s = [m.t0_s for m in motions]
        self._ends_s = tuple(ends)
        self._targets_m = tuple(m.to_m for m in self._moves)
        self._duration_s = t_s
        self._final_m = position_m
        self._before: Sample = (self._start_m, 0.0, 0.0)

    @property
    def moves(self) -> tuple[Move, ...]:
        return self._moves

    @property
    def start_position_m(self) -> float:
        return self._start_m

    @property
    def final_position_m(self) -> float:
        return self._final_m

    @property
    def duration_s(self) -> float:
        return self._duration_s

    @property
    def segment_end_times_s(self) -> tuple[float, ...]:
        return self._ends_s

    @property
    def segment_targets_m(self) -> tuple[float, ...]:
        return self._targets_m

    def segment_index(self, t_s: float) -> int:
        return min(bisect_right(self._ends_s, t_s), len(self._ends_s) - 1)

    def sample(self, t_s: float) -> Sample:
        i = bisect_right(self._starts_s, t_s) - 1
        if i < 0:
            return self._before
        m = self._motions[i]
        if t_s >= m.t1_s:
            return m.end
        tau = (t_s - m.t0_s) * m.inv_duration_per_s
        if m.quintic:
            one_minus = 1.0 - tau
            tau2 = tau * tau
            return (m.from_m + m.distance_m * tau2 * tau * (10.0 + tau * (-15.0 + 6.0 * tau)),
                    m.velocity_scale_m_per_s * 30.0 * tau2 * one_minus * one_minus,
                    m.accel_scale_m_per_s2 * 60.0 * tau * one_minus * (1.0 - 2.0 * tau))
        return (m.from_m + m.distance_m * tau * tau * (3.0 - 2.0 * tau),
                m.velocity_scale_m_per_s * 6.0 * tau * (1.0 - tau),
                m.accel_scale_m_per_s2 * (6.0 - 12.0 * tau))


class SineReference:
    """``center + amplitude r(t) sin(2 pi f t)`` with a smooth envelope; see the module doc.

    ``ramp_s`` defaults to one period of the sine; ``2 ramp_s`` must fit in
    ``duration_s``. The whole reference is one segment.
    """

    __slots__ = ("_amplitude_m", "_center_m", "_duration_s", "_end", "_inv_ramp_per_s",
                 "_omega_rad_per_s", "_ramp_s", "frequency_hz")

    def __init__(self, center_m: float, amplitude_m: float, frequency_hz: float,
                 duration_s: float, ramp_s: float | None = None) -> None:
        self._center_m = _finite("center_m", center_m)
        self._amplitude_m = _finite("amplitude_m", amplitude_m)
        if self._amplitude_m < 0.0:
            raise ConfigError("amplitude_m", f"must be >= 0, got {amplitude_m!r}")
        self.frequency_hz = _finite("frequency_hz", frequency_hz)
        if self.frequency_hz <= 0.0:
            raise ConfigError("frequency_hz", f"must be > 0, got {frequency_hz!r}")
        self._duration_s = _finite("duration_s", duration_s)
        if self._duration_s <= 0.0:
            raise ConfigError("duration_s", f"must be > 0, got {duration_s!r}")
        ramp = 1.0 / self.frequency_hz if ramp_s is None else _finite("ramp_s", ramp_s)
        if ramp <= 0.0:
            raise ConfigError("ramp_s", f"must be > 0, got {ramp_s!r}")
        if 2.0 * ramp > self._duration_s:
            raise ConfigError("ramp_s", f"ramp in and out (2 x {ramp!r} s) must fit in "
                                        f"duration_s = {self._duration_s!r} s")
        self._ramp_s = ramp
        self._inv_ramp_per_s = 1.0 / ramp
        self._omega_rad_per_s = 2.0 * math.pi * self.frequency_hz
        self._end: Sample = (self._center_m, 0.0, 0.0)

    @property
    def center_m(self) -> float:
        return self._center_m

    @property
    def amplitude_m(self) -> float:
        return self._amplitude_m

    @property
    def ramp_s(self) -> float:
        return self._ramp_s

    @property
    def start_position_m(self) -> float:
        return self._center_m

    @property
    def final_position_m(self) -> float:
        return self._center_m

    @property
    def duration_s(self) -> float:
        return self._duration_s

    @property
    def segment_end_times_s(self) -> tuple[float, ...]:
        return (self._duration_s,)

    @property
    def segment_targets_m(self) -> tuple[float, ...]:
        return (self._center_m,)

    def segment_index(self, t_s: float) -> int:
        return 0

    def sample(self, t_s: float) -> Sample:
        if t_s <= 0.0 or t_s >= self._duration_s:
            return self._end
        # envelope r and its time derivatives r', r'' (smoothstep, mirrored at the end)
        if t_s < self._ramp_s:
            s = t_s * self._inv_ramp_per_s
            sign = 1.0
        elif t_s > self._duration_s - self._ramp_s:
            s = (self._duration_s - t_s) * self._inv_ramp_per_s
            sign = -1.0
        else:
            s = 1.0
            sign = 0.0
        if sign == 0.0:
            r, dr, ddr = 1.0, 0.0, 0.0
        else:
            one_minus = 1.0 - s
            r = s * s * s * (10.0 + s * (-15.0 + 6.0 * s))
            dr = sign * 30.0 * s * s * one_minus * one_minus * self._inv_ramp_per_s
            ddr = (60.0 * s * one_minus * (1.0 - 2.0 * s)
                   * self._inv_ramp_per_s * self._inv_ramp_per_s)
        w = self._omega_rad_per_s
        sin_wt = math.sin(w * t_s)
        cos_wt = math.cos(w * t_s)
        a = self._amplitude_m
        return (self._center_m + a * r * sin_wt,
                a * (dr * sin_wt + r * w * cos_wt),
                a * (ddr * sin_wt + 2.0 * dr * w * cos_wt - r * w * w * sin_wt))
