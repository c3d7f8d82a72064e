"""The axis state machine and its supervisor, cycle by cycle with explicit time."""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping

import pytest

from asmcd.axis import (
    Axis,
    AxisLimits,
    AxisState,
    CommandRejected,
    Disable,
    Enable,
    QuickStop,
    Reset,
    ResetAdaptation,
    RunProgram,
    Stop,
)
from asmcd.errors import ConfigError, ControlError
from asmcd.trajectory import Move
from drivers.base import EncoderSample, ValveState, ValveStatus

PERIOD_S = 0.01


class ProportionalController:
    """A stand-in controller: u = -k (x - x_d) + v_d / gain, with a call log."""

    period_s = PERIOD_S
    saturated = False

    def __init__(self) -> None:
        self.calls: list[tuple[float, float, float, float, float]] = []
        self.resets = 0
        self.param_resets = 0
        self.fail_next = False

    def update(self, x_d_m: float, v_d_m_per_s: float, a_d_m_per_s2: float,
               position_m: float, velocity_m_per_s: float) -> float:
        self.calls.append((x_d_m, v_d_m_per_s, a_d_m_per_s2, position_m, velocity_m_per_s))
        if self.fail_next:
            raise ControlError("non-finite estimate d_hat")
        return -10.0 * (position_m - x_d_m)

    def reset(self) -> None:
        self.resets += 1

    def components(self) -> dict[str, float]:
        return {}

    def params(self) -> dict[str, float]:
        return {"m_hat": 1.0}

    def set_params(self, values: Mapping[str, float]) -> None:
        pass

    def reset_params(self) -> None:
        self.param_resets += 1


class PassThroughEstimator:
    def __init__(self) -> None:
        self.updates = 0

    def reset(self, position_m: float) -> None:
        pass

    def update(self, position_m: float, stamp_s: float) -> tuple[float, float]:
        self.updates += 1
        return position_m, 0.0


LIMITS = AxisLimits(min_position_m=0.0, max_position_m=0.6, max_speed_m_per_s=0.2,
                    following_error_m=0.005, min_following_error_m=0.001,
                    encoder_stale_s=0.05, encoder_max_bad_cycles=3)
ACTIVE = ValveStatus(ValveState.ACTIVE, 0.0, 0.0)
HOLD = ValveStatus(ValveState.HOLD, 0.0, 0.0)


class Bench:
    """Drives an axis with explicit time, samples and valve status."""

    def __init__(self) -> None:
        self.controller = ProportionalController()
        self.estimator = PassThroughEstimator()
        self.axis = Axis(self.controller, self.estimator, LIMITS)  # type: ignore[arg-type]
        self.t_s = 0.0
        self.seq = 0
        self.position_m = 0.1
        self.valve = HOLD

    def step(self, sample: EncoderSample | None = None, valve: ValveStatus | None = None,
             overrun_fault: bool = False) -> None:
        if sample is None:
            self.seq += 1
            sample = EncoderSample(self.position_m, self.t_s, self.seq, True)
        self.axis.cycle(self.t_s, sample, valve or self.valve, overrun_fault)
        if self.axis.state.enabled:
            self.valve = ACTIVE
        self.t_s += PERIOD_S

    def enabled(self) -> Bench:
        self.step()
        self.axis.request(Enable())
        self.step()
        assert self.axis.state is AxisState.HOLDING
        return self


def test_starting_becomes_disabled_once_encoder_and_valve_report() -> None:
    bench = Bench()
    bench.step(sample=EncoderSample(math.nan, -math.inf, -1, False, "no sample yet"))
    assert bench.axis.state is AxisState.STARTING
    bench.step()
    assert bench.axis.state is AxisState.DISABLED
    assert bench.axis.output_safe


def test_commands_are_refused_while_starting() -> None:
    bench = Bench()
    ticket = bench.axis.request(Enable())
    bench.step(sample=EncoderSample(math.nan, -math.inf, -1, False, "no sample yet"))
    assert ticket.done and ticket.error is not None and "starting" in ticket.error


def test_enable_holds_the_measured_position_without_a_jump() -> None:
    bench = Bench().enabled()
    x_d, v_d, _, x, _ = bench.controller.calls[-1]
    assert x_d == x == pytest.approx(0.1)
    assert v_d == 0.0
    assert bench.axis.output_u == 0.0 and not bench.axis.output_safe
    assert bench.controller.resets == 1


def test_move_follows_the_profile_then_holds_at_the_target() -> None:
    bench = Bench().enabled()
    bench.axis.request(RunProgram((Move(to_m=0.11, duration_s=0.1),)))
    bench.step()
    assert bench.axis.state is AxisState.MOVING
    for _ in range(12):
        bench.position_m = bench.axis.x_d_m if not math.isnan(bench.axis.x_d_m) else 0.1
        bench.step()
    assert bench.axis.state is AxisState.HOLDING
    assert bench.axis.x_d_m == pytest.approx(0.11)
    assert bench.axis.moves_completed == 1


def test_move_beyond_the_soft_limits_is_rejected_and_nothing_changes() -> None:
    bench = Bench().enabled()
    with pytest.raises(CommandRejected, match="soft limits"):
        bench.axis.request(RunProgram((Move(to_m=0.7, duration_s=1.0),)))
    with pytest.raises(CommandRejected, match="max_speed"):
        bench.axis.request(RunProgram((Move(to_m=0.5, average_speed_m_per_s=1.0),)))
    bench.step()
    assert bench.axis.state is AxisState.HOLDING


def test_move_while_disabled_is_refused_through_the_ticket() -> None:
    bench = Bench()
    bench.step()
    ticket = bench.axis.request(RunProgram((Move(to_m=0.2, duration_s=1.0),)))
    bench.step()
    assert ticket.error is not None and "enable" in ticket.error
    assert bench.axis.state is AxisState.DISABLED


def test_stop_decelerates_to_rest_then_holds() -> None:
    bench = Bench().enabled()
    bench.axis.request(RunProgram((Move(to_m=0.5, duration_s=4.0),)))
    for _ in range(100):
        bench.position_m = bench.axis.x_d_m if bench.axis.state is AxisState.MOVING else 0.1
        bench.step()
    v_before = bench.axis.v_d_m_per_s
    assert v_before > 0.05
    bench.axis.request(Stop())
    speeds = []
    for _ in range(400):
        bench.position_m = bench.axis.x_d_m
        bench.step()
        speeds.append(bench.axis.v_d_m_per_s)
        if bench.axis.state is AxisState.HOLDING:
            break
    assert bench.axis.state is AxisState.HOLDING
    assert all(b <= a + 1e-12 for a, b in itertools.pairwise(speeds))
    assert bench.axis.x_d_m < 0.5


def test_quick_stop_holds_the_measured_position_now() -> None:
    bench = Bench().enabled()
    bench.axis.request(RunProgram((Move(to_m=0.5, duration_s=4.0),)))
    for _ in range(50):
        bench.position_m = bench.axis.x_d_m if bench.axis.state is AxisState.MOVING else 0.1
        bench.step()
    here = bench.position_m
    bench.axis.request(QuickStop())
    bench.step()
    assert bench.axis.state is AxisState.HOLDING
    assert bench.axis.x_d_m == pytest.approx(here)
    assert bench.axis.v_d_m_per_s == 0.0


def test_disable_puts_the_valve_in_its_safe_state_in_the_same_cycle() -> None:
    bench = Bench().enabled()
    bench.axis.request(Disable())
    bench.step()
    assert bench.axis.state is AxisState.DISABLED
    assert bench.axis.output_safe


@pytest.mark.parametrize(("case", "code"), [
    ("encoder_invalid", "encoder"),
    ("encoder_stale", "encoder"),
    ("valve_fault_state", "valve"),
    ("valve_driver_fault", "valve"),
    ("valve_not_active", "valve"),
    ("position_beyond_limit", "limit"),
    ("following_error", "following_error"),
    ("non_finite", "non_finite"),
    ("overrun", "overrun"),
])
def test_every_fault_gives_the_safe_output_in_the_cycle_it_is_detected(case: str,
                                                                       code: str) -> None:
    bench = Bench().enabled()
    for _ in range(20):
        bench.step()
    if case == "encoder_invalid":
        for _ in range(LIMITS.encoder_max_bad_cycles):
            assert bench.axis.state is AxisState.HOLDING
            bench.step(sample=EncoderSample(math.nan, bench.t_s, bench.seq, False, "unit '?'"))
    elif case == "encoder_stale":
        old = EncoderSample(0.1, bench.t_s - 1.0, bench.seq + 1, True)
        for _ in range(LIMITS.encoder_max_bad_cycles):
            bench.step(sample=old)
    elif case == "valve_fault_state":
        bench.step(valve=ValveStatus(ValveState.FAULT_HOLD, 0.0, bench.t_s))
    elif case == "valve_driver_fault":
        bench.step(valve=ValveStatus(ValveState.ACTIVE, 0.0, bench.t_s,
                                     fault="heartbeat lost for 0.3 s"))
    elif case == "valve_not_active":
        bench.step(valve=HOLD)
    elif case == "position_beyond_limit":
        bench.position_m = 0.61
        bench.step()
    elif case == "following_error":
        bench.position_m = 0.1 + 0.0011
        bench.step()
        assert bench.axis.peak_following_error_m == pytest.approx(0.0011)
    elif case == "non_finite":
        bench.controller.fail_next = True
        bench.step()
    elif case == "overrun":
        bench.step(overrun_fault=True)
    assert bench.axis.state is AxisState.FAULT
    assert bench.axis.output_safe and bench.axis.output_u == 0.0
    assert bench.axis.fault is not None and bench.axis.fault.code == code
    assert bench.axis.fault.reason
    events = bench.axis.drain_events()
    assert any(e["event"] == "fault" and e["code"] == code for e in events)


def test_a_single_bad_sample_inside_the_streak_does_not_fault() -> None:
    bench = Bench().enabled()
    bench.step(sample=EncoderSample(math.nan, bench.t_s, bench.seq, False, "garbage"))
    bench.step()
    assert bench.axis.state is AxisState.HOLDING
    # the invalid sample never reached the estimator
    assert all(not math.isnan(call[3]) for call in bench.controller.calls)


def test_fault_is_latched_until_reset_and_reset_needs_the_cause_gone() -> None:
    bench = Bench().enabled()
    bench.position_m = 0.61
    bench.step()
    assert bench.axis.state is AxisState.FAULT
    bench.position_m = 0.61
    refused = bench.axis.request(Reset())
    bench.step()
    assert refused.error is not None and "soft limits" in refused.error
    assert bench.axis.state is AxisState.FAULT
    enable = bench.axis.request(Enable())
    bench.step()
    assert enable.error is not None and "reset first" in enable.error
    bench.position_m = 0.3
    accepted = bench.axis.request(Reset())
    bench.step()
    assert accepted.done and accepted.error is None
    assert bench.axis.state is AxisState.DISABLED
    assert bench.axis.fault is None


def test_reset_of_a_valve_fault_asks_the_valve_for_a_fault_reset() -> None:
    bench = Bench().enabled()
    bench.step(valve=ValveStatus(ValveState.FAULT_HOLD, 0.0, bench.t_s))
    ticket = bench.axis.request(Reset())
    bench.step(valve=ValveStatus(ValveState.FAULT_HOLD, 0.0, bench.t_s))
    assert bench.axis.valve_reset_requested and not ticket.done
    bench.step(valve=HOLD)
    assert ticket.done and ticket.error is None
    assert bench.axis.state is AxisState.DISABLED


def test_reset_adaptation_is_refused_while_moving() -> None:
    bench = Bench().enabled()
    bench.axis.request(ResetAdaptation())
    bench.step()
    assert bench.controller.param_resets == 1
    bench.axis.request(RunProgram((Move(to_m=0.5, duration_s=4.0),)))
    bench.step()
    ticket = bench.axis.request(ResetAdaptation())
    bench.position_m = bench.axis.x_d_m
    bench.step()
    assert ticket.error is not None and "moving" in ticket.error


def test_following_error_limit_grows_with_the_desired_speed() -> None:
    bench = Bench().enabled()
    bench.axis.request(RunProgram((Move(to_m=0.5, duration_s=3.0),)))
    bench.step()
    start_s = bench.t_s - PERIOD_S
    while bench.t_s - start_s < 1.7:
        # near the cubic's peak speed (0.2 m/s) lag 2 mm more than one cycle's travel:
        # above min_following_error_m (1 mm), below following_error_m (5 mm) at full speed
        lag_m = 0.002 if bench.t_s - start_s > 1.3 else 0.0
        bench.position_m = bench.axis.x_d_m + bench.axis.v_d_m_per_s * PERIOD_S - lag_m
        bench.step()
    assert bench.axis.state is AxisState.MOVING
    assert bench.axis.peak_following_error_m == pytest.approx(0.002, abs=1e-4)
    bench.position_m = bench.axis.x_d_m - 0.006
    bench.step()
    assert bench.axis.state is AxisState.FAULT


def test_invalid_limits_name_the_key() -> None:
    with pytest.raises(ConfigError) as info:
        AxisLimits(min_position_m=0.5, max_position_m=0.1, max_speed_m_per_s=0.1,
                   following_error_m=0.01, min_following_error_m=0.001, encoder_stale_s=0.1)
    assert info.value.key == "axis.max_position_m"


def test_each_move_of_a_program_reports_its_measured_errors() -> None:
    bench = Bench().enabled()
    bench.axis.request(RunProgram((Move(to_m=0.101, duration_s=1.0, dwell_s=0.2),
                                   Move(to_m=0.1, duration_s=1.0))))
    lag_m = 0.0002
    for _ in range(250):
        moving = bench.axis.state is AxisState.MOVING
        bench.position_m = (bench.axis.x_d_m + bench.axis.v_d_m_per_s * PERIOD_S - lag_m
                            if moving else 0.1)
        bench.step()
    done = [e for e in bench.axis.drain_events() if e["event"] == "move_done"]
    assert [e["index"] for e in done] == [0, 1]
    assert all(e["completed"] for e in done)
    assert done[0]["to_m"] == 0.101 and done[1]["to_m"] == 0.1
    for event in done:
        assert event["max_abs_error_m"] == pytest.approx(lag_m, rel=0.05)
        assert event["rms_error_m"] <= event["max_abs_error_m"]


def test_a_fault_mid_move_reports_the_move_as_not_completed() -> None:
    bench = Bench().enabled()
    bench.axis.request(RunProgram((Move(to_m=0.2, duration_s=1.0),)))
    for _ in range(10):
        bench.position_m = bench.axis.x_d_m if bench.axis.state is AxisState.MOVING else 0.1
        bench.step()
    bench.position_m = 0.3
    bench.step()
    done = [e for e in bench.axis.drain_events() if e["event"] == "move_done"]
    assert len(done) == 1 and done[0]["completed"] is False
