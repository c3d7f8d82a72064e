"""The alpha-beta velocity estimator: ramps, quantisation, stale and invalid samples."""

from __future__ import annotations

import math
import random

import pytest
from hypothesis import given
from hypothesis import strategies as st

from asmcd.errors import ConfigError
from asmcd.estimate import VelocityEstimator, default_bandwidth_rad_s, ramp_figures

COUNT_M = 5e-6
SLOW_M_PER_S = 0.1 / 60.0          # 100 mm/min


def quantise(position_m: float) -> float:
    return round(position_m / COUNT_M) * COUNT_M


@given(speed=st.floats(-0.2, 0.2), start=st.floats(0.0, 0.5))
def test_exact_ramp_is_tracked_without_steady_state_error(speed: float, start: float) -> None:
    est = VelocityEstimator(0.001, COUNT_M)
    est.reset(start)
    for k in range(400):
        x, v = est.update(start + speed * k * 0.001, k * 0.001)
    assert v == pytest.approx(speed, abs=1e-6 + 1e-4 * abs(speed))
    assert x == pytest.approx(start + speed * 0.399, abs=1e-9)


@pytest.mark.parametrize("period_s", [0.001, 0.1])
def test_quantised_slow_ramp_interpolates_between_counts(period_s: float) -> None:
    figures = ramp_figures(period_s, SLOW_M_PER_S, COUNT_M)
    # position better than half a count; velocity within a few percent of the speed
    assert figures["position_max_m"] < 0.5 * COUNT_M
    assert figures["velocity_rms_m_per_s"] < 0.025 * SLOW_M_PER_S
    # the raw difference is either 0 or one count per period: far worse
    assert figures["velocity_max_m_per_s"] < 0.35 * COUNT_M / period_s


def test_noise_counts_are_rejected_far_better_than_by_differencing() -> None:
    rng = random.Random(7)
    est = VelocityEstimator(0.001, COUNT_M)
    est.reset(0.1)
    previous = 0.1
    est_sq = diff_sq = 0.0
    n = 0
    for k in range(1, 5000):
        t = k * 0.001
        meas = quantise(0.1 + SLOW_M_PER_S * t) + COUNT_M * rng.choice((-1, 0, 0, 1))
        _, v = est.update(meas, t)
        if k > 500:
            est_sq += (v - SLOW_M_PER_S) ** 2
            diff_sq += ((meas - previous) / 0.001 - SLOW_M_PER_S) ** 2
            n += 1
        previous = meas
    assert math.sqrt(est_sq / n) < 0.05 * math.sqrt(diff_sq / n)


def test_stale_sample_returns_the_last_estimate_unchanged() -> None:
    est = VelocityEstimator(0.001, COUNT_M)
    est.reset(0.0)
    for k in range(300):
        last = est.update(0.01 * k * 0.001, k * 0.001)
    again = est.update(123.0, 299 * 0.001)       # same stamp: not a new reading
    older = est.update(123.0, 10 * 0.001)
    nan_stamp = est.update(123.0, math.nan)
    assert again == last == older == nan_stamp
    assert est.stale_count == 3
    _, v = est.update(0.01 * 0.300, 0.300)
    assert v == pytest.approx(0.01, rel=1e-3)


def test_invalid_sample_coasts_at_the_estimated_velocity() -> None:
    est = VelocityEstimator(0.001, COUNT_M)
    est.reset(0.0)
    for k in range(300):
        x, v = est.update(0.02 * k * 0.001, k * 0.001)
    x_nan, v_nan = est.update(math.nan, 0.300)
    assert v_nan == v
    assert x_nan == pytest.approx(x + 0.001 * v)
    x_inf, _ = est.update(math.inf, 0.301)
    assert x_inf == pytest.approx(x + 0.002 * v)
    assert est.invalid_count == 2
    x_ok, v_ok = est.update(0.02 * 0.302, 0.302)
    assert x_ok == pytest.approx(0.02 * 0.302, abs=1e-9)
    assert v_ok == pytest.approx(0.02, rel=1e-6)


def test_irregular_sample_intervals_give_the_right_velocity() -> None:
    """The readout delivers every ~5.2 ms to a 1 kHz loop: the stamps carry the interval."""
    est = VelocityEstimator(0.001, COUNT_M)
    est.reset(0.2)
    t = 0.0
    rng = random.Random(3)
    for _ in range(300):
        t += rng.choice((0.005, 0.0052, 0.006))
        _, v = est.update(0.2 - 0.05 * t, t)
    assert v == pytest.approx(-0.05, rel=1e-4)


def test_first_sample_after_reset_sets_the_position() -> None:
    est = VelocityEstimator(0.001, COUNT_M)
    est.reset(0.0)
    assert est.update(0.3, 12.5) == (0.3, 0.0)
    est.reset(0.1)
    assert est.update(math.nan, 1.0) == (0.1, 0.0)
    assert est.update(0.2, 1.001) == (0.2, 0.0)


def test_default_bandwidth_follows_the_period() -> None:
    assert default_bandwidth_rad_s(0.001) == 100.0
    assert default_bandwidth_rad_s(0.01) == pytest.approx(50.0)
    assert default_bandwidth_rad_s(0.1) == pytest.approx(5.0)
    assert VelocityEstimator(0.1, COUNT_M).bandwidth_rad_s == pytest.approx(5.0)
    assert VelocityEstimator(0.001, COUNT_M, bandwidth_rad_s=50.0).bandwidth_rad_s == 50.0


@pytest.mark.parametrize(("kwargs", "key"), [
    ({"period_s": 0.0, "resolution_m": COUNT_M}, "estimator.period_s"),
    ({"period_s": 0.001, "resolution_m": -1.0}, "estimator.resolution_m"),
    ({"period_s": 0.001, "resolution_m": COUNT_M, "bandwidth_rad_s": math.inf},
     "estimator.bandwidth_rad_s"),
    ({"period_s": 0.001, "resolution_m": COUNT_M, "bandwidth_rad_s": "fast"},
     "estimator.bandwidth_rad_s"),
    ({"period_s": 0.001, "resolution_m": COUNT_M, "bandwith_rad_s": 50.0},
     "estimator.bandwith_rad_s"),
])
def test_bad_options_name_the_key(kwargs: dict[str, float], key: str) -> None:
    with pytest.raises(ConfigError) as info:
        VelocityEstimator(**kwargs)
    assert info.value.key == key
