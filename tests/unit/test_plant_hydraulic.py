"""The hydraulic plant against analytic equilibria, the rated-flow law and its own step halving."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from asmcd.errors import ConfigError, SimulationError
from asmcd.sim import _kernel as k
from asmcd.sim.hydraulic import (
    CAVITATION_FLOOR_PA,
    HydraulicPlant,
    holding_pressures_pa,
    holding_spool_position,
    natural_frequency_rad_per_s,
    stable_step_s,
)
from asmcd.sim.params import RigParams, apply_overrides, load_rig_params
from asmcd.sim.plant import Plant, make_plant

P = load_rig_params()


def _plant(params: RigParams = P, position_m: float = 0.3,
           **options: float | str) -> HydraulicPlant:
    plant = make_plant("hydraulic", params, seed=0, **options)
    assert isinstance(plant, HydraulicPlant)
    plant.reset(position_m)
    return plant


def _run(plant: HydraulicPlant, u: float | Callable[[float], float], duration_s: float,
         period_s: float = 1e-3) -> np.ndarray:
    """Positions after each period."""
    n = round(duration_s / period_s)
    out = np.empty(n)
    for i in range(n):
        plant.advance(u(i * period_s) if callable(u) else u, period_s)
        out[i] = plant.position_m
    return out


def _stribeck(params: RigParams, v: float) -> float:
    fr = params.friction
    fc, fb = (fr.coulomb_pos_n, fr.breakaway_pos_n) if v >= 0 else (fr.coulomb_neg_n,
                                                                     fr.breakaway_neg_n)
    r = v / fr.stribeck_velocity_m_per_s
    return (math.sqrt(2 * math.e) * (fb - fc) * math.exp(-r * r) * r
            + fc * math.tanh(v / fr.coulomb_velocity_m_per_s) + fr.viscous_n_s_per_m * v)


def _steady_extension(params: RigParams, opening: float,
                      load_n: float = 0.0) -> tuple[float, float, float]:
    """(v, p_A, p_B) of steady extension through ``opening``, from the rated-flow law.

    Q_A = Q_n x sqrt((p_S - p_A)/dp_n) = A_A v + Q_leak, Q_B = Q_n x sqrt((p_B - p_T)/dp_n)
    = A_B v + Q_leak, p_A A_A - p_B A_B = F_friction(v) + F_load; bisection on v.
    """
    cyl, fl, va = params.cylinder, params.fluid, params.valve
    q_n = va.rated_flow_m3_per_s * opening

    def pressures(v: float) -> tuple[float, float]:
        leak = 0.0
        for _ in range(50):
            pa = fl.supply_pressure_pa - va.rated_pressure_drop_pa * (
                (cyl.area_a_m2 * v + leak) / q_n) ** 2
            pb = fl.tank_pressure_pa + va.rated_pressure_drop_pa * (
                (cyl.area_b_m2 * v + leak) / q_n) ** 2
            leak = cyl.leakage_m3_per_s_pa * (pa - pb)
        return pa, pb

    lo, hi = 1e-9, q_n * math.sqrt(fl.supply_pressure_pa / va.rated_pressure_drop_pa) / (
        cyl.area_a_m2)
    for _ in range(200):
        v = 0.5 * (lo + hi)
        pa, pb = pressures(v)
        residual = pa * cyl.area_a_m2 - pb * cyl.area_b_m2 - _stribeck(params, v) - load_n
        lo, hi = (v, hi) if residual > 0 else (lo, v)
    pa, pb = pressures(v)
    return v, pa, pb


def test_hydraulic_plant_satisfies_the_plant_protocol() -> None:
    assert isinstance(_plant(), Plant)


def test_positive_command_extends_and_negative_retracts() -> None:
    up = _plant()
    up.advance(0.2, 0.1)
    down = _plant()
    down.advance(-0.2, 0.1)
    assert up.position_m > 0.3 + 1e-3
    assert up.velocity_m_per_s > 0.0
    assert down.position_m < 0.3 - 1e-3
    assert down.velocity_m_per_s < 0.0


def test_reset_state_is_the_holding_equilibrium() -> None:
    params = apply_overrides(P, {"cylinder": {"leakage_m3_per_s_pa": 0.0}})
    plant = _plant(params, load_force_n=500.0)
    pa, pb = plant.pressures_pa
    cyl, fl = params.cylinder, params.fluid
    assert pa + pb == pytest.approx(fl.supply_pressure_pa + fl.tank_pressure_pa, rel=1e-12)
    assert pa * cyl.area_a_m2 - pb * cyl.area_b_m2 == pytest.approx(500.0, rel=1e-9)
    assert plant.spool_position == 0.0
    _run(plant, 0.0, 2.0)
    assert abs(plant.position_m - 0.3) < 1e-9
    assert abs(plant.velocity_m_per_s) < 1e-9
    assert plant.pressures_pa == pytest.approx((pa, pb), abs=1.0)


def test_holding_spool_position_cancels_the_piston_leakage() -> None:
    spool = holding_spool_position(P)
    assert -0.002 < spool < 0.0  # p_B > p_A: leakage B -> A, replaced through A -> T
    held = _plant()
    _run(held, spool, 0.5)  # spool transient
    x_settled = held.position_m
    _run(held, spool, 1.0)
    centred = _plant()
    _run(centred, 0.0, 1.0)
    assert abs(held.position_m - x_settled) < 0.5e-6
    assert abs(centred.position_m - 0.3) > 20e-6  # the creep the holding offset removes


# at 1 % opening the pressure level settles slowly (time constant ~2 s): 20 s
@pytest.mark.parametrize(("u", "duration_s"), [(0.01, 20.0), (0.2, 1.0), (1.0, 0.5),
                                              (-0.3, 0.5)])
def test_steady_velocity_and_pressures_match_the_rated_flow_law(u: float,
                                                               duration_s: float) -> None:
    plant = _plant(position_m=0.05 if u > 0 else 0.55)
    _run(plant, u, duration_s)
    tel = plant.telemetry()
    if u > 0:
        v, pa, pb = _steady_extension(P, u)
        assert tel["velocity_m_per_s"] == pytest.approx(v, rel=1e-5)
        assert tel["pressure_a_pa"] == pytest.approx(pa, rel=1e-4)
        assert tel["pressure_b_pa"] == pytest.approx(pb, rel=1e-4)
    # force balance and flow continuity hold at any steady motion
    cyl = P.cylinder
    v = tel["velocity_m_per_s"]
    assert tel["hydraulic_force_n"] == pytest.approx(_stribeck(P, v), rel=1e-5)
    assert tel["friction_force_n"] == pytest.approx(_stribeck(P, v), rel=1e-12)
    assert tel["flow_a_m3_per_s"] == pytest.approx(cyl.area_a_m2 * v + tel["leakage_m3_per_s"],
                                                   rel=1e-5)
    assert -tel["flow_b_m3_per_s"] == pytest.approx(
        cyl.area_b_m2 * v + tel["leakage_m3_per_s"], rel=1e-5)


def test_steady_pressures_carry_a_load_force() -> None:
    plant = _plant(position_m=0.05, load_force_n=3000.0)
    _run(plant, 0.5, 0.5)
    v, pa, pb = _steady_extension(P, 0.5, load_n=3000.0)
    assert plant.velocity_m_per_s == pytest.approx(v, rel=1e-5)
    assert plant.pressures_pa == pytest.approx((pa, pb), rel=1e-4)


def _pulses(t: float) -> float:
    """Slow sine through zero plus two kicks: breakaways, reversals, fast stops."""
    return (0.02 * math.sin(2 * math.pi * t) + (0.3 if 0.5 < t < 0.6 else 0.0)
            - (0.5 if 1.2 < t < 1.25 else 0.0))


def _p_loop(plant: HydraulicPlant, duration_s: float) -> np.ndarray:
    """Naive P position loop on a 10 mm/s ramp: stick-slip on the Stribeck curve."""
    n = round(duration_s / 1e-3)
    out = np.empty(n)
    for i in range(n):
        x_d = 0.3 + 0.01 * i * 1e-3
        plant.advance(120.0 * (x_d - plant.measured_position_m()), 1e-3)
        out[i] = plant.position_m
    return out


def test_halving_the_step_changes_a_pulsed_trajectory_by_less_than_0p1_um() -> None:
    coarse = _run(_plant(max_step_s=1e-4), _pulses, 2.5)
    fine = _run(_plant(max_step_s=5e-5), _pulses, 2.5)
    assert np.ptp(coarse) > 5e-3  # it did move
    assert np.max(np.abs(coarse - fine)) < 0.1e-6


def test_halving_the_step_changes_a_stick_slip_trajectory_by_less_than_0p1_um() -> None:
    coarse = _p_loop(_plant(max_step_s=1e-4), 2.5)
    fine = _p_loop(_plant(max_step_s=5e-5), 2.5)
    assert np.max(np.abs(coarse - fine)) < 0.1e-6


def test_refinement_near_zero_velocity_is_what_buys_the_accuracy() -> None:
    coarse = _plant(max_step_s=1e-4)
    coarse._prm[k.P_N_FINE] = 1.0
    fine = _plant(max_step_s=2.5e-5)
    error = np.max(np.abs(_run(coarse, _pulses, 2.5) - _run(fine, _pulses, 2.5)))
    assert error > 0.2e-6


def test_oil_column_rings_at_the_formula_frequency_at_mid_stroke() -> None:
    plant = _plant(position_m=0.25)
    _run(plant, 0.2, 0.5)  # steady at ~50 mm/s, past the Stribeck hump
    x_mid = plant.position_m
    dt = 1e-4
    v = np.empty(1000)
    for i in range(v.size):
        plant.advance(0.21, dt)
        v[i] = plant.velocity_m_per_s
    dv = v - v[-200:].mean()
    crossings = np.flatnonzero(np.sign(dv[1:]) != np.sign(dv[:-1]))
    half_period_s = np.diff(crossings[1:7]).mean() * dt
    measured = math.pi / half_period_s
    assert measured == pytest.approx(natural_frequency_rad_per_s(P, x_mid), rel=0.03)
    assert 280.0 < measured < 330.0  # "about 300 rad/s at mid-stroke"


def test_spool_is_a_second_order_lag_with_the_given_damping() -> None:
    plant = _plant(params=apply_overrides(P, {"valve": {"overlap_fraction": 0.5},
                                              "cylinder": {"leakage_m3_per_s_pa": 0.0}}))
    spool = np.empty(400)
    for i in range(spool.size):
        plant.advance(0.1, 1e-4)
        spool[i] = plant.spool_position
    zeta = P.valve.damping_ratio
    overshoot = math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))
    assert spool.max() == pytest.approx(0.1 * (1 + overshoot), rel=0.01)
    assert spool[-1] == pytest.approx(0.1, rel=1e-3)
    assert plant.position_m == 0.3  # inside the (huge) overlap: no flow at all


def test_spool_travel_and_command_are_limited_to_full_stroke() -> None:
    plant = _plant(position_m=0.05)
    spool = []
    for _ in range(200):
        plant.advance(5.0, 1e-4)
        spool.append(plant.spool_position)
    assert max(spool) == 1.0
    assert plant.telemetry()["command"] == 1.0


def test_overlap_is_a_dead_band_of_the_opening() -> None:
    params = apply_overrides(P, {"valve": {"overlap_fraction": 0.005},
                                 "cylinder": {"leakage_m3_per_s_pa": 0.0}})
    inside = _plant(params)
    _run(inside, 0.0045, 1.0)  # the spool's 4.6 % overshoot stays inside the band too
    assert inside.position_m == 0.3
    outside = _plant(params, position_m=0.05)
    _run(outside, 0.205, 1.0)
    reference = _plant(apply_overrides(params, {"valve": {"overlap_fraction": 0.0}}), 0.05)
    _run(reference, 0.2, 1.0)
    assert outside.velocity_m_per_s == pytest.approx(reference.velocity_m_per_s, rel=1e-3)


def test_null_bias_acts_as_a_spool_offset() -> None:
    biased = _plant(apply_overrides(P, {"valve": {"null_bias_fraction": 0.05}}), 0.05)
    _run(biased, 0.15, 1.0)
    reference = _plant(position_m=0.05)
    _run(reference, 0.2, 1.0)
    assert biased.velocity_m_per_s == pytest.approx(reference.velocity_m_per_s, rel=1e-3)


@pytest.mark.parametrize(("u", "start_m", "limit_m"), [(1.0, 0.5, 0.6), (-1.0, 0.1, 0.0)])
def test_end_stops_hold_the_rod_at_the_stroke_limits(u: float, start_m: float,
                                                     limit_m: float) -> None:
    plant = _plant(position_m=start_m)
    positions = _run(plant, u, 1.0, period_s=1e-4)
    overshoot = np.max(positions - limit_m) if u > 0 else np.max(limit_m - positions)
    assert 0.0 < overshoot < 0.5e-3
    assert abs(plant.velocity_m_per_s) < 1e-4
    stall = P.fluid.supply_pressure_pa if u > 0 else P.fluid.tank_pressure_pa
    assert plant.pressures_pa[0] == pytest.approx(stall, rel=0.02)


def test_pressures_stay_on_the_cavitation_floor_not_below() -> None:
    heavy = apply_overrides(P, {"cylinder": {"moving_mass_kg": 1000.0}})
    plant = _plant(heavy, position_m=0.45)
    _run(plant, -1.0, 0.4)
    lowest = math.inf
    for _ in range(3000):
        plant.advance(1.0, 1e-4)  # slam the valve over while retracting fast
        lowest = min(lowest, *plant.pressures_pa)
        assert all(math.isfinite(value) for value in plant.telemetry().values())
    assert lowest == CAVITATION_FLOOR_PA
    assert plant.velocity_m_per_s > 0.0  # reversed, no blow-up


def test_a_stiffer_rig_gets_a_smaller_step_and_stays_stable() -> None:
    sticky = apply_overrides(P, {"friction": {"coulomb_pos_n": 800.0, "coulomb_neg_n": 800.0,
                                              "breakaway_pos_n": 1200.0,
                                              "breakaway_neg_n": 1200.0}})
    assert stable_step_s(P) >= 1e-4
    assert stable_step_s(sticky) < 0.5e-4
    plant = _plant(sticky)
    assert plant.step_s == stable_step_s(sticky)
    positions = _run(plant, _pulses, 1.5)
    assert np.all(np.isfinite(positions))
    assert np.max(np.abs(np.diff(positions))) < 1e-3


def test_holding_pressures_follow_the_load() -> None:
    pa0, pb0 = holding_pressures_pa(P)
    pa1, pb1 = holding_pressures_pa(P, load_force_n=2000.0)
    assert pa1 > pa0 and pb1 < pb0
    assert pa1 * P.cylinder.area_a_m2 - pb1 * P.cylinder.area_b_m2 == pytest.approx(2000.0)


@given(st.floats(-5e6, 5e6))
def test_orifice_law_is_odd_and_increasing(dp: float) -> None:
    pl = P.fluid.laminar_below_pa
    isl = 1 / math.sqrt(pl)
    g = k.orifice_sqrt(dp, pl, isl)
    assert k.orifice_sqrt(-dp, pl, isl) == -g
    assert k.orifice_sqrt(dp + 1.0, pl, isl) > g


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_orifice_law_is_c1_at_the_laminar_boundary(side: float) -> None:
    pl = P.fluid.laminar_below_pa
    isl = 1 / math.sqrt(pl)
    eps = 1e-3
    inner = k.orifice_sqrt(side * (pl - eps), pl, isl)
    outer = k.orifice_sqrt(side * (pl + eps), pl, isl)
    assert abs(outer - inner) < 1e-5
    slope_in = (inner - k.orifice_sqrt(side * (pl - 2 * eps), pl, isl)) / eps
    slope_out = (k.orifice_sqrt(side * (pl + 2 * eps), pl, isl) - outer) / eps
    assert slope_in == pytest.approx(slope_out, rel=1e-4)
    # finite slope through dp = 0 (laminar), 5/4 of the turbulent slope at p_l
    assert (k.orifice_sqrt(1.0, pl, isl) - k.orifice_sqrt(-1.0, pl, isl)) / 2.0 == (
        pytest.approx(1.25 / math.sqrt(pl), rel=1e-6))


def test_same_seed_same_measurements_and_reset_repeats_them() -> None:
    noisy = apply_overrides(P, {"encoder": {"noise_counts": 2}})
    a = make_plant("hydraulic", noisy, seed=7)
    b = make_plant("hydraulic", noisy, seed=7)
    c = make_plant("hydraulic", noisy, seed=8)
    first = [a.measured_position_m() for _ in range(200)]
    assert first == [b.measured_position_m() for _ in range(200)]
    assert first != [c.measured_position_m() for _ in range(200)]
    a.reset(noisy.cylinder.stroke_m / 2)
    assert first == [a.measured_position_m() for _ in range(200)]


def test_bad_inputs_raise() -> None:
    plant = _plant()
    with pytest.raises(SimulationError):
        plant.advance(math.nan, 1e-3)
    with pytest.raises(SimulationError):
        plant.advance(math.inf, 1e-3)
    with pytest.raises(SimulationError):
        plant.advance(0.0, -1e-3)
    with pytest.raises(SimulationError, match="outside the stroke"):
        plant.reset(0.7)
    with pytest.raises(ConfigError) as info:
        make_plant("hydraulic", P, max_step_s=0.0)
    assert info.value.key == "max_step_s"


def test_zero_duration_changes_nothing() -> None:
    plant = _plant()
    plant.advance(0.5, 0.0)
    assert plant.telemetry()["command"] == 0.0
    assert plant.position_m == 0.3
