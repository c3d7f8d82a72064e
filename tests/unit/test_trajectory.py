"""Trajectories: boundary conditions (eq. 10), continuity, holds, validation."""

from __future__ import annotations

import math

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from asmcd.errors import ConfigError
from asmcd.trajectory import Move, Program, SineReference


def _numeric_derivative(f: object, t_s: float, h_s: float) -> float:
    assert callable(f)
    return float((f(t_s + h_s) - f(t_s - h_s)) / (2.0 * h_s))


@pytest.mark.parametrize("profile", ["cubic", "quintic"])
def test_move_meets_boundary_conditions_at_zero_and_tf(profile: str) -> None:
    program = Program(0.05, [Move(to_m=0.35, duration_s=180.0, profile=profile)])
    x0, v0, a0 = program.sample(0.0)
    xf, vf, af = program.sample(180.0)
    assert (x0, v0) == (0.05, 0.0)
    assert xf == pytest.approx(0.35, abs=1e-15)
    assert vf == 0.0 and af == 0.0
    if profile == "quintic":
        assert a0 == 0.0
        # just inside the end, the acceleration tends to zero too
        peak_a = 5.78 * 0.3 / 180.0**2
        assert abs(program.sample(180.0 - 1e-6)[2]) < 1e-6 * peak_a
    else:
        assert a0 == pytest.approx(6.0 * 0.3 / 180.0**2)
        assert program.sample(180.0 - 1e-9)[2] == pytest.approx(-6.0 * 0.3 / 180.0**2)


def test_cubic_matches_eq10_coefficients() -> None:
    tf_s, d_m = 60.0, 0.1
    program = Program(0.05, [Move(to_m=0.15, duration_s=tf_s)])
    x2, x3 = 3.0 * d_m / tf_s**2, -2.0 * d_m / tf_s**3
    for t_s in (1.0, 17.3, 30.0, 59.0):
        assert program.sample(t_s)[0] == pytest.approx(0.05 + x2 * t_s**2 + x3 * t_s**3,
                                                       abs=1e-15)


@pytest.mark.parametrize(("profile", "ratio"), [("cubic", 1.5), ("quintic", 1.875)])
def test_peak_velocity_is_the_profiles_multiple_of_the_mean(profile: str, ratio: float) -> None:
    speed = 1.0 / 600.0
    program = Program(0.05, [Move(to_m=0.55, average_speed_m_per_s=speed, profile=profile)])
    assert program.duration_s == pytest.approx(300.0)
    velocities = [program.sample(300.0 * k / 1000)[1] for k in range(1001)]
    assert max(velocities) == pytest.approx(ratio * speed, rel=1e-12)
    assert program.sample(150.0)[1] == pytest.approx(ratio * speed, rel=1e-12)


def test_downward_move_has_negative_velocity() -> None:
    program = Program(0.4, [Move(to_m=0.1, duration_s=3.0)])
    assert program.sample(1.5)[1] == pytest.approx(-1.5 * 0.3 / 3.0)
    assert program.sample(3.0)[0] == pytest.approx(0.1)


def test_reference_holds_start_before_zero_and_final_after_end() -> None:
    program = Program(0.05, [Move(to_m=0.15, duration_s=2.0, dwell_s=1.0),
                             Move(to_m=0.10, duration_s=1.0)])
    assert program.sample(-5.0) == (0.05, 0.0, 0.0)
    assert program.duration_s == 4.0
    assert program.sample(2.5) == (0.15, 0.0, 0.0)
    assert program.sample(4.0) == (0.10, 0.0, 0.0)
    assert program.sample(1e6) == (0.10, 0.0, 0.0)
    assert program.final_position_m == 0.10


def test_zero_length_move_is_a_dwell() -> None:
    by_speed = Program(0.2, [Move(to_m=0.2, average_speed_m_per_s=0.01, dwell_s=2.0),
                             Move(to_m=0.3, duration_s=1.0)])
    by_duration = Program(0.2, [Move(to_m=0.2, duration_s=2.0),
                                Move(to_m=0.3, duration_s=1.0)])
    for program in (by_speed, by_duration):
        assert program.segment_end_times_s == (2.0, 3.0)
        assert program.sample(1.0) == (0.2, 0.0, 0.0)
        assert program.sample(2.5)[0] == pytest.approx(0.25)


def test_segment_index_counts_a_move_with_its_dwell() -> None:
    program = Program(0.0, [Move(to_m=0.1, duration_s=1.0, dwell_s=0.5),
                            Move(to_m=0.2, duration_s=1.0, dwell_s=0.5)])
    assert program.segment_end_times_s == (1.5, 3.0)
    assert program.segment_targets_m == (0.1, 0.2)
    assert [program.segment_index(t) for t in (-1.0, 0.0, 1.2, 1.5, 2.9, 3.0, 9.0)] == [
        0, 0, 0, 1, 1, 1, 1]


move_st = st.builds(
    Move,
    to_m=st.floats(0.0, 0.6),
    duration_s=st.floats(0.01, 100.0),
    profile=st.sampled_from(["cubic", "quintic"]),
    dwell_s=st.sampled_from([0.0, 0.5]),
)


@settings(max_examples=60, deadline=None)
@given(start_m=st.floats(0.0, 0.6), moves=st.lists(move_st, min_size=1, max_size=5))
def test_program_is_continuous_at_every_segment_join(start_m: float, moves: list[Move]) -> None:
    program = Program(start_m, moves)
    t_s = 0.0
    joins: list[float] = []
    for move in moves:
        t_s += move.motion_duration_s(0.0)
        joins.append(t_s)
        t_s += move.dwell_s
        joins.append(t_s)
    eps = 1e-9
    peak_a = max(6.0 * 0.6 / m.motion_duration_s(0.0) ** 2 for m in moves)
    for t_join in joins:
        before, after = program.sample(t_join - eps), program.sample(t_join + eps)
        assert after[0] == pytest.approx(before[0], abs=1e-12)
        assert after[1] == pytest.approx(before[1], abs=2.0 * eps * peak_a + 1e-15)


@settings(max_examples=60, deadline=None)
@given(to_m=st.floats(0.0, 0.6), duration_s=st.floats(0.1, 300.0),
       profile=st.sampled_from(["cubic", "quintic"]), frac=st.floats(0.01, 0.99))
def test_velocity_and_acceleration_are_the_derivatives_of_position(
        to_m: float, duration_s: float, profile: str, frac: float) -> None:
    program = Program(0.3, [Move(to_m=to_m, duration_s=duration_s, profile=profile)])
    t_s, h_s = frac * duration_s, 1e-3 * duration_s
    peak_v = 2.0 * abs(to_m - 0.3) / duration_s
    peak_a = 6.0 * abs(to_m - 0.3) / duration_s**2
    _x, v, a = program.sample(t_s)
    assert v == pytest.approx(
        _numeric_derivative(lambda t: program.sample(t)[0], t_s, h_s), abs=1e-5 * peak_v + 1e-15)
    assert a == pytest.approx(
        _numeric_derivative(lambda t: program.sample(t)[1], t_s, h_s), abs=1e-4 * peak_a + 1e-15)


def test_sine_is_the_plain_sine_between_the_ramps() -> None:
    sine = SineReference(center_m=0.3, amplitude_m=0.02, frequency_hz=0.5, duration_s=10.0,
                         ramp_s=1.0)
    w = math.pi
    for t_s in (1.0, 2.3, 5.0, 8.9):
        x, v, a = sine.sample(t_s)
        assert x == pytest.approx(0.3 + 0.02 * math.sin(w * t_s), abs=1e-15)
        assert v == pytest.approx(0.02 * w * math.cos(w * t_s), abs=1e-15)
        assert a == pytest.approx(-0.02 * w * w * math.sin(w * t_s), abs=1e-15)


@pytest.mark.parametrize("t_corner", [0.0, 1.3, 8.7, 10.0])
def test_sine_ramp_keeps_velocity_and_acceleration_continuous(t_corner: float) -> None:
    sine = SineReference(center_m=0.3, amplitude_m=0.02, frequency_hz=0.5, duration_s=10.0,
                         ramp_s=1.3)
    eps = 1e-9
    before, after = sine.sample(t_corner - eps), sine.sample(t_corner + eps)
    for left, right in zip(before, after, strict=True):
        assert right == pytest.approx(left, abs=1e-8)
    if t_corner in (0.0, 10.0):
        assert sine.sample(t_corner) == (0.3, 0.0, 0.0)


@settings(max_examples=60, deadline=None)
@given(t_s=st.floats(0.001, 9.999), ramp_s=st.floats(0.1, 5.0))
def test_sine_derivatives_match_finite_differences(t_s: float, ramp_s: float) -> None:
    sine = SineReference(center_m=0.3, amplitude_m=0.02, frequency_hz=0.5, duration_s=10.0,
                         ramp_s=ramp_s)
    h_s = 1e-5
    # the jerk steps at the envelope's corners: difference quotients only between them
    assume(all(abs(t_s - corner) > 2 * h_s for corner in (0.0, ramp_s, 10.0 - ramp_s, 10.0)))
    _x, v, a = sine.sample(t_s)
    assert v == pytest.approx(_numeric_derivative(lambda t: sine.sample(t)[0], t_s, h_s),
                              abs=1e-8)
    assert a == pytest.approx(_numeric_derivative(lambda t: sine.sample(t)[1], t_s, h_s),
                              abs=1e-6)


@pytest.mark.parametrize(("kwargs", "key"), [
    ({"to_m": 0.1, "average_speed_m_per_s": 0.0}, "average_speed_m_per_s"),
    ({"to_m": 0.1, "average_speed_m_per_s": -1.0}, "average_speed_m_per_s"),
    ({"to_m": 0.1, "average_speed_m_per_s": math.nan}, "average_speed_m_per_s"),
    ({"to_m": 0.1, "duration_s": 0.0}, "duration_s"),
    ({"to_m": 0.1, "duration_s": math.inf}, "duration_s"),
    ({"to_m": math.nan, "duration_s": 1.0}, "to_m"),
    ({"to_m": 0.1, "duration_s": 1.0, "average_speed_m_per_s": 0.1}, "average_speed_m_per_s"),
    ({"to_m": 0.1}, ""),
    ({"to_m": 0.1, "duration_s": 1.0, "profile": "trapezoid"}, "profile"),
    ({"to_m": 0.1, "duration_s": 1.0, "dwell_s": -1.0}, "dwell_s"),
    ({"to_m": "0.1", "duration_s": 1.0}, "to_m"),
])
def test_invalid_move_raises_config_error_naming_the_key(kwargs: dict[str, object],
                                                         key: str) -> None:
    with pytest.raises(ConfigError) as info:
        Move(**kwargs)  # type: ignore[arg-type]
    assert info.value.key == key


def test_program_without_moves_is_rejected() -> None:
    with pytest.raises(ConfigError, match="moves"):
        Program(0.0, [])


@pytest.mark.parametrize(("kwargs", "key"), [
    ({"frequency_hz": 0.0}, "frequency_hz"),
    ({"amplitude_m": -0.1}, "amplitude_m"),
    ({"duration_s": math.nan}, "duration_s"),
    ({"ramp_s": 0.0}, "ramp_s"),
    ({"ramp_s": 6.0}, "ramp_s"),
])
def test_invalid_sine_raises_config_error_naming_the_key(kwargs: dict[str, float],
                                                         key: str) -> None:
    args = {"center_m": 0.3, "amplitude_m": 0.02, "frequency_hz": 0.5, "duration_s": 10.0,
            "ramp_s": 1.0} | kwargs
    with pytest.raises(ConfigError) as info:
        SineReference(**args)
    assert info.value.key == key
