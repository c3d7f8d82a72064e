"""The hydraulic plant's right-hand side and integrator, on flat float64 arrays.

One source, two backends: the helpers are ``register_jitable`` (plain Python when
called from Python, compiled inline when called from a numba function), and
:func:`advance` is used as is (the ``python`` backend) or compiled with
``numba.njit(cache=True)`` (:func:`compiled_advance`). Both therefore run the same
arithmetic; a test holds them to the same trajectory.

State vector (``S_*``): rod position x [m], rod velocity v [m/s], chamber
pressures p_A, p_B [Pa, absolute], spool position x_s [-1..1], spool velocity
[1/s]. The parameter vector (``P_*``) is packed by
:func:`asmcd.sim.hydraulic.pack_params`.

Integrator: classical fixed-step RK4 with the input held (ZOH) over the call, a
step split into finer RK4 steps while the friction transient near v = 0 is
active (see :func:`advance` and :mod:`asmcd.sim.hydraulic`), each step followed
by two projections that keep the state physical: the spool is stopped at its
travel limits (x_s in [-1, 1], outward velocity zeroed) and the chamber pressures
are held at or above the cavitation floor.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt

_F = TypeVar("_F", bound=Callable[..., Any])

_register_jitable: Callable[[Any], Any] | None
try:
    from numba.extending import register_jitable

    _register_jitable = register_jitable
    NUMBA_IMPORT_ERROR: BaseException | None = None
except ImportError as _err:  # numba missing or broken: the Python backend still works
    NUMBA_IMPORT_ERROR = _err
    _register_jitable = None


def _jitable(func: _F) -> _F:
    if _register_jitable is None:
        return func
    jitable: _F = _register_jitable(func)
    return jitable


FloatArray = npt.NDArray[np.float64]

# state vector
S_X = 0
S_V = 1
S_PA = 2
S_PB = 3
S_XS = 4
S_VS = 5
N_STATE = 6

# parameter vector
P_AREA_A = 0
P_AREA_B = 1
P_STROKE = 2
P_V0A = 3
P_V0B = 4
P_INV_MASS = 5
P_LEAK = 6
P_STOP_K = 7
P_STOP_C = 8
P_SUPPLY = 9
P_TANK = 10
P_BULK = 11
P_LAMINAR = 12
P_INV_SQRT_LAMINAR = 13
P_KV = 14           # rated_flow / sqrt(rated_pressure_drop), per unit opening
P_SPOOL_WN = 15     # rad/s
P_SPOOL_ZETA = 16
P_OVERLAP = 17
P_BIAS = 18
P_FC_POS = 19
P_FC_NEG = 20
P_FB_POS = 21
P_FB_NEG = 22
P_INV_V_STRIBECK = 23
P_INV_V_COULOMB = 24
P_VISCOUS = 25
P_LOAD = 26         # constant external force opposing extension [N]
P_P_FLOOR = 27      # cavitation floor [Pa absolute]
P_V_MIN = 28        # smallest chamber volume the model admits [m^3]
P_REFINE_V = 29     # |v| below which a step is refined [m/s]
P_N_FINE = 30       # steps a refined step is split into
P_REFINE_DV = 31    # ... unless the Euler velocity change per step is below this [m/s]
N_PARAMS = 32

SQRT_2E = math.sqrt(2.0 * math.e)


@_jitable
def orifice_sqrt(dp: float, p_laminar: float, inv_sqrt_laminar: float) -> float:
    """sign(dp) sqrt(|dp|), replaced below ``p_laminar`` by the odd cubic that meets it C1.

    g(dp) = dp / sqrt(p_l) (5/4 - (dp/p_l)^2 / 4) for |dp| < p_l: value and slope
    match sqrt at |dp| = p_l, and the slope at dp = 0 is finite (5/4 / sqrt(p_l)),
    i.e. laminar-like flow through a nearly closed or nearly balanced land.
    """
    if dp >= p_laminar:
        return math.sqrt(dp)
    if dp <= -p_laminar:
        return -math.sqrt(-dp)
    r = dp / p_laminar
    return dp * inv_sqrt_laminar * (1.25 - 0.25 * r * r)


@_jitable
def friction_force(v: float, prm: FloatArray) -> float:
    """Stribeck friction per direction (the rig TOML's form), opposing v.

    F = sqrt(2e) (F_brk - F_c) exp(-(v/v_st)^2) v/v_st + F_c tanh(v/v_coul) + b v,
    with the positive-direction magnitudes for v >= 0 and the negative ones below.
    """
    if v >= 0.0:
        fc = prm[P_FC_POS]
        fb = prm[P_FB_POS]
    else:
        fc = prm[P_FC_NEG]
        fb = prm[P_FB_NEG]
    r = v * prm[P_INV_V_STRIBECK]
    return float(SQRT_2E * (fb - fc) * math.exp(-r * r) * r
                 + fc * math.tanh(v * prm[P_INV_V_COULOMB]) + prm[P_VISCOUS] * v)


@_jitable
def valve_flows(xs: float, pa: float, pb: float, prm: FloatArray) -> tuple[float, float]:
    """Flows into chamber A and into chamber B [m^3/s] for spool position ``xs``.

    Rated-flow orifice law per land, Q = Q_rated x_eff g(dp)/sqrt(dp_rated), with the
    opening x_eff = sign(x) max(|x| - overlap, 0), x = clip(xs, -1, 1) + null bias.
    x > 0 connects P->A and B->T (rod extends), x < 0 P->B and A->T.
    """
    if xs > 1.0:
        xs = 1.0
    elif xs < -1.0:
        xs = -1.0
    x = xs + prm[P_BIAS]
    opening = abs(x) - prm[P_OVERLAP]
    if opening <= 0.0:
        return 0.0, 0.0
    k = prm[P_KV] * opening
    pl = prm[P_LAMINAR]
    isl = prm[P_INV_SQRT_LAMINAR]
    if x > 0.0:
        qa = k * orifice_sqrt(prm[P_SUPPLY] - pa, pl, isl)
        qb = -k * orifice_sqrt(pb - prm[P_TANK], pl, isl)
    else:
        qa = -k * orifice_sqrt(pa - prm[P_TANK], pl, isl)
        qb = k * orifice_sqrt(prm[P_SUPPLY] - pb, pl, isl)
    return qa, qb


@_jitable
def end_stop_force(x: float, v: float, prm: FloatArray) -> float:
    """Spring-damper contact beyond 0 and the stroke; it only ever pushes back."""
    if x < 0.0:
        f = -prm[P_STOP_K] * x - prm[P_STOP_C] * v
        return f if f > 0.0 else 0.0
    stroke = prm[P_STROKE]
    if x > stroke:
        f = -prm[P_STOP_K] * (x - stroke) - prm[P_STOP_C] * v
        return f if f < 0.0 else 0.0
    return 0.0


@_jitable
def rhs(
    x: float, v: float, pa: float, pb: float, xs: float, vs: float, u: float, prm: FloatArray
) -> tuple[float, float, float, float, float, float]:
    """Time derivatives of the state for spool setpoint ``u`` (already clipped to +-1).

    p_A' = beta / V_A (Q_A - A_A v - Q_leak),  V_A = V0a + A_A x
    p_B' = beta / V_B (Q_B + A_B v + Q_leak),  V_B = V0b + A_B (stroke - x)
    m v' = p_A A_A - p_B A_B - F_friction(v) - F_load + F_end_stop(x, v)
    x_s'' = wn^2 (u - x_s) - 2 zeta wn x_s'
    """
    floor = prm[P_P_FLOOR]
    if pa < floor:
        pa = floor
    if pb < floor:
        pb = floor
    area_a = prm[P_AREA_A]
    area_b = prm[P_AREA_B]
    qa, qb = valve_flows(xs, pa, pb, prm)
    q_leak = prm[P_LEAK] * (pa - pb)
    vol_a = prm[P_V0A] + area_a * x
    vol_b = prm[P_V0B] + area_b * (prm[P_STROKE] - x)
    v_min = prm[P_V_MIN]
    if vol_a < v_min:
        vol_a = v_min
    if vol_b < v_min:
        vol_b = v_min
    bulk = prm[P_BULK]
    dpa = bulk * (qa - area_a * v - q_leak) / vol_a
    dpb = bulk * (qb + area_b * v + q_leak) / vol_b
    force = (pa * area_a - pb * area_b - friction_force(v, prm) - prm[P_LOAD]
             + end_stop_force(x, v, prm))
    dv = force * prm[P_INV_MASS]
    wn = prm[P_SPOOL_WN]
    dvs = wn * wn * (u - xs) - 2.0 * prm[P_SPOOL_ZETA] * wn * vs
    return v, dv, dpa, dpb, vs, dvs


@_jitable
def rk4_step(
    x: float, v: float, pa: float, pb: float, xs: float, vs: float, u: float, h: float,
    a1: float, b1: float, c1: float, d1: float, e1: float, f1: float, prm: FloatArray,
) -> tuple[float, float, float, float, float, float]:
    """One classical RK4 step of length ``h`` from the state, given its derivative (k1)."""
    h2 = 0.5 * h
    h6 = h / 6.0
    a2, b2, c2, d2, e2, f2 = rhs(x + h2 * a1, v + h2 * b1, pa + h2 * c1, pb + h2 * d1,
                                 xs + h2 * e1, vs + h2 * f1, u, prm)
    a3, b3, c3, d3, e3, f3 = rhs(x + h2 * a2, v + h2 * b2, pa + h2 * c2, pb + h2 * d2,
                                 xs + h2 * e2, vs + h2 * f2, u, prm)
    a4, b4, c4, d4, e4, f4 = rhs(x + h * a3, v + h * b3, pa + h * c3, pb + h * d3,
                                 xs + h * e3, vs + h * f3, u, prm)
    x += h6 * (a1 + 2.0 * (a2 + a3) + a4)
    v += h6 * (b1 + 2.0 * (b2 + b3) + b4)
    pa += h6 * (c1 + 2.0 * (c2 + c3) + c4)
    pb += h6 * (d1 + 2.0 * (d2 + d3) + d4)
    xs += h6 * (e1 + 2.0 * (e2 + e3) + e4)
    vs += h6 * (f1 + 2.0 * (f2 + f3) + f4)
    floor = prm[P_P_FLOOR]
    if pa < floor:
        pa = floor
    if pb < floor:
        pb = floor
    if xs > 1.0:
        xs = 1.0
        if vs > 0.0:
            vs = 0.0
    elif xs < -1.0:
        xs = -1.0
        if vs < 0.0:
            vs = 0.0
    return x, v, pa, pb, xs, vs


def advance(state: FloatArray, prm: FloatArray, u: float, duration_s: float, n_sub: int) -> int:
    """Integrate ``state`` in place over ``duration_s`` in ``n_sub`` RK4 steps, input held.

    A step whose velocity starts or is predicted (Euler, from k1) to end within
    ``P_REFINE_V`` of zero, or to change sign, is split into ``P_N_FINE`` steps:
    there the tanh Coulomb term is stiff and its transient needs the finer step.
    Returns 0, or 1 if the state became non-finite (the caller raises). ``prm`` may
    be a list of floats on the Python backend (indexing a list is faster there).
    """
    h = duration_s / n_sub
    refine_v = prm[P_REFINE_V]
    refine_dv = prm[P_REFINE_DV]
    n_fine = int(prm[P_N_FINE])
    h_fine = h / n_fine
    x = float(state[S_X])
    v = float(state[S_V])
    pa = float(state[S_PA])
    pb = float(state[S_PB])
    xs = float(state[S_XS])
    vs = float(state[S_VS])
    for _ in range(n_sub):
        a1, b1, c1, d1, e1, f1 = rhs(x, v, pa, pb, xs, vs, u, prm)
        v_end = v + h * b1
        if (abs(v) >= refine_v and abs(v_end) >= refine_v and (v > 0.0) == (v_end > 0.0)) or (
                abs(h * b1) < refine_dv):
            x, v, pa, pb, xs, vs = rk4_step(x, v, pa, pb, xs, vs, u, h,
                                            a1, b1, c1, d1, e1, f1, prm)
        else:
            x, v, pa, pb, xs, vs = rk4_step(x, v, pa, pb, xs, vs, u, h_fine,
                                            a1, b1, c1, d1, e1, f1, prm)
            for _ in range(n_fine - 1):
                a1, b1, c1, d1, e1, f1 = rhs(x, v, pa, pb, xs, vs, u, prm)
                x, v, pa, pb, xs, vs = rk4_step(x, v, pa, pb, xs, vs, u, h_fine,
                                                a1, b1, c1, d1, e1, f1, prm)
    state[S_X] = x
    state[S_V] = v
    state[S_PA] = pa
    state[S_PB] = pb
    state[S_XS] = xs
    state[S_VS] = vs
    if (math.isfinite(x) and math.isfinite(v) and math.isfinite(pa) and math.isfinite(pb)
            and math.isfinite(xs) and math.isfinite(vs)):
        return 0
    return 1


AdvanceFn = Callable[[FloatArray, FloatArray, float, float, int], int]
_compiled: AdvanceFn | None = None

ADVANCE_SIGNATURE = "int64(float64[::1], float64[::1], float64, float64, int64)"


def compiled_advance(cache: bool = True) -> AdvanceFn:
    """:func:`advance` compiled by numba (compiled, or loaded from the on-disk cache, once).

    Raises ImportError (carrying :data:`NUMBA_IMPORT_ERROR`) when numba is unusable.
    ``cache=False`` compiles a fresh copy (the benchmark times a cold compile with it).
    """
    global _compiled
    if NUMBA_IMPORT_ERROR is not None:
        raise ImportError(f"numba unavailable: {NUMBA_IMPORT_ERROR}") from NUMBA_IMPORT_ERROR
    import numba

    if not cache:
        fresh: AdvanceFn = numba.njit(ADVANCE_SIGNATURE, cache=False)(advance)
        return fresh
    if _compiled is None:
        try:
            _compiled = numba.njit(ADVANCE_SIGNATURE, cache=True)(advance)
        except RuntimeError as err:
            if "cannot cache" not in str(err):
                raise
            # no writable cache directory (read-only install, no home): compile every run
            _compiled = numba.njit(ADVANCE_SIGNATURE, cache=False)(advance)
    return _compiled
