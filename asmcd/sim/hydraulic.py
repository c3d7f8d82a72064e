"""The valve-controlled single-rod cylinder: what the rig does, in simulation.

Model (state x, v, p_A, p_B, x_s, x_s'; see :mod:`asmcd.sim._kernel` for the
equations as coded):

- Servo valve: the spool follows the setpoint ``u`` (clipped to +-1, as the valve
  electronics does) as a second-order lag (``valve.natural_frequency_hz``,
  ``valve.damping_ratio``) and stops at its travel limits +-1.
- Orifices: per land Q = rated_flow x_eff sqrt(dp / rated_pressure_drop), with a
  C1 odd cubic below ``fluid.laminar_below_pa`` (finite slope at dp = 0), opening
  x_eff = sign(x) max(|x| - overlap, 0) of x = x_s + null bias. Positive ``u``
  connects P->A and B->T: the rod extends, x increases.
- Chambers: p' = beta/V (sum of flows - area x velocity), V_A = V0a + A_A x,
  V_B = V0b + A_B (stroke - x); laminar leakage across the piston.
- Cavitation: pressures are held at or above :data:`CAVITATION_FLOOR_PA` (absolute).
  This is a floor, not a cavitation model: the vapour/air volume a real chamber
  would form is not tracked, so while a chamber sits on the floor oil volume is not
  conserved. Inflow through the valve (from tank, when p < p_T) refills it.
  In normal operation (p_T = 2 bar) the floor is never reached.
- Load: Stribeck friction per direction (the rig TOML's form), an optional
  constant load force opposing extension, end stops (spring-damper that only
  pushes) beyond 0 and the stroke.

Numerics: classical RK4 at a fixed internal step, the input held over each
``advance`` call, ``ceil(duration / step)`` equal substeps per call. The step is
``max_step_s`` (default 0.1 ms) or less if the rig is stiffer than that step can
carry: :func:`stable_step_s` bounds |h lambda| <= 2.5 (RK4's real-axis stability
limit is 2.785) for the stiffest linearised rates, which for the reference rig
are the tanh Coulomb term at v = 0 (F_c/v_coul/m = 2.0e4 1/s), the end-stop
contact, the oil column at the cap end (~640 rad/s), the laminar orifice
conductance at full opening and the spool (377 rad/s). With the reference rig
the 0.1 ms default stands: 10 substeps per 1 ms period.

Stable is not accurate near v = 0: there h lambda ~ 2 for the tanh term, and a
velocity reversal or a breakaway at 0.1 ms steps was off by ~0.5 um after 2.5 s.
So a substep is split into :data:`N_FINE` RK4 steps when the velocity is within
:data:`REFINE_VELOCITY_FACTOR` x v_coul of zero (or is predicted to be, or to cross
zero, by the Euler step from k1) *and* is changing by more than
:data:`REFINE_DV_FACTOR` x v_coul in the step: the friction transient is then
resolved, and a rod at rest or creeping (the stiff mode decayed) costs no extra.
Step halving then changes 2.5 s trajectories (spool pulses with reversals;
a P loop in stick-slip) by < 0.03 um in position (tests/unit/test_plant_hydraulic.py
asserts < 0.1 um).

Reset state, "holding equilibrium": rod at rest at the given position, spool at
the centre, and the chamber pressures a closed position loop holds a rod at with
a symmetric critically centred valve: both control lands carry the same flow
(the piston leakage), hence p_A + p_B = p_S + p_T, and the forces balance,
p_A A_A - p_B A_B = F_load. (With the reference rig: p_A = 4.15 MPa, p_B = 6.05 MPa.)
The spool offset that exactly cancels the leakage (about -0.05 %) is
:func:`holding_spool_position`; with the spool centred instead, the rod creeps
until the loop finds it.
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from asmcd.errors import ConfigError, SimulationError
from asmcd.sim import _kernel as k
from asmcd.sim.params import RigParams
from asmcd.sim.plant import EncoderModel

__all__ = [
    "BACKENDS",
    "CAVITATION_FLOOR_PA",
    "HydraulicPlant",
    "holding_pressures_pa",
    "holding_spool_position",
    "natural_frequency_rad_per_s",
    "pack_params",
    "stable_step_s",
]

CAVITATION_FLOOR_PA = 1.0e3
"""Lowest chamber pressure [Pa absolute]; of the order of mineral oil's vapour pressure."""

DEFAULT_MAX_STEP_S = 1.0e-4
RK4_STEP_BOUND = 2.5
REFINE_VELOCITY_FACTOR = 4.0
N_FINE = 4
REFINE_DV_FACTOR = 0.02
BACKENDS = ("numba", "python")


def pack_params(
    params: RigParams,
    load_force_n: float = 0.0,
    refine_velocity_factor: float = REFINE_VELOCITY_FACTOR,
    n_fine: int = N_FINE,
    refine_dv_factor: float = REFINE_DV_FACTOR,
) -> k.FloatArray:
    """The kernel's parameter vector (indices ``_kernel.P_*``); ``n_fine=1``: no refinement."""
    cyl, fl, va, fr = params.cylinder, params.fluid, params.valve, params.friction
    prm = np.zeros(k.N_PARAMS, dtype=np.float64)
    prm[k.P_AREA_A] = cyl.area_a_m2
    prm[k.P_AREA_B] = cyl.area_b_m2
    prm[k.P_STROKE] = cyl.stroke_m
    prm[k.P_V0A] = cyl.dead_volume_a_m3
    prm[k.P_V0B] = cyl.dead_volume_b_m3
    prm[k.P_INV_MASS] = 1.0 / cyl.moving_mass_kg
    prm[k.P_LEAK] = cyl.leakage_m3_per_s_pa
    prm[k.P_STOP_K] = cyl.end_stop_stiffness_n_per_m
    prm[k.P_STOP_C] = cyl.end_stop_damping_n_s_per_m
    prm[k.P_SUPPLY] = fl.supply_pressure_pa
    prm[k.P_TANK] = fl.tank_pressure_pa
    prm[k.P_BULK] = fl.bulk_modulus_pa
    prm[k.P_LAMINAR] = fl.laminar_below_pa
    prm[k.P_INV_SQRT_LAMINAR] = 1.0 / math.sqrt(fl.laminar_below_pa)
    prm[k.P_KV] = va.rated_flow_m3_per_s / math.sqrt(va.rated_pressure_drop_pa)
    prm[k.P_SPOOL_WN] = 2.0 * math.pi * va.natural_frequency_hz
    prm[k.P_SPOOL_ZETA] = va.damping_ratio
    prm[k.P_OVERLAP] = va.overlap_fraction
    prm[k.P_BIAS] = va.null_bias_fraction
    prm[k.P_FC_POS] = fr.coulomb_pos_n
    prm[k.P_FC_NEG] = fr.coulomb_neg_n
    prm[k.P_FB_POS] = fr.breakaway_pos_n
    prm[k.P_FB_NEG] = fr.breakaway_neg_n
    prm[k.P_INV_V_STRIBECK] = 1.0 / fr.stribeck_velocity_m_per_s
    prm[k.P_INV_V_COULOMB] = 1.0 / fr.coulomb_velocity_m_per_s
    prm[k.P_VISCOUS] = fr.viscous_n_s_per_m
    prm[k.P_LOAD] = load_force_n
    prm[k.P_P_FLOOR] = CAVITATION_FLOOR_PA
    prm[k.P_V_MIN] = 1.0e-3 * min(cyl.dead_volume_a_m3, cyl.dead_volume_b_m3)
    prm[k.P_REFINE_V] = refine_velocity_factor * fr.coulomb_velocity_m_per_s
    prm[k.P_N_FINE] = n_fine
    prm[k.P_REFINE_DV] = refine_dv_factor * fr.coulomb_velocity_m_per_s
    return prm


def natural_frequency_rad_per_s(params: RigParams, position_m: float) -> float:
    """Oil-column natural frequency, sqrt(beta/m (A_A^2/V_A + A_B^2/V_B)), at ``position_m``."""
    cyl = params.cylinder
    vol_a = cyl.dead_volume_a_m3 + cyl.area_a_m2 * position_m
    vol_b = cyl.dead_volume_b_m3 + cyl.area_b_m2 * (cyl.stroke_m - position_m)
    stiffness = params.fluid.bulk_modulus_pa * (cyl.area_a_m2**2 / vol_a
                                                + cyl.area_b_m2**2 / vol_b)
    return math.sqrt(stiffness / cyl.moving_mass_kg)


def stable_step_s(params: RigParams) -> float:
    """Largest RK4 step with |h lambda| <= 2.5 for the stiffest linearised rate of the rig."""
    cyl, fl, va, fr = params.cylinder, params.fluid, params.valve, params.friction
    friction_slope = fr.viscous_n_s_per_m + max(
        fc / fr.coulomb_velocity_m_per_s + k.SQRT_2E * (fb - fc) / fr.stribeck_velocity_m_per_s
        for fc, fb in ((fr.coulomb_pos_n, fr.breakaway_pos_n),
                       (fr.coulomb_neg_n, fr.breakaway_neg_n)))
    mass = cyl.moving_mass_kg
    mechanical = ((friction_slope + cyl.end_stop_damping_n_s_per_m) / mass
                  + math.sqrt(cyl.end_stop_stiffness_n_per_m / mass))
    oil_column = max(natural_frequency_rad_per_s(params, 0.0),
                     natural_frequency_rad_per_s(params, cyl.stroke_m))
    kv = va.rated_flow_m3_per_s / math.sqrt(va.rated_pressure_drop_pa)
    conductance = (kv * (1.0 + abs(va.null_bias_fraction)) * 1.25
                   / math.sqrt(fl.laminar_below_pa) + cyl.leakage_m3_per_s_pa)
    pressure = fl.bulk_modulus_pa * conductance / min(cyl.dead_volume_a_m3,
                                                      cyl.dead_volume_b_m3)
    wn = 2.0 * math.pi * va.natural_frequency_hz
    zeta = va.damping_ratio
    spool = wn * (zeta + math.sqrt(max(zeta * zeta - 1.0, 0.0)))
    return RK4_STEP_BOUND / max(mechanical, oil_column, pressure, spool)


def holding_pressures_pa(params: RigParams, load_force_n: float = 0.0) -> tuple[float, float]:
    """(p_A, p_B) at rest under a closed loop: p_A + p_B = p_S + p_T, p_A A_A - p_B A_B = F_load.

    Clipped to [cavitation floor, p_S] when the load is beyond what the supply can hold.
    """
    cyl, fl = params.cylinder, params.fluid
    area_a, area_b = cyl.area_a_m2, cyl.area_b_m2
    total = fl.supply_pressure_pa + fl.tank_pressure_pa
    pa = (load_force_n + total * area_b) / (area_a + area_b)
    pb = total - pa

    def clip(p: float) -> float:
        return min(max(p, CAVITATION_FLOOR_PA), fl.supply_pressure_pa)

    return clip(pa), clip(pb)


def holding_spool_position(params: RigParams, load_force_n: float = 0.0) -> float:
    """Spool position at which the valve exactly replaces the piston leakage at rest."""
    pa, pb = holding_pressures_pa(params, load_force_n)
    prm = pack_params(params, load_force_n)
    leak = params.cylinder.leakage_m3_per_s_pa * (pa - pb)
    va = params.valve
    if leak == 0.0:
        return -va.null_bias_fraction
    if leak > 0.0:   # flow into A needed: P->A open
        opening = leak / (prm[k.P_KV] * k.orifice_sqrt(
            params.fluid.supply_pressure_pa - pa, prm[k.P_LAMINAR], prm[k.P_INV_SQRT_LAMINAR]))
        return float(opening + va.overlap_fraction - va.null_bias_fraction)
    opening = -leak / (prm[k.P_KV] * k.orifice_sqrt(
        pa - params.fluid.tank_pressure_pa, prm[k.P_LAMINAR], prm[k.P_INV_SQRT_LAMINAR]))
    return float(-opening - va.overlap_fraction - va.null_bias_fraction)


def _select_backend(backend: str) -> tuple[k.AdvanceFn, str]:
    if backend == "python":
        return k.advance, "python"
    if backend != "numba":
        raise ConfigError("backend", f"must be one of {', '.join(BACKENDS)}, got {backend!r}")
    try:
        return k.compiled_advance(), "numba"
    except ImportError as err:
        warnings.warn(f"hydraulic plant: {err}; using the pure-Python kernel (about 100x "
                      "slower)", RuntimeWarning, stacklevel=4)
        return k.advance, "python"


class HydraulicPlant:
    """Valve-controlled single-rod cylinder; ``u`` is the spool setpoint, +1 = +100 %.

    Implements :class:`asmcd.sim.plant.Plant`. One ``advance`` is one kernel call
    on preallocated arrays; no allocation on that path.
    """

    model = "hydraulic"

    def __init__(
        self,
        params: RigParams,
        seed: int = 0,
        *,
        backend: str = "numba",
        max_step_s: float = DEFAULT_MAX_STEP_S,
        load_force_n: float = 0.0,
    ) -> None:
        if isinstance(max_step_s, bool) or not isinstance(max_step_s, int | float) or not (
                0.0 < max_step_s < math.inf):
            raise ConfigError("max_step_s", f"must be a positive number, got {max_step_s!r}")
        if isinstance(load_force_n, bool) or not isinstance(load_force_n, int | float) or not (
                math.isfinite(load_force_n)):
            raise ConfigError("load_force_n", f"must be a finite number, got {load_force_n!r}")
        self.params = params
        self.load_force_n = float(load_force_n)
        self._prm = pack_params(params, self.load_force_n)
        self.step_s = min(float(max_step_s), stable_step_s(params))
        self._inv_step = 1.0 / self.step_s
        self._advance, self.backend = _select_backend(backend)
        self._kernel_prm: k.FloatArray | list[float] = (
            self._prm if self.backend == "numba" else self._prm.tolist())
        self._state = np.zeros(k.N_STATE, dtype=np.float64)
        self._encoder = EncoderModel(params.encoder, seed)
        self._last_duration_s = -1.0
        self._n_sub = 1
        self._u = 0.0
        self.time_s = 0.0
        self.reset(0.5 * params.cylinder.stroke_m)

    def reset(self, position_m: float) -> None:
        """At rest at ``position_m``, holding pressures, spool centred; encoder noise re-seeded."""
        stroke = self.params.cylinder.stroke_m
        if not 0.0 <= position_m <= stroke:
            raise SimulationError(
                f"reset position {position_m!r} m is outside the stroke [0, {stroke:g}] m")
        pa, pb = holding_pressures_pa(self.params, self.load_force_n)
        self._state[:] = (position_m, 0.0, pa, pb, 0.0, 0.0)
        self._u = 0.0
        self.time_s = 0.0
        self._encoder.reset()

    def advance(self, u: float, duration_s: float) -> None:
        """Hold spool setpoint ``u`` (clipped to +-1) for ``duration_s`` seconds."""
        if u - u != 0.0:
            raise SimulationError(f"valve command must be finite, got {u!r}")
        if duration_s != self._last_duration_s:
            if not duration_s >= 0.0 or duration_s == math.inf:
                raise SimulationError(f"duration must be >= 0 s and finite, got {duration_s!r}")
            self._last_duration_s = duration_s
            self._n_sub = max(1, math.ceil(duration_s * self._inv_step - 1e-9))
        if duration_s == 0.0:
            return
        if u > 1.0:
            u = 1.0
        elif u < -1.0:
            u = -1.0
        self._u = u
        if self._advance(self._state, self._kernel_prm, u, duration_s, self._n_sub):  # type: ignore[arg-type]
            raise SimulationError(
                f"hydraulic plant diverged at t = {self.time_s:.6f} s (state {self._state})")
        self.time_s += duration_s

    @property
    def position_m(self) -> float:
        return float(self._state[k.S_X])

    @property
    def velocity_m_per_s(self) -> float:
        return float(self._state[k.S_V])

    @property
    def spool_position(self) -> float:
        return float(self._state[k.S_XS])

    @property
    def pressures_pa(self) -> tuple[float, float]:
        return float(self._state[k.S_PA]), float(self._state[k.S_PB])

    def measured_position_m(self) -> float:
        """Encoder reading: quantised to ``encoder.resolution_m``, plus seeded count noise."""
        return self._encoder.read(float(self._state[k.S_X]))

    def telemetry(self) -> dict[str, float]:
        x, v, pa, pb, xs, vs = (float(s) for s in self._state)
        prm = self._prm
        pa_c, pb_c = max(pa, CAVITATION_FLOOR_PA), max(pb, CAVITATION_FLOOR_PA)
        qa, qb = k.valve_flows(xs, pa_c, pb_c, prm)
        area_a, area_b = prm[k.P_AREA_A], prm[k.P_AREA_B]
        return {
            "time_s": self.time_s,
            "position_m": x,
            "velocity_m_per_s": v,
            "command": self._u,
            "spool_position": xs,
            "spool_velocity_per_s": vs,
            "pressure_a_pa": pa,
            "pressure_b_pa": pb,
            "load_pressure_pa": pa - pb * area_b / area_a,
            "flow_a_m3_per_s": float(qa),
            "flow_b_m3_per_s": float(qb),
            "leakage_m3_per_s": float(prm[k.P_LEAK] * (pa_c - pb_c)),
            "hydraulic_force_n": float(pa_c * area_a - pb_c * area_b),
            "friction_force_n": float(k.friction_force(v, prm)),
            "end_stop_force_n": float(k.end_stop_force(x, v, prm)),
            "load_force_n": self.load_force_n,
        }
