"""make_controller, presets, the paper's unit reading, the PID rule, ConfigError keys."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import pytest

from asmcd.control import (
    NOMINAL_RIG,
    AsmcConfig,
    AsmcController,
    PidController,
    make_controller,
    paper_gains,
    pid_gains,
    preset_names,
    resolve_preset,
    rig_numbers,
)
from asmcd.control.presets import (
    PAPER_GAINS,
    AsmcTuning,
    asmc_tuned_values,
    velocity_gains_m_per_s,
)
from asmcd.errors import ConfigError


def test_preset_names_per_kind() -> None:
    assert preset_names("asmc") == ["paper", "tuned-100ms", "tuned-1ms"]
    assert preset_names("pid") == ["tuned-100ms", "tuned-1ms"]


@pytest.mark.parametrize(("period_s", "expected"), [
    (0.001, "tuned-1ms"), (0.0005, "tuned-1ms"), (0.005, "tuned-1ms"), (0.0099, "tuned-1ms"),
    (0.01, "tuned-100ms"), (0.02, "tuned-100ms"), (0.1, "tuned-100ms"), (1.0, "tuned-100ms"),
])
def test_no_preset_picks_the_nearest_tuned_preset_in_log_distance(period_s: float,
                                                                  expected: str) -> None:
    for kind in ("asmc", "pid"):
        assert resolve_preset(kind, period_s).name == expected


def test_make_controller_builds_each_kind_with_its_period() -> None:
    asmc = make_controller("asmc", 0.001)
    pid = make_controller("pid", 0.1, "tuned-100ms")
    assert isinstance(asmc, AsmcController)
    assert isinstance(pid, PidController)
    assert asmc.period_s == 0.001
    assert pid.period_s == 0.1
    assert not asmc.saturated


def test_overrides_replace_preset_values() -> None:
    ctl = make_controller("asmc", 0.1, "paper", {"gamma_m": 0, "eta_source": "measured"})
    assert isinstance(ctl, AsmcController)
    assert ctl.config.gamma_m == 0.0
    assert isinstance(ctl.config.gamma_m, float)
    assert ctl.config.eta_source == "measured"
    assert ctl.config.k_d == pytest.approx(37.8)


BAD_OVERRIDES: list[tuple[str, dict[str, Any], str]] = [
    ("asmc", {"gamma_x": 1.0}, "controller.gamma_x"),
    ("asmc", {"gamma_m": -1.0}, "controller.gamma_m"),
    ("asmc", {"gamma_d": math.nan}, "controller.gamma_d"),
    ("asmc", {"k_d": math.inf}, "controller.k_d"),
    ("asmc", {"k_d": "10"}, "controller.k_d"),
    ("asmc", {"k_d": True}, "controller.k_d"),
    ("asmc", {"lambda_per_s": 0.0}, "controller.lambda_per_s"),
    ("asmc", {"eta_source": "sometimes"}, "controller.eta_source"),
    ("asmc", {"desired_compensation": 1}, "controller.desired_compensation"),
    ("asmc", {"output_limit": 0.0}, "controller.output_limit"),
    ("asmc", {"m_hat_init": -1.0}, "controller.m_hat_init"),
    ("asmc", {"d_hat_min": 5.0, "d_hat_max": 4.0}, "controller.d_hat_min"),
    ("asmc", {"fc_hat_max": 0.001, "fc_pos_hat_init": 0.01}, "controller.fc_pos_hat_init"),
    ("asmc", {"rest_offset": True, "offset_hat_init": 2.0}, "controller.offset_hat_init"),
    ("asmc", {"adapt_dead_zone_m_per_s": -1e-6}, "controller.adapt_dead_zone_m_per_s"),
    ("asmc", {"period_s": 0.1}, "controller.period_s"),
    ("pid", {"p_gain": -1.0}, "controller.p_gain"),
    ("pid", {"deadband_m": math.nan}, "controller.deadband_m"),
    ("pid", {"bias": math.inf}, "controller.bias"),
    ("pid", {"gamma_m": 1.0}, "controller.gamma_m"),
    ("pid", {"output_limit": -1.0}, "controller.output_limit"),
]


@pytest.mark.parametrize(("kind", "overrides", "key"), BAD_OVERRIDES)
def test_bad_overrides_name_the_key(kind: str, overrides: dict[str, Any], key: str) -> None:
    with pytest.raises(ConfigError) as info:
        make_controller(kind, 0.001, None, overrides)
    assert info.value.key == key
    assert key in str(info.value)


@pytest.mark.parametrize(("args", "key"), [
    (("fuzzy", 0.001, None), "controller.kind"),
    (("asmc", 0.001, "nope"), "controller.preset"),
    (("pid", 0.001, "paper"), "controller.preset"),
    (("asmc", 0.0, None), "controller.period_s"),
    (("asmc", math.nan, None), "controller.period_s"),
    (("pid", -1.0, None), "controller.period_s"),
])
def test_bad_arguments_name_the_key(args: tuple[str, float, str | None], key: str) -> None:
    with pytest.raises(ConfigError) as info:
        make_controller(*args)
    assert info.value.key == key


def test_paper_gains_in_the_mm_percent_reading() -> None:
    gains = paper_gains()
    assert gains["k_d"] == pytest.approx(37.8)
    assert gains["lambda_per_s"] == pytest.approx(0.871)
    assert gains["gamma_m"] == pytest.approx(3.4e5)
    assert gains["gamma_d"] == pytest.approx(6.8e4)
    assert gains["gamma_fc_pos"] == pytest.approx(0.032)
    assert gains["gamma_fc_neg"] == pytest.approx(0.038)
    # the bandwidth argument of the reading: K_D lambda Kv ~ 6.6 rad/s with Kv = 0.2 m/s
    assert gains["k_d"] * gains["lambda_per_s"] * 0.2 == pytest.approx(6.58, abs=0.01)
    assert paper_gains("si")["k_d"] == pytest.approx(3.78)
    assert paper_gains("mm-volt")["k_d"] == pytest.approx(378.0)
    with pytest.raises(ConfigError):
        paper_gains("furlongs")


def test_paper_gains_in_paper_units_give_the_same_physical_command() -> None:
    """A controller run in mm and percent with the raw gains commands the same spool
    opening, cycle after cycle (adaptation included), as the converted one in SI."""
    free = {"output_limit": math.inf, "m_hat_min": -math.inf, "d_hat_min": -math.inf,
            "fc_hat_min": -math.inf, "eta_source": "measured"}
    raw = AsmcController(AsmcConfig(**PAPER_GAINS, **free,  # type: ignore[arg-type]
                                    d_hat_init=0.05, fc_pos_hat_init=0.3), 0.1)
    si = AsmcController(AsmcConfig(**paper_gains(), **free,  # type: ignore[arg-type]
                                   d_hat_init=0.05 * 10.0, fc_pos_hat_init=0.3 / 100.0), 0.1)
    samples = [(0.10, 0.002, 0.001, 0.1003, 0.0021), (0.11, 0.002, 0.0, 0.1097, 0.0018),
               (0.12, -0.001, -0.002, 0.1205, -0.0012), (0.12, 0.0, 0.0, 0.1201, 0.0)]
    for x_d, v_d, a_d, x, v in samples * 3:
        u_percent = raw.update(1e3 * x_d, 1e3 * v_d, 1e3 * a_d, 1e3 * x, 1e3 * v)
        u = si.update(x_d, v_d, a_d, x, v)
        assert u_percent / 100.0 == pytest.approx(u, rel=1e-9, abs=1e-15)
    assert si.params()["m_hat"] == pytest.approx(raw.params()["m_hat"] * 10.0, rel=1e-9)
    assert si.params()["fc_neg_hat"] == pytest.approx(raw.params()["fc_neg_hat"] / 100.0,
                                                      rel=1e-9)


def test_velocity_gains_solve_the_unloaded_flow_balance() -> None:
    area_a, area_b = 1.963e-3, 1.348e-3
    kv_extend, kv_retract = velocity_gains_m_per_s(3.333e-4, 3.5e6, 10e6, 0.2e6, area_a, area_b)
    k = 3.333e-4 / math.sqrt(3.5e6)
    # extending at full opening: Q_A through P->A and Q_B through B->T, no net force
    p_a = 10e6 - (area_a * kv_extend / k) ** 2
    p_b = 0.2e6 + (area_b * kv_extend / k) ** 2
    assert p_a * area_a == pytest.approx(p_b * area_b, rel=1e-9)
    p_b = 10e6 - (area_b * kv_retract / k) ** 2
    p_a = 0.2e6 + (area_a * kv_retract / k) ** 2
    assert p_b * area_b == pytest.approx(p_a * area_a, rel=1e-9)
    assert kv_extend == pytest.approx(0.248, abs=1e-3)
    assert kv_retract == pytest.approx(0.204, abs=1e-3)


def test_nominal_rig_matches_the_shipped_rig_parameters() -> None:
    params_module = pytest.importorskip("asmcd.sim.params")
    numbers = rig_numbers(params_module.load_rig_params())
    for field in dataclasses.fields(numbers):
        assert getattr(numbers, field.name) == pytest.approx(getattr(NOMINAL_RIG, field.name),
                                                             rel=1e-3), field.name


def test_pid_rule_is_a_function_of_the_rig_and_the_period() -> None:
    fast = pid_gains(0.001)
    slow = pid_gains(0.1)
    inverse_kv = NOMINAL_RIG.mean_inverse_velocity_gain_s_per_m
    assert fast["ff1"] == slow["ff1"] == pytest.approx(inverse_kv)
    # 1 ms: limited by the oil column (omega_h / 10); 100 ms: by the sampling (0.5 / T)
    assert fast["p_gain"] == pytest.approx(NOMINAL_RIG.hydraulic_natural_frequency_rad_s / 10.0
                                           * inverse_kv)
    assert slow["p_gain"] == pytest.approx(5.0 * inverse_kv)
    assert make_controller("pid", 0.1).config.p_gain == pytest.approx(  # type: ignore[attr-defined]
        slow["p_gain"])


def test_gamma_list_override_sets_the_diagonal() -> None:
    ctl = make_controller("asmc", 0.1, "paper", {"gamma": [1, 2.0, 3, 4]})
    assert isinstance(ctl, AsmcController)
    c = ctl.config
    assert (c.gamma_m, c.gamma_d, c.gamma_fc_pos, c.gamma_fc_neg) == (1.0, 2.0, 3.0, 4.0)


@pytest.mark.parametrize(("overrides", "key"), [
    ({"gamma": [1.0, 2.0, 3.0]}, "controller.gamma"),
    ({"gamma": "1 2 3 4"}, "controller.gamma"),
    ({"gamma": [1.0, 2.0, "x", 4.0]}, "controller.gamma[2]"),
    ({"gamma": [1.0, 2.0, 3.0, 4.0], "gamma_d": 5.0}, "controller.gamma_d"),
    ({"gamma": [1.0, -2.0, 3.0, 4.0]}, "controller.gamma_d"),
])
def test_bad_gamma_lists_name_the_key(overrides: dict[str, Any], key: str) -> None:
    with pytest.raises(ConfigError) as info:
        make_controller("asmc", 0.1, "paper", overrides)
    assert info.value.key == key


def test_tuned_values_follow_their_named_numbers() -> None:
    tuning = AsmcTuning(bandwidth_rad_s=30.0, k_d=0.1, friction_rate=1000.0,
                        velocity_rate=2.0e5, offset_rate=50.0, dead_zone_m=3e-6)
    values = asmc_tuned_values(0.002, tuning)
    d_nominal = NOMINAL_RIG.mean_inverse_velocity_gain_s_per_m
    lam = values["lambda_per_s"]
    assert values["k_d"] * lam == pytest.approx(30.0 * d_nominal)
    assert values["gamma_fc_pos"] * lam == pytest.approx(1000.0)
    assert values["gamma_d"] * lam == values["gamma_d_asym"] * lam == pytest.approx(2.0e5)
    assert values["gamma_offset"] * lam == pytest.approx(50.0)
    assert values["rest_offset"] is True
    assert values["adapt_dead_zone_m_per_s"] == pytest.approx(3e-6 * lam)
    assert values["m_hat_init"] == pytest.approx(d_nominal * (NOMINAL_RIG.valve_lag_s + 0.001))
    assert values["d_asym_hat_init"] < 0.0          # retracting is slower: larger 1/Kv
    AsmcConfig(**values).validate()
    assert "rest_offset" not in asmc_tuned_values(0.002, dataclasses.replace(tuning,
                                                                             offset_rate=0.0))
