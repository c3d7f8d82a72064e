"""The PID + feed-forward baseline: LinuxCNC semantics, deadband, anti-windup."""

from __future__ import annotations

import math

import pytest

from asmcd.control import PidConfig, PidController
from asmcd.errors import ConfigError, ControlError


def make(period_s: float = 0.01, **values: float) -> PidController:
    return PidController(PidConfig(**{"p_gain": 0.0, **values}), period_s)


def test_terms_match_hand_computation() -> None:
    ctl = make(0.01, p_gain=10.0, i_gain=100.0, d_gain=0.5, ff1=4.0, ff2=0.02, bias=0.01,
               output_limit=math.inf)
    # x behind x_d by 1 mm: e = x - x_d = -0.001; e' = v - v_d = 0.09 - 0.1 = -0.01
    # int = -0.001 * 0.01 = -1e-5
    # u = 0.01 + 4*0.1 + 0.02*0.5 - (10*(-0.001) + 100*(-1e-5) + 0.5*(-0.01))
    #   = 0.01 + 0.4 + 0.01 + 0.01 + 0.001 + 0.005 = 0.436
    u = ctl.update(0.051, 0.1, 0.5, 0.050, 0.09)
    assert u == pytest.approx(0.436, abs=1e-12)
    c = ctl.components()
    assert c["e"] == pytest.approx(-0.001)
    assert c["p"] == pytest.approx(0.01)
    assert c["i"] == pytest.approx(0.001)
    assert c["d"] == pytest.approx(0.005)
    assert c["ff_v"] == pytest.approx(0.4)
    assert c["ff_a"] == pytest.approx(0.01)
    # second cycle, same error: the integral doubles
    u2 = ctl.update(0.051, 0.1, 0.5, 0.050, 0.09)
    assert u2 == pytest.approx(0.437, abs=1e-12)


def test_deadband_zeroes_small_errors_and_shifts_large_ones() -> None:
    ctl = make(1.0, p_gain=1.0, i_gain=1.0, deadband_m=1e-3, output_limit=math.inf)
    assert ctl.update(0.0, 0.0, 0.0, 0.8e-3, 0.0) == 0.0
    assert ctl.components()["i"] == 0.0
    ctl.reset()
    # e = 3e-3 -> e_db = 2e-3: p = -2e-3, integral = 2e-3 * 1 s -> i = -2e-3
    assert ctl.update(0.0, 0.0, 0.0, 3e-3, 0.0) == pytest.approx(-4e-3)
    ctl.reset()
    assert ctl.update(0.0, 0.0, 0.0, -3e-3, 0.0) == pytest.approx(4e-3)


def test_integrator_stops_while_saturated_in_the_same_direction() -> None:
    ctl = make(0.1, p_gain=1.0, i_gain=10.0, output_limit=0.5)
    for _ in range(50):
        u = ctl.update(1.0, 0.0, 0.0, 0.0, 0.0)         # far behind: u wants +1
    assert u == 0.5
    assert ctl.saturated
    # only the first cycle integrated (limit state was 0 before it)
    assert ctl.components()["i"] == pytest.approx(10.0 * 1.0 * 0.1)
    # error reverses: integrates again at once, even while still saturated
    ctl.update(-1.0, 0.0, 0.0, 0.0, 0.0)
    assert ctl.components()["i"] == pytest.approx(0.0, abs=1e-12)


def test_integrator_keeps_integrating_without_the_limit() -> None:
    ctl = make(0.1, p_gain=1.0, i_gain=10.0, output_limit=math.inf)
    for _ in range(50):
        ctl.update(1.0, 0.0, 0.0, 0.0, 0.0)
    assert ctl.components()["i"] == pytest.approx(50.0)


def test_integrator_limit_bounds_the_integral() -> None:
    ctl = make(1.0, i_gain=1.0, max_error_i=0.002, output_limit=math.inf)
    for _ in range(10):
        ctl.update(0.0, 0.0, 0.0, -1e-3, 0.0)
    assert ctl.components()["i"] == pytest.approx(0.002)


def test_reset_clears_integrator_and_saturation() -> None:
    ctl = make(0.1, p_gain=1.0, i_gain=10.0, output_limit=0.5)
    ctl.update(1.0, 0.0, 0.0, 0.0, 0.0)
    ctl.reset()
    assert not ctl.saturated
    assert ctl.update(0.0, 0.0, 0.0, 0.0, 0.0) == 0.0


def test_pid_has_no_estimates() -> None:
    ctl = make()
    assert ctl.params() == {}
    ctl.set_params({})
    ctl.reset_params()
    with pytest.raises(ConfigError) as info:
        ctl.set_params({"m_hat": 1.0})
    assert info.value.key == "params.m_hat"


@pytest.mark.parametrize("index", range(5))
def test_non_finite_input_raises_control_error(index: int) -> None:
    ctl = make(p_gain=1.0, d_gain=0.1, ff1=1.0, ff2=0.1)
    args = [0.1, 0.01, 0.0, 0.1, 0.01]
    args[index] = math.nan
    with pytest.raises(ControlError):
        ctl.update(*args)
