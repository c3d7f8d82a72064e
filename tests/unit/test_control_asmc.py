"""The ASMC of eq. 5-9: hand-computed cycles, eta, projection, dead zone, freeze, Lyapunov."""

from __future__ import annotations

import dataclasses
import itertools
import math
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from asmcd.control import AsmcConfig, AsmcController
from asmcd.errors import ConfigError, ControlError

BASE = AsmcConfig(k_d=2.0, lambda_per_s=3.0, gamma_m=0.0, gamma_d=0.0, gamma_fc_pos=0.0,
                  gamma_fc_neg=0.0, eta_source="measured", output_limit=math.inf)


def make(period_s: float = 0.01, **changes: Any) -> AsmcController:
    return AsmcController(dataclasses.replace(BASE, **changes), period_s)


def test_first_cycles_match_hand_computation() -> None:
    ctl = make(0.01, gamma_m=10.0, gamma_d=20.0, gamma_fc_pos=30.0, gamma_fc_neg=40.0,
               m_hat_init=0.5, d_hat_init=4.0, fc_pos_hat_init=0.1, fc_neg_hat_init=0.2)
    # cycle 1: x_d=1.0, v_d=0.5, a_d=0.2, x=1.1, v=0.4 (moving positive: eta = 1)
    # e = 0.1, e' = -0.1, s = -0.1 + 3*0.1 = 0.2
    # x_r' = 0.5 - 0.3 = 0.2, x_r'' = 0.2 + 0.3 = 0.5
    # u = 0.5*0.5 + 4*0.2 + 0.1*1 - 0.2*0 - 2*0.2 = 0.25 + 0.8 + 0.1 - 0.4 = 0.75
    u1 = ctl.update(1.0, 0.5, 0.2, 1.1, 0.4)
    assert u1 == pytest.approx(0.75, abs=1e-12)
    comp = ctl.components()
    assert comp["e"] == pytest.approx(0.1)
    assert comp["s"] == pytest.approx(0.2)
    assert comp["yp"] == pytest.approx(1.15)
    assert comp["kd_s"] == pytest.approx(0.4)
    # p^' = -Gamma Y^T s, Y = [0.5, 0.2, 1, -0]; T = 0.01
    # m^ = 0.5 - 0.01*10*0.5*0.2 = 0.49; d^ = 4 - 0.01*20*0.2*0.2 = 3.992
    # F+ = 0.1 - 0.01*30*1*0.2 = 0.04; F- = 0.2 + 0.01*40*0*0.2 = 0.2
    p = ctl.params()
    assert p["m_hat"] == pytest.approx(0.49)
    assert p["d_hat"] == pytest.approx(3.992)
    assert p["fc_pos_hat"] == pytest.approx(0.04)
    assert p["fc_neg_hat"] == pytest.approx(0.2)
    # cycle 2: x_d=1.0, v_d=-0.5, a_d=0.0, x=0.9, v=-0.6 (moving negative: eta = 0)
    # e = -0.1, e' = -0.1, s = -0.1 - 0.3 = -0.4
    # x_r' = -0.5 + 0.3 = -0.2, x_r'' = 0 + 0.3 = 0.3
    # u = 0.49*0.3 + 3.992*(-0.2) + 0 - 0.2*1 - 2*(-0.4) = 0.147 - 0.7984 - 0.2 + 0.8 = -0.0514
    u2 = ctl.update(1.0, -0.5, 0.0, 0.9, -0.6)
    assert u2 == pytest.approx(-0.0514, abs=1e-12)
    # Y = [0.3, -0.2, 0, -1]; m^ = 0.49 - 0.01*10*0.3*(-0.4) = 0.502
    # d^ = 3.992 - 0.01*20*(-0.2)*(-0.4) = 3.976; F- = 0.2 + 0.01*40*1*(-0.4) = 0.04
    p = ctl.params()
    assert p["m_hat"] == pytest.approx(0.502)
    assert p["d_hat"] == pytest.approx(3.976)
    assert p["fc_pos_hat"] == pytest.approx(0.04)
    assert p["fc_neg_hat"] == pytest.approx(0.04)


def test_eta_is_one_moving_positive_zero_moving_negative_half_at_rest() -> None:
    ctl = make(fc_pos_hat_init=0.1, fc_neg_hat_init=0.3, eta_source="desired")
    assert ctl.update(0.0, 1e-3, 0.0, 0.0, 1e-3) == pytest.approx(0.1)
    assert ctl.components()["eta"] == 1.0
    assert ctl.update(0.0, -1e-3, 0.0, 0.0, -1e-3) == pytest.approx(-0.3)
    assert ctl.components()["eta"] == 0.0
    assert ctl.update(0.0, 0.0, 0.0, 0.0, 0.0) == pytest.approx(0.5 * (0.1 - 0.3))


def test_desired_eta_ignores_the_sign_of_the_measured_velocity() -> None:
    ctl = make(fc_pos_hat_init=0.1, fc_neg_hat_init=0.3, eta_source="desired", k_d=0.0)
    ctl.update(0.0, 1e-3, 0.0, 0.0, -5e-4)
    assert ctl.components()["eta"] == 1.0
    measured = make(fc_pos_hat_init=0.1, fc_neg_hat_init=0.3, eta_source="measured", k_d=0.0)
    measured.update(0.0, 1e-3, 0.0, 0.0, -5e-4)
    assert measured.components()["eta"] == 0.0


def test_reference_eta_follows_the_correcting_direction_at_rest() -> None:
    ctl = make(fc_pos_hat_init=0.1, fc_neg_hat_init=0.3, eta_source="reference")
    ctl.update(0.0, 0.0, 0.0, 1e-3, 0.0)        # ahead at rest: x_r' = -lambda e < 0
    assert ctl.components()["eta"] == 0.0
    ctl.update(0.0, 0.0, 0.0, -1e-3, 0.0)
    assert ctl.components()["eta"] == 1.0


def test_boundary_layer_makes_eta_linear_inside_phi() -> None:
    ctl = make(eta_boundary_m_per_s=0.01, eta_source="desired")
    ctl.update(0.0, 0.0025, 0.0, 0.0, 0.0025)
    assert ctl.components()["eta"] == pytest.approx(0.625)
    ctl.update(0.0, -0.05, 0.0, 0.0, -0.05)
    assert ctl.components()["eta"] == 0.0


def test_projection_keeps_estimates_inside_their_bounds() -> None:
    ctl = make(1.0, gamma_m=1e6, gamma_d=1e6, gamma_fc_pos=1e6, gamma_fc_neg=1e6,
               m_hat_init=0.1, d_hat_init=1.0, d_hat_max=2.0, fc_hat_max=0.5)
    # e > 0, s > 0, moving positive, x_r', x_r'' > 0: every estimate is pushed down
    ctl.update(0.0, 1.0, 1.0, 0.01, 1.0)
    p = ctl.params()
    assert p == {"m_hat": 0.0, "d_hat": 0.0, "fc_pos_hat": 0.0, "fc_neg_hat": 0.0}
    # the opposite: pushed up against the upper bounds (m^ has none)
    ctl.update(0.0, 1.0, 1.0, -0.01, 1.0)
    p = ctl.params()
    assert p["d_hat"] == 2.0
    assert p["fc_pos_hat"] == 0.5
    assert p["m_hat"] > 1e3


def test_dead_zone_stops_adaptation_inside_and_uses_the_excess_outside() -> None:
    ctl = make(1.0, gamma_d=1.0, d_hat_init=1.0, adapt_dead_zone_m_per_s=0.1, k_d=0.0,
               lambda_per_s=1.0)
    ctl.update(0.0, 1.0, 0.0, 0.05, 1.0)        # s = 0.05, inside
    assert ctl.params()["d_hat"] == 1.0
    ctl.update(0.0, 1.0, 0.0, 0.25, 1.0)        # s = 0.25: excess 0.15, x_r' = 0.75
    assert ctl.params()["d_hat"] == pytest.approx(1.0 - 0.75 * 0.15)


def test_adaptation_freezes_while_the_output_saturates() -> None:
    frozen = make(1.0, gamma_d=1.0, d_hat_init=1.0, output_limit=0.5)
    u = frozen.update(0.0, 1.0, 0.0, -0.1, 1.0)
    assert u == 0.5
    assert frozen.saturated
    assert frozen.params()["d_hat"] == 1.0
    assert frozen.components()["u_unsat"] > 0.5
    free = make(1.0, gamma_d=1.0, d_hat_init=1.0, output_limit=0.5, freeze_on_saturation=False)
    free.update(0.0, 1.0, 0.0, -0.1, 1.0)
    assert free.params()["d_hat"] != 1.0
    frozen.update(0.0, 0.1, 0.0, 0.0, 0.1)
    assert not frozen.saturated


def test_desired_compensation_builds_the_regressor_from_the_reference() -> None:
    plain = make(m_hat_init=1.0, d_hat_init=2.0, k_d=0.0)
    desired = make(m_hat_init=1.0, d_hat_init=2.0, k_d=0.0, desired_compensation=True)
    # e = 0.1, e' = 0.2: x_r' = 1 - 0.3 = 0.7, x_r'' = 0.5 - 0.6 = -0.1
    assert plain.update(0.0, 1.0, 0.5, 0.1, 1.2) == pytest.approx(1.0 * -0.1 + 2.0 * 0.7)
    assert desired.update(0.0, 1.0, 0.5, 0.1, 1.2) == pytest.approx(1.0 * 0.5 + 2.0 * 1.0)


def test_velocity_asymmetry_extension_splits_the_velocity_gain_by_direction() -> None:
    ctl = make(velocity_asymmetry=True, d_hat_init=4.0, d_asym_hat_init=-0.5, k_d=0.0,
               eta_source="desired")
    assert ctl.update(0.0, 0.1, 0.0, 0.0, 0.1) == pytest.approx(0.1 * 3.5)
    assert ctl.update(0.0, -0.1, 0.0, 0.0, -0.1) == pytest.approx(-0.1 * 4.5)
    assert "d_asym_hat" in ctl.params()
    assert "d_asym_hat" not in make().params()


def test_rest_offset_extension_integrates_s_at_rest() -> None:
    ctl = make(1.0, rest_offset=True, gamma_offset=2.0, k_d=0.0, lambda_per_s=1.0)
    ctl.update(0.0, 0.0, 0.0, 0.01, 0.0)         # s = 0.01 -> offset -= 2 * 0.01
    assert ctl.params()["offset_hat"] == pytest.approx(-0.02)
    assert ctl.update(0.0, 0.0, 0.0, 0.0, 0.0) == pytest.approx(-0.02)


def test_rest_offset_is_silent_and_frozen_while_the_reference_moves() -> None:
    ctl = make(1.0, rest_offset=True, gamma_offset=2.0, offset_hat_init=-0.02, k_d=0.0,
               lambda_per_s=1.0, eta_source="desired", eta_boundary_m_per_s=0.01)
    assert ctl.update(0.0, 0.02, 0.0, 0.01, 0.02) == pytest.approx(0.0)
    assert ctl.params()["offset_hat"] == -0.02
    # half-way into the boundary layer: half the offset, half the adaptation
    ctl.update(0.0, 0.005, 0.0, 0.01, 0.005)
    assert ctl.components()["yp"] == pytest.approx(-0.01)
    assert ctl.params()["offset_hat"] == pytest.approx(-0.02 - 2.0 * 0.5 * 0.01)


@given(index=st.integers(0, 4), bad=st.sampled_from([math.nan, math.inf, -math.inf]))
def test_non_finite_input_raises_control_error(index: int, bad: float) -> None:
    ctl = make(m_hat_init=0.1, d_hat_init=1.0)
    args = [0.1, 0.01, 0.0, 0.1, 0.01]
    args[index] = bad
    with pytest.raises(ControlError):
        ctl.update(*args)


def test_reset_keeps_estimates_and_reset_params_restores_the_preset() -> None:
    ctl = make(1.0, gamma_d=1.0, d_hat_init=1.0)
    ctl.update(0.0, 1.0, 0.0, 0.1, 1.0)
    learned = ctl.params()
    assert learned["d_hat"] != 1.0
    ctl.reset()
    assert ctl.params() == learned
    assert not ctl.saturated
    assert ctl.components()["u"] == 0.0
    ctl.reset_params()
    assert ctl.params()["d_hat"] == 1.0


def test_set_params_restores_estimates_and_rejects_bad_ones() -> None:
    ctl = make(d_hat_max=10.0)
    ctl.set_params({"d_hat": 3.0, "fc_pos_hat": 0.01})
    assert ctl.params()["d_hat"] == 3.0
    assert ctl.params()["fc_pos_hat"] == 0.01
    with pytest.raises(ConfigError) as info:
        ctl.set_params({"d_hat": 11.0})
    assert info.value.key == "params.d_hat"
    with pytest.raises(ConfigError) as info:
        ctl.set_params({"offset_hat": 0.0})
    assert info.value.key == "params.offset_hat"
    with pytest.raises(ConfigError):
        ctl.set_params({"m_hat": math.nan})
    assert ctl.params()["d_hat"] == 3.0


# ---------------------------------------------------------------------------
# The ideal plant of the Lyapunov argument: m x'' + d x' + F+ eta - F- (1 - eta) = u
# ---------------------------------------------------------------------------

PLANT_M, PLANT_D, PLANT_FP, PLANT_FN = 2.0, 5.0, 1.0, 1.5
PHI = 0.05


def _eta(v: float) -> float:
    return 0.5 + 0.5 * max(-1.0, min(1.0, v / PHI))


def _accel(v: float, u: float) -> float:
    eta = _eta(v)
    return (u - PLANT_D * v - PLANT_FP * eta + PLANT_FN * (1.0 - eta)) / PLANT_M


def _advance(x: float, v: float, u: float, duration_s: float, steps: int) -> tuple[float, float]:
    """RK4 with u held (ZOH)."""
    h = duration_s / steps
    for _ in range(steps):
        k1x, k1v = v, _accel(v, u)
        k2x, k2v = v + 0.5 * h * k1v, _accel(v + 0.5 * h * k1v, u)
        k3x, k3v = v + 0.5 * h * k2v, _accel(v + 0.5 * h * k2v, u)
        k4x, k4v = v + h * k3v, _accel(v + h * k3v, u)
        x += h / 6.0 * (k1x + 2 * k2x + 2 * k3x + k4x)
        v += h / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
    return x, v


IDEAL = AsmcConfig(k_d=20.0, lambda_per_s=5.0, gamma_m=2.0, gamma_d=5.0, gamma_fc_pos=3.0,
                   gamma_fc_neg=3.0, eta_source="measured", eta_boundary_m_per_s=PHI,
                   output_limit=math.inf, m_hat_min=-math.inf, d_hat_min=-math.inf,
                   fc_hat_min=-math.inf)
TRUE_P = {"m_hat": PLANT_M, "d_hat": PLANT_D, "fc_pos_hat": PLANT_FP, "fc_neg_hat": PLANT_FN}
GAMMA = {"m_hat": IDEAL.gamma_m, "d_hat": IDEAL.gamma_d, "fc_pos_hat": IDEAL.gamma_fc_pos,
         "fc_neg_hat": IDEAL.gamma_fc_neg}


def _reference(t: float) -> tuple[float, float, float]:
    """A slow large sine plus a fast small one: the velocity crosses zero (both friction
    terms excited) and its magnitude varies within each direction (d apart from F)."""
    x = 0.3 * math.sin(0.8 * t) + 0.03 * math.sin(5.0 * t)
    v = 0.24 * math.cos(0.8 * t) + 0.15 * math.cos(5.0 * t)
    a = -0.192 * math.sin(0.8 * t) - 0.75 * math.sin(5.0 * t)
    return x, v, a


def _lyapunov(ctl: AsmcController, s: float) -> float:
    p = ctl.params()
    return 0.5 * PLANT_M * s * s + 0.5 * sum((p[k] - TRUE_P[k]) ** 2 / GAMMA[k] for k in GAMMA)


def test_lyapunov_function_does_not_increase_on_the_ideal_plant() -> None:
    period = 2e-4
    ctl = AsmcController(dataclasses.replace(IDEAL, m_hat_init=0.5, d_hat_init=2.0,
                                             fc_pos_hat_init=0.0, fc_neg_hat_init=3.0), period)
    x, v = 0.05, 0.0
    values = []
    for k in range(int(4.0 / period)):
        x_d, v_d, a_d = _reference(k * period)
        s = (v - v_d) + IDEAL.lambda_per_s * (x - x_d)
        values.append(_lyapunov(ctl, s))
        u = ctl.update(x_d, v_d, a_d, x, v)
        x, v = _advance(x, v, u, period, 1)
    increases = [b - a for a, b in itertools.pairwise(values)]
    # continuous time: V' = -(K_D + d) s^2 <= 0; the forward-Euler step adds O(T^2)
    assert max(increases) < 1e-6 * values[0]
    assert values[-1] < 0.9 * values[0]


def test_estimates_converge_to_the_plant_under_persistent_excitation() -> None:
    period = 1e-3
    ctl = AsmcController(dataclasses.replace(IDEAL, gamma_m=200.0, gamma_d=500.0,
                                             gamma_fc_pos=300.0, gamma_fc_neg=300.0), period)
    x, v = 0.0, 0.0
    for k in range(int(30.0 / period)):
        x_d, v_d, a_d = _reference(k * period)
        u = ctl.update(x_d, v_d, a_d, x, v)
        x, v = _advance(x, v, u, period, 1)
    p = ctl.params()
    for name, true in TRUE_P.items():
        assert p[name] == pytest.approx(true, rel=0.05), name


def test_estimates_approach_the_plant_within_seconds() -> None:
    period = 1e-3
    ctl = AsmcController(dataclasses.replace(IDEAL, gamma_m=200.0, gamma_d=500.0,
                                             gamma_fc_pos=300.0, gamma_fc_neg=300.0), period)
    x, v = 0.0, 0.0
    start = sum(abs(ctl.params()[k] - TRUE_P[k]) / TRUE_P[k] for k in TRUE_P)
    for k in range(int(8.0 / period)):
        x_d, v_d, a_d = _reference(k * period)
        u = ctl.update(x_d, v_d, a_d, x, v)
        x, v = _advance(x, v, u, period, 1)
    end = sum(abs(ctl.params()[k] - TRUE_P[k]) / TRUE_P[k] for k in TRUE_P)
    assert end < 0.3 * start
