"""The paper plant (eq. 1-4): exact motion, sticking without chatter, per-direction friction."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from asmcd.errors import SimulationError
from asmcd.sim.params import RigParams, load_rig_params
from asmcd.sim.plant import PaperPlant, Plant, make_plant

# asymmetric on purpose: a sign mix-up between directions shows
FRICTION = {"coulomb_pos_n": 200.0, "coulomb_neg_n": 120.0, "breakaway_pos_n": 300.0,
            "breakaway_neg_n": 180.0, "viscous_n_s_per_m": 1000.0}


def _params() -> RigParams:
    return load_rig_params({"friction": FRICTION})


def _plant(ideal: bool = False, position_m: float = 0.2) -> PaperPlant:
    plant = make_plant("paper", _params(), seed=0, ideal=ideal)
    assert isinstance(plant, PaperPlant)
    plant.reset(position_m)
    return plant


def test_paper_plant_satisfies_the_plant_protocol() -> None:
    plant = _plant()
    assert isinstance(plant, Plant)
    assert math.isnan(plant.spool_position)


@pytest.mark.parametrize("u", [300.0, 150.0, 0.0, -100.0, -180.0])
def test_stays_exactly_at_rest_while_force_within_breakaway(u: float) -> None:
    plant = _plant()
    for _ in range(2000):
        plant.advance(u, 1e-3)
    assert plant.position_m == 0.2
    assert plant.velocity_m_per_s == 0.0
    assert plant.telemetry()["friction_force_n"] == u


@pytest.mark.parametrize(("u", "direction"), [(300.5, 1.0), (-180.5, -1.0)])
def test_breaks_away_just_beyond_breakaway_in_that_direction(u: float, direction: float) -> None:
    plant = _plant()
    plant.advance(u, 0.01)
    assert plant.velocity_m_per_s * direction > 0.0
    assert (plant.position_m - 0.2) * direction > 0.0


@pytest.mark.parametrize(("u", "v_expected"), [(700.0, (700.0 - 200.0) / 1000.0),
                                               (-620.0, (-620.0 + 120.0) / 1000.0)])
def test_steady_velocity_uses_the_coulomb_force_of_the_direction(u: float,
                                                                 v_expected: float) -> None:
    plant = _plant()
    plant.advance(u, 2.0)  # 20 time constants m/d
    assert plant.velocity_m_per_s == pytest.approx(v_expected, rel=1e-8)


def test_coasting_stops_at_the_closed_form_distance_and_stays() -> None:
    plant = _plant()
    plant.advance(700.0, 2.0)
    x0, v0 = plant.position_m, plant.velocity_m_per_s
    m, d, fc = 100.0, 1000.0, 200.0
    tau = m / d
    t_stop = tau * math.log(1.0 + v0 * d / fc)
    distance = v0 * tau - fc / d * t_stop
    velocities = []
    for _ in range(1000):
        plant.advance(0.0, 1e-3)
        velocities.append(plant.velocity_m_per_s)
    assert plant.position_m - x0 == pytest.approx(distance, rel=1e-9)
    assert plant.velocity_m_per_s == 0.0
    assert min(velocities) >= 0.0  # never through zero: no chattering


def test_decelerating_rod_sticks_and_does_not_chatter_with_force_inside_the_band() -> None:
    plant = _plant()
    plant.advance(-400.0, 1.0)
    velocities = []
    for _ in range(3000):
        plant.advance(150.0, 1e-4)  # pushes back, but less than breakaway+ (300)
        velocities.append(plant.velocity_m_per_s)
    assert max(velocities) <= 0.0
    first_rest = velocities.index(0.0)
    assert first_rest < 1500
    assert all(v == 0.0 for v in velocities[first_rest:])
    x_stuck = plant.position_m
    plant.advance(150.0, 1.0)
    assert plant.position_m == x_stuck


def test_force_beyond_breakaway_reverses_within_one_advance() -> None:
    plant = _plant()
    plant.advance(-400.0, 1.0)
    plant.advance(800.0, 1.0)  # stops, breaks away the other way, settles
    assert plant.velocity_m_per_s == pytest.approx((800.0 - 200.0) / 1000.0, rel=1e-4)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-1500.0, 1500.0), st.integers(1, 8)), min_size=1,
                max_size=12))
def test_one_long_advance_equals_many_short_ones(moves: list[tuple[float, int]]) -> None:
    coarse = _plant()
    fine = _plant()
    for u, n in moves:
        coarse.advance(u, n * 0.01)
        for _ in range(n * 10):
            fine.advance(u, 1e-3)
    assert fine.position_m == pytest.approx(coarse.position_m, abs=1e-12)
    assert fine.velocity_m_per_s == pytest.approx(coarse.velocity_m_per_s, abs=1e-12)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-180.0, 300.0), min_size=1, max_size=50))
def test_never_moves_from_rest_under_forces_within_breakaway(forces: list[float]) -> None:
    plant = _plant()
    for u in forces:
        plant.advance(u, 0.01)
    assert plant.position_m == 0.2
    assert plant.velocity_m_per_s == 0.0


def test_ideal_variant_has_no_breakaway_above_coulomb() -> None:
    real = _plant(ideal=False)
    ideal = _plant(ideal=True)
    for plant in (real, ideal):
        plant.advance(250.0, 1.0)  # between F_c+ = 200 and F_brk+ = 300
    assert real.velocity_m_per_s == 0.0
    assert ideal.velocity_m_per_s == pytest.approx((250.0 - 200.0) / 1000.0, rel=1e-4)


def test_ideal_variant_rests_inside_the_coulomb_band() -> None:
    plant = _plant(ideal=True)
    for u in (200.0, -120.0, 0.0, 199.0):
        plant.advance(u, 0.5)
        assert plant.velocity_m_per_s == 0.0
    assert plant.position_m == 0.2


def test_ideal_variant_obeys_its_equation_while_moving() -> None:
    # m x'' + d x' + F_c+ = u for x' > 0: with v(0)=0 the exact solution is known
    plant = _plant(ideal=True)
    u, m, d, fc = 900.0, 100.0, 1000.0, 200.0
    t = 0.037
    plant.advance(u, t)
    v_inf = (u - fc) / d
    assert plant.velocity_m_per_s == pytest.approx(v_inf * (1 - math.exp(-t * d / m)), rel=1e-12)
    x_expected = 0.2 + v_inf * t - v_inf * m / d * (1 - math.exp(-t * d / m))
    assert plant.position_m == pytest.approx(x_expected, rel=1e-12)


def test_zero_viscous_damping_is_handled_in_closed_form() -> None:
    params = load_rig_params({"friction": {**FRICTION, "viscous_n_s_per_m": 0.0}})
    plant = make_plant("paper", params)
    plant.reset(0.0)
    plant.advance(500.0, 0.1)  # a = 3 m/s^2
    assert plant.velocity_m_per_s == pytest.approx(0.3, rel=1e-12)
    plant.advance(0.0, 1.0)  # a = -2 m/s^2: stops after 0.15 s
    assert plant.velocity_m_per_s == 0.0
    assert plant.position_m == pytest.approx(0.5 * 3 * 0.01 + 0.3**2 / (2 * 2), rel=1e-12)


def test_measured_position_is_the_quantised_true_position() -> None:
    plant = _plant(position_m=0.123456789)
    assert plant.measured_position_m() == pytest.approx(round(0.123456789 / 5e-6) * 5e-6,
                                                        abs=1e-15)


def test_invalid_inputs_raise_simulation_error() -> None:
    plant = _plant()
    with pytest.raises(SimulationError):
        plant.advance(math.nan, 1e-3)
    with pytest.raises(SimulationError):
        plant.advance(math.inf, 1e-3)
    with pytest.raises(SimulationError):
        plant.advance(0.0, -1e-3)
    with pytest.raises(SimulationError):
        plant.reset(math.nan)
