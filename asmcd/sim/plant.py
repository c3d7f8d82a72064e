"""The plant interface, the encoder model, and the paper's plant (eq. 1-4).

:class:`Plant` is what the experiment runner, the simulated rig and the device
emulators call. Two models implement it: ``"paper"`` (:class:`PaperPlant`, here:
the force-input model of eq. 1-4, integrated in closed form) and ``"hydraulic"``
(:class:`asmcd.sim.hydraulic.HydraulicPlant`, the valve-controlled cylinder).
:func:`make_plant` builds either by name. Sign convention: positive ``u`` extends
the rod, x increases; x = 0 is the rod fully retracted.
"""

from __future__ import annotations

import math
from typing import Any, Protocol, runtime_checkable

import numpy as np

from asmcd.errors import ConfigError, SimulationError
from asmcd.sim.params import EncoderParams, RigParams

__all__ = ["PLANT_MODELS", "EncoderModel", "PaperPlant", "Plant", "make_plant"]

PLANT_MODELS = ("hydraulic", "paper")


@runtime_checkable
class Plant(Protocol):
    """A simulated cylinder advanced in steps of piecewise-constant input (ZOH)."""

    def reset(self, position_m: float) -> None:
        """At rest at ``position_m``, pressures at their holding equilibrium, spool centred."""
        ...

    def advance(self, u: float, duration_s: float) -> None:
        """Hold input ``u`` over ``duration_s`` seconds."""
        ...

    @property
    def position_m(self) -> float:
        """True rod position."""
        ...

    @property
    def velocity_m_per_s(self) -> float:
        """True rod velocity."""
        ...

    @property
    def spool_position(self) -> float:
        """Valve spool, normalised (+1 = +100 %); nan for a plant without a valve."""
        ...

    def measured_position_m(self) -> float:
        """What the encoder reads now (quantised, plus seeded count noise)."""
        ...

    def telemetry(self) -> dict[str, float]:
        """Internal signals by name (pressures, spool, friction force...); not for the hot path."""
        ...


class EncoderModel:
    """Quantisation to ``resolution_m`` (round to nearest count) plus optional count noise.

    The noise is an integer drawn uniformly from [-noise_counts, noise_counts] per
    reading, from a ``numpy`` generator seeded with ``seed`` (re-seeded by
    :meth:`reset`), drawn in blocks so one reading costs no generator call.
    """

    _BLOCK = 4096

    def __init__(self, params: EncoderParams, seed: int = 0) -> None:
        self.resolution_m = params.resolution_m
        self.noise_counts = params.noise_counts
        self._seed = seed
        self._noise: list[int] = []
        self._next = 0
        self._rng = np.random.default_rng(seed)

    def reset(self) -> None:
        self._rng = np.random.default_rng(self._seed)
        self._noise = []
        self._next = 0

    def read(self, position_m: float) -> float:
        counts = math.floor(position_m / self.resolution_m + 0.5)
        if self.noise_counts:
            if self._next >= len(self._noise):
                n = self.noise_counts
                self._noise = self._rng.integers(-n, n + 1, size=self._BLOCK).tolist()
                self._next = 0
            counts += self._noise[self._next]
            self._next += 1
        return counts * self.resolution_m


class PaperPlant:
    """The paper's plant, eq. 1-4: m_t x'' + d_t x' + f = u, ``u`` a force in newtons.

    m_t = ``cylinder.moving_mass_kg``, d_t = ``friction.viscous_n_s_per_m``. Friction f
    (eq. 3), per direction, Karnopp-style: at rest the rod stays at rest while
    -F_brk- <= u <= F_brk+ (f = u then: no motion, no chattering through v = 0); once
    it moves, f = F_c+ for v > 0 and -F_c- for v < 0, until the velocity comes back
    to zero, where the rod sticks again unless u exceeds the breakaway force of the
    direction it pushes in.

    ``ideal=True`` is the model the Lyapunov derivation assumes:
    m_t x'' + d_t x' + F_c+ eta - F_c- (1 - eta) = u with eta = 1 for x' > 0, else 0,
    no breakaway. Its solution through x' = 0 is the Filippov one: the rod rests
    while -F_c- <= u <= F_c+ (there the right-hand side points towards x' = 0 from
    both sides), which is the Karnopp model with breakaway = Coulomb.

    Between events the equation is linear with constant input, so each ``advance``
    is exact: v(t) = v_inf + (v0 - v_inf) e^(-t/tau), tau = m/d, solved in closed
    form for the instant v reaches 0 (no integration step, no tolerance). The model
    has no end stops and no valve (``spool_position`` is nan).
    """

    model = "paper"

    def __init__(self, params: RigParams, seed: int = 0, *, ideal: bool = False) -> None:
        if not isinstance(ideal, bool):
            raise ConfigError("ideal", f"must be true or false, got {ideal!r}")
        fr = params.friction
        self.params = params
        self.ideal = ideal
        self.mass_kg = params.cylinder.moving_mass_kg
        self.damping_n_s_per_m = fr.viscous_n_s_per_m
        self.coulomb_pos_n = fr.coulomb_pos_n
        self.coulomb_neg_n = fr.coulomb_neg_n
        self.breakaway_pos_n = fr.coulomb_pos_n if ideal else fr.breakaway_pos_n
        self.breakaway_neg_n = fr.coulomb_neg_n if ideal else fr.breakaway_neg_n
        self._encoder = EncoderModel(params.encoder, seed)
        self._x = 0.0
        self._v = 0.0
        self._u = 0.0
        self.time_s = 0.0
        self.reset(0.5 * params.cylinder.stroke_m)

    def reset(self, position_m: float) -> None:
        if not math.isfinite(position_m):
            raise SimulationError(f"reset position must be finite, got {position_m!r}")
        self._x = float(position_m)
        self._v = 0.0
        self._u = 0.0
        self.time_s = 0.0
        self._encoder.reset()

    def advance(self, u: float, duration_s: float) -> None:
        """Hold force ``u`` [N] for ``duration_s``; exact, including stick and slip events."""
        if u - u != 0.0:
            raise SimulationError(f"plant input must be finite, got {u!r}")
        if not 0.0 <= duration_s < math.inf:
            raise SimulationError(f"duration must be >= 0 s and finite, got {duration_s!r}")
        self._u = u
        x, v = self._x, self._v
        m, d = self.mass_kg, self.damping_n_s_per_m
        left = duration_s
        for _ in range(4):  # rest -> slip -> rest -> slip the other way, at most
            if left <= 0.0:
                break
            if v == 0.0:
                if u > self.breakaway_pos_n:
                    friction = self.coulomb_pos_n
                elif u < -self.breakaway_neg_n:
                    friction = -self.coulomb_neg_n
                else:
                    break  # stuck: friction equals u
            else:
                friction = self.coulomb_pos_n if v > 0.0 else -self.coulomb_neg_n
            net = u - friction
            direction = 1.0 if (v > 0.0 or (v == 0.0 and net > 0.0)) else -1.0
            stop_s = math.inf  # time until v reaches 0
            if d > 0.0:
                tau = m / d
                v_inf = net / d
                if v_inf * direction < 0.0:
                    stop_s = tau * math.log((v - v_inf) / -v_inf)
                t = min(left, stop_s)
                decay = -math.expm1(-t / tau)
                x += v_inf * t + (v - v_inf) * tau * decay
                v = v + (v_inf - v) * decay
            else:
                accel = net / m
                if accel * direction < 0.0:
                    stop_s = -v / accel
                t = min(left, stop_s)
                x += v * t + 0.5 * accel * t * t
                v += accel * t
            if t >= stop_s:
                v = 0.0
            left -= t
        self._x, self._v = x, v
        self.time_s += duration_s

    @property
    def position_m(self) -> float:
        return self._x

    @property
    def velocity_m_per_s(self) -> float:
        return self._v

    @property
    def spool_position(self) -> float:
        return math.nan

    @property
    def stuck(self) -> bool:
        return self._v == 0.0 and -self.breakaway_neg_n <= self._u <= self.breakaway_pos_n

    def friction_force_n(self) -> float:
        """Friction plus viscous force acting against the motion now (f + d_t x')."""
        v = self._v
        if v > 0.0:
            return self.coulomb_pos_n + self.damping_n_s_per_m * v
        if v < 0.0:
            return -self.coulomb_neg_n + self.damping_n_s_per_m * v
        return min(max(self._u, -self.breakaway_neg_n), self.breakaway_pos_n)

    def measured_position_m(self) -> float:
        return self._encoder.read(self._x)

    def telemetry(self) -> dict[str, float]:
        return {
            "time_s": self.time_s,
            "position_m": self._x,
            "velocity_m_per_s": self._v,
            "command_n": self._u,
            "friction_force_n": self.friction_force_n(),
            "stuck": 1.0 if self.stuck else 0.0,
        }


_OPTIONS: dict[str, tuple[str, ...]] = {
    "paper": ("ideal", "backend"),
    "hydraulic": ("backend", "max_step_s", "load_force_n"),
}


def make_plant(model: str, params: RigParams, seed: int = 0, **options: Any) -> Plant:
    """A plant by name: ``"hydraulic"`` (spool input, +-1) or ``"paper"`` (force input, N).

    Options — hydraulic: ``backend`` ("numba" default, falls back to "python" with a
    warning if numba cannot be imported; "python" forces the pure-Python kernel),
    ``max_step_s`` (RK4 step bound, default 1e-4), ``load_force_n`` (constant force
    opposing extension, default 0). paper: ``ideal`` (bool, default False),
    ``backend`` (accepted for symmetry; the paper plant is closed-form Python).
    Unknown model or option -> :class:`ConfigError` naming it.
    """
    if model not in _OPTIONS:
        raise ConfigError("model", f"unknown plant model {model!r}; expected one of "
                                   f"{', '.join(PLANT_MODELS)}")
    for name in options:
        if name not in _OPTIONS[model]:
            raise ConfigError(name, f"unknown option for the {model} plant; expected one of "
                                    f"{', '.join(_OPTIONS[model])}")
    if model == "paper":
        backend = options.pop("backend", "python")
        if backend not in ("numba", "python"):
            raise ConfigError("backend", f"must be 'numba' or 'python', got {backend!r}")
        return PaperPlant(params, seed, **options)
    from asmcd.sim.hydraulic import HydraulicPlant

    return HydraulicPlant(params, seed, **options)
