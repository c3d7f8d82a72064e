"""Every fault of issue 4 section 3 reaches the safe output in the cycle it is detected.

Lock-step, virtual time, production drivers against the emulators; faults come from
the emulators' own injection hooks where they have one. For each fault the tests check
both ends of the detecting cycle (the axis latched FAULT with a reason and the cycle
called ``valve.safe``; the valve emulator is in HOLD / FAULT_HOLD with the spool
centred once it has taken that cycle's frame), that the loop keeps running (no
exception escapes), and that ``Reset`` is refused while the cause is present and
succeeds once it is gone.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import can
import pytest

from asmcd.axis import AxisState, Enable, Reset
from asmcd.control import Controller
from asmcd.errors import ControlError
from asmcd.estimate import VelocityEstimator
from asmcd.sim.plant import make_plant
from drivers import cia408_protocol as p
from drivers.base import EncoderSample, ValveState
from drivers.errors import DriverError
from tests.sil.conftest import COUNT_M, PERIOD_S, START_M, DisturbedPlant, SilStack, rig_params

Make = Callable[..., SilStack]

SAFE_VALVE_STATES = (ValveState.HOLD, ValveState.FAULT_HOLD)


class EstimatorSpy:
    """Records every sample handed to the velocity estimator, then passes it on."""

    def __init__(self, inner: VelocityEstimator) -> None:
        self.inner = inner
        self.seen: list[tuple[float, float]] = []

    def update(self, position_m: float, stamp_s: float) -> tuple[float, float]:
        self.seen.append((position_m, stamp_s))
        return self.inner.update(position_m, stamp_s)


class FailOnce:
    """The axis's controller, except that one armed update returns ``fail()`` instead."""

    def __init__(self, inner: Controller, fail: Callable[[], float]) -> None:
        self.inner = inner
        self.fail = fail
        self.armed = False

    def arm(self) -> None:
        self.armed = True

    def update(self, *args: float) -> float:
        if self.armed:
            self.armed = False
            return self.fail()
        return self.inner.update(*args)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


def is_fault(stack: SilStack) -> bool:
    return stack.axis.state is AxisState.FAULT


def inject_and_detect(stack: SilStack, inject: Callable[[SilStack], None],
                      max_cycles: int) -> int:
    """Hold, inject in a cycle's hook, run until FAULT; cycles from injection to detection."""
    stack.enable()
    stack.run_cycles(10)

    def once(s: SilStack) -> None:
        inject(s)
        s.hook = None

    stack.hook = once
    stack.run_cycles(1)
    injected = stack.cycles - 1
    stack.run_until(is_fault, max_cycles, "FAULT")
    return stack.cycles - 1 - injected


def assert_safe_in_detecting_cycle(stack: SilStack, code: str,
                                   valve_states: tuple[ValveState, ...] = SAFE_VALVE_STATES
                                   ) -> None:
    """The detecting cycle (the last one) faulted and sent the safe frame; the valve took it."""
    detecting = stack.last
    before = stack.records[-2]
    assert before.state is not AxisState.FAULT
    assert before.exchange == "command"
    fault = stack.axis.fault
    assert fault is not None and fault.code == code, fault
    assert fault.reason
    assert fault.at_s == detecting.t_s
    assert detecting.state is AxisState.FAULT
    assert detecting.output_safe and detecting.output_u == 0.0
    assert detecting.exchange == "safe"
    stack.run_cycles(1)  # the rig's next advance delivers the detecting cycle's frame
    assert detecting.valve_state_after in valve_states
    assert detecting.spool_setpoint_after == 0.0


def assert_loop_keeps_running(stack: SilStack, cycles: int = 20) -> None:
    """The latched fault holds, every cycle sends the safe state, the loop goes on."""
    first = stack.cycles
    reason = stack.axis.fault.reason if stack.axis.fault else None
    stack.run_cycles(cycles)
    after = stack.since(first)
    assert len(after) == cycles
    assert all(r.state is AxisState.FAULT and r.output_safe for r in after)
    assert all(r.exchange in ("safe", "reset_fault") for r in after)
    assert stack.axis.fault is not None and stack.axis.fault.reason == reason


def reset(stack: SilStack, max_cycles: int = 30) -> str | None:
    """Request a reset; the ticket's error (None: the axis is DISABLED again)."""
    ticket = stack.request(Reset(), max_cycles)
    return ticket.error


def assert_recovers(stack: SilStack) -> None:
    """After a successful reset the axis enables again and commands the valve (ACTIVE)."""
    assert stack.axis_state() is AxisState.DISABLED and stack.axis.fault is None
    ticket = stack.request(Enable())
    assert ticket.error is None, ticket.error
    stack.run_cycles(25)
    assert stack.axis_state() is AxisState.HOLDING
    assert stack.valve_state() is ValveState.ACTIVE
    assert stack.last.exchange == "command"


# --- encoder -------------------------------------------------------------------------------

IMMEDIATE_ENCODER_FAULTS: dict[str, dict[str, Any]] = {
    "unit_fault": {"unit_fault": True},
    "corrupt": {"corrupt": True},
}
"""Faults the driver reports in the first reply: bad from the next cycle on."""
LATE_ENCODER_FAULTS: dict[str, dict[str, Any]] = {
    "silent": {"silent": True},
    "garbage": {"garbage": True},
    "truncated": {"truncate_to": 10},
}
"""Faults seen only once replies go missing or a line overflows (stale / partial)."""


def set_faults(**fields: Any) -> Callable[[SilStack], None]:
    def inject(stack: SilStack) -> None:
        for name, value in fields.items():
            setattr(stack.nd.faults, name, value)
    return inject


@pytest.mark.parametrize("streak", [3, 5])
@pytest.mark.parametrize("fault", sorted(IMMEDIATE_ENCODER_FAULTS))
def test_bad_encoder_frames_fault_after_exactly_the_configured_streak(
        make_stack: Make, fault: str, streak: int) -> None:
    stack = make_stack(axis={"encoder_max_bad_cycles": streak})
    cycles = inject_and_detect(stack, set_faults(**IMMEDIATE_ENCODER_FAULTS[fault]), 20)
    # the request of the injecting cycle gets the first bad reply, read one cycle later
    assert cycles == streak
    assert_safe_in_detecting_cycle(stack, "encoder")
    assert f"{streak} cycles without a valid sample" in stack.axis.fault.reason  # type: ignore[union-attr]


@pytest.mark.parametrize("fault", sorted(LATE_ENCODER_FAULTS))
def test_missing_or_unparsable_replies_fault_within_stale_limit_plus_streak(
        stack: SilStack, fault: str) -> None:
    cycles = inject_and_detect(stack, set_faults(**LATE_ENCODER_FAULTS[fault]), 30)
    limits = stack.config.axis
    # a value goes stale encoder_stale_s after its latch, then the streak has to pass
    bound = math.ceil(limits.encoder_stale_s / PERIOD_S) + 1 + limits.encoder_max_bad_cycles
    assert limits.encoder_max_bad_cycles <= cycles <= bound
    assert_safe_in_detecting_cycle(stack, "encoder")


@pytest.mark.parametrize("fault", sorted({**IMMEDIATE_ENCODER_FAULTS, **LATE_ENCODER_FAULTS}))
def test_encoder_fault_reset_refused_until_the_readout_is_healthy(
        stack: SilStack, fault: str) -> None:
    faults = {**IMMEDIATE_ENCODER_FAULTS, **LATE_ENCODER_FAULTS}[fault]
    inject_and_detect(stack, set_faults(**faults), 30)
    assert_loop_keeps_running(stack)
    error = reset(stack)
    assert error is not None and "cause still present" in error and "encoder" in error
    assert stack.axis_state() is AxisState.FAULT
    stack.nd.faults.clear()
    stack.run_cycles(10)  # the driver's timeout and resync, then fresh replies
    assert reset(stack) is None
    assert_recovers(stack)


def test_single_garbage_frame_inside_the_streak_neither_faults_nor_reaches_the_estimator(
        stack: SilStack, monkeypatch: pytest.MonkeyPatch) -> None:
    spy = EstimatorSpy(stack.axis.estimator)
    seen = spy.seen
    monkeypatch.setattr(stack.axis, "estimator", spy)
    stack.enable()
    stack.run_cycles(10)

    def one_garbage_reply(s: SilStack) -> None:
        s.nd.faults.garbage = s.cycles == first + 1  # only the request of that one cycle

    first = stack.cycles
    stack.hook = one_garbage_reply
    stack.run_cycles(40)
    after = stack.since(first)
    assert all(r.state is AxisState.HOLDING for r in after)
    bad = [r for r in after if not r.sample_ok]
    assert 1 <= len(bad) < stack.config.axis.encoder_max_bad_cycles
    stats = stack.encoder.stats()
    assert stats["frames_bad"] == 1
    # the estimator saw exactly the accepted values, each one a true reading of the
    # plant at its latch (the request's cycle, one character time earlier)
    assert len(seen) == stats["frames_good"]
    true_at = {round(r.t_s / PERIOD_S): r.true_position_m for r in stack.records}
    for x_m, stamp_s in seen:
        assert abs(x_m - true_at[round(stamp_s / PERIOD_S)]) <= COUNT_M


def test_encoder_driver_error_in_the_cycle_becomes_an_encoder_fault(
        stack: SilStack, monkeypatch: pytest.MonkeyPatch) -> None:
    read = stack.encoder.read
    broken = {"on": False}

    def read_or_fail(now_s: float) -> EncoderSample:
        if broken["on"]:
            raise DriverError("serial read error on ndsim: device vanished")
        return read(now_s)

    monkeypatch.setattr(stack.encoder, "read", read_or_fail)
    cycles = inject_and_detect(stack, lambda s: broken.update(on=True), 20)
    # the injecting cycle's read already happened: three failing reads follow
    assert cycles == stack.config.axis.encoder_max_bad_cycles
    assert_safe_in_detecting_cycle(stack, "encoder")
    assert "device vanished" in stack.axis.fault.reason  # type: ignore[union-attr]
    assert_loop_keeps_running(stack)
    assert stack.daemon.cycle.driver_errors >= cycles + 20
    broken["on"] = False
    stack.run_cycles(3)
    assert reset(stack) is None
    assert_recovers(stack)




# --- valve -----------------------------------------------------------------------------------

def test_valve_emcy_faults_in_the_cycle_it_arrives_and_names_the_code(stack: SilStack) -> None:
    code = p.EMCY_DEVICE_HARDWARE
    cycles = inject_and_detect(stack, lambda s: s.emulator.raise_fault(code, latched=True), 5)
    assert cycles == 1  # the EMCY is on the bus at once; the next poll reads it
    assert_safe_in_detecting_cycle(stack, "valve", (ValveState.FAULT_HOLD,))
    assert f"EMCY 0x{code:04X}" in stack.axis.fault.reason  # type: ignore[union-attr]
    assert_loop_keeps_running(stack)
    # the axis asks the valve for a fault reset, which the valve refuses while latched
    refused_before = stack.emulator.stats.refused_resets
    error = reset(stack)
    assert error is not None and "cause still present" in error
    assert stack.emulator.stats.refused_resets > refused_before
    assert stack.valve_state() is ValveState.FAULT_HOLD
    stack.run_cycles(5)
    stack.emulator.clear_fault()
    stack.run_cycles(5)
    assert reset(stack) is None
    assert stack.valve_state() is ValveState.HOLD
    assert_recovers(stack)


def test_valve_fault_reset_succeeds_when_the_cause_clears_while_the_reset_is_pending(
        stack: SilStack) -> None:
    inject_and_detect(stack, lambda s: s.emulator.raise_fault(latched=True), 5)
    stack.run_cycles(5)
    ticket = stack.axis.request(Reset())
    stack.run_cycles(5)  # the axis is still asking the valve for a reset
    assert not ticket.done
    stack.emulator.clear_fault()
    stack.run_until(lambda s: ticket.done, 30, "reset ticket")
    assert ticket.error is None, ticket.error


def test_valve_heartbeat_loss_faults_within_the_heartbeat_timeout(stack: SilStack) -> None:
    settings = stack.valve.settings
    cycles = inject_and_detect(stack, lambda s: s.emulator.stop_heartbeats(), 60)
    # the last heartbeat came at most one heartbeat period before the injection
    timeout_cycles = settings.heartbeat_timeout_s / PERIOD_S
    period_cycles = settings.valve_heartbeat_period_s / PERIOD_S
    assert timeout_cycles - period_cycles <= cycles <= timeout_cycles + 2
    assert_safe_in_detecting_cycle(stack, "valve")
    assert "heartbeat lost" in stack.axis.fault.reason  # type: ignore[union-attr]
    assert_loop_keeps_running(stack)
    error = reset(stack)
    assert error is not None and "heartbeat lost" in error


def test_valve_heartbeat_fault_can_be_reset_once_heartbeats_resume(stack: SilStack) -> None:
    inject_and_detect(stack, lambda s: s.emulator.stop_heartbeats(), 60)
    stack.run_cycles(5)
    stack.emulator.resume_heartbeats()
    stack.run_cycles(20)
    assert stack.valve.stats()["heartbeat_age_s"] < stack.valve.settings.heartbeat_timeout_s
    assert reset(stack) is None
    assert_recovers(stack)


def test_silent_valve_faults_within_the_status_timeout(stack: SilStack) -> None:
    settings = stack.valve.settings
    cycles = inject_and_detect(stack, lambda s: s.emulator.go_silent(), 60)
    timeout_cycles = settings.status_timeout_s / PERIOD_S
    assert timeout_cycles <= cycles <= timeout_cycles + 2
    assert_safe_in_detecting_cycle(stack, "valve")
    assert "TPDO" in stack.axis.fault.reason  # type: ignore[union-attr]
    assert_loop_keeps_running(stack)
    error = reset(stack)
    assert error is not None and "TPDO" in error


def test_silent_valve_fault_can_be_reset_once_status_frames_resume(stack: SilStack) -> None:
    inject_and_detect(stack, lambda s: s.emulator.go_silent(), 60)
    stack.emulator.go_silent(False)
    stack.run_cycles(5)
    assert reset(stack) is None
    assert_recovers(stack)


def test_can_send_errors_fault_the_axis_and_the_valve_fails_safe_on_its_own(
        stack: SilStack, monkeypatch: pytest.MonkeyPatch) -> None:
    bus = stack.valve._bus
    send = bus.send
    broken = {"on": False}

    def send_or_fail(msg: can.Message, timeout: float | None = None) -> None:
        if broken["on"]:
            raise can.CanOperationError("Transmit buffer full")
        send(msg, timeout)

    monkeypatch.setattr(bus, "send", send_or_fail)
    cycles = inject_and_detect(stack, lambda s: broken.update(on=True), 5)
    # the injecting cycle's frame went out; the next one fails and is latched by the
    # driver, which the axis sees in the poll of the cycle after
    assert cycles == 2
    detecting = stack.last
    assert stack.axis.fault is not None and stack.axis.fault.code == "valve"
    assert "CAN send failed" in stack.axis.fault.reason
    assert detecting.output_safe and detecting.exchange == "safe"
    # no frame reaches the valve: its own RPDO deadline centres the spool
    deadline_cycles = math.ceil(stack.valve.settings.rpdo_timeout_s / PERIOD_S) + 1
    stack.run_until(lambda s: s.emulator.state.is_fault, deadline_cycles, "valve fail-safe")
    stack.run_cycles(1)
    assert stack.valve_state() is ValveState.FAULT_HOLD
    assert stack.emulator.spool_setpoint == 0.0
    # whichever of its deadlines runs out first: master heartbeat or setpoint RPDO
    first_emcy = stack.emulator.stats.emcy_log[0].code
    assert first_emcy in (p.EMCY_HEARTBEAT, p.EMCY_RPDO_TIMEOUT)
    assert_loop_keeps_running(stack)
    assert stack.valve.stats()["tx_errors"] > 20
    broken["on"] = False
    # the valve's causes go once it has a master heartbeat (every 0.1 s) and a setpoint
    stack.run_cycles(15)
    assert stack.emulator.conditions == frozenset()
    assert reset(stack) is None
    assert_recovers(stack)


# --- supervision of the motion -----------------------------------------------------------------

def disturbed_stack(make_stack: Make, **kwargs: Any) -> tuple[SilStack, DisturbedPlant]:
    plant = DisturbedPlant(make_plant("hydraulic", rig_params(), seed=1))
    return make_stack(plant=plant, **kwargs), plant


def test_actual_position_beyond_the_soft_limit_faults(make_stack: Make) -> None:
    max_m = START_M + 0.001
    stack, plant = disturbed_stack(make_stack, axis={"max_position_m": max_m,
                                                     "min_following_error_m": 0.005})
    inject_and_detect(stack, lambda s: setattr(plant, "valve_offset", 0.1), 100)
    detecting, before = stack.last, stack.records[-2]
    assert_safe_in_detecting_cycle(stack, "limit")
    assert detecting.position_m > max_m >= before.position_m  # the first cycle beyond
    assert_loop_keeps_running(stack)
    error = reset(stack)
    assert error is not None and "soft limits" in error
    # the rod is brought back inside (the null shift reversed) while the axis stays safe
    plant.valve_offset = -0.1
    stack.run_until(lambda s: s.plant.position_m < max_m - 0.0005, 200, "back inside")
    plant.valve_offset = 0.0
    stack.run_cycles(20)
    assert reset(stack) is None
    assert_recovers(stack)


def test_following_error_from_an_encoder_jump_faults(stack: SilStack) -> None:
    jump_m = 0.005
    cycles = inject_and_detect(stack, set_faults(jump_m=jump_m), 10)
    assert cycles <= 3
    assert_safe_in_detecting_cycle(stack, "following_error")
    assert stack.axis.fault is not None and "following error" in stack.axis.fault.reason
    assert_loop_keeps_running(stack)
    stack.nd.faults.clear()
    stack.run_cycles(5)
    assert reset(stack) is None
    assert_recovers(stack)


def test_following_error_from_a_disturbance_the_controller_cannot_hold(make_stack: Make) -> None:
    stack, plant = disturbed_stack(make_stack)
    inject_and_detect(stack, lambda s: setattr(plant, "valve_offset", 0.1), 200)
    detecting, before = stack.last, stack.records[-2]
    assert_safe_in_detecting_cycle(stack, "following_error")
    limit_m = stack.config.axis.min_following_error_m  # at rest: v_d = 0
    assert abs(detecting.position_m - detecting.x_d_m) > limit_m
    assert abs(before.position_m - before.x_d_m) <= limit_m  # the first cycle beyond


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_controller_output_faults_and_never_reaches_the_valve(
        stack: SilStack, monkeypatch: pytest.MonkeyPatch, bad: float) -> None:
    controller = FailOnce(stack.axis.controller, lambda: bad)
    monkeypatch.setattr(stack.axis, "controller", controller)
    cycles = inject_and_detect(stack, lambda s: controller.arm(), 5)
    assert cycles == 1
    assert_safe_in_detecting_cycle(stack, "non_finite")
    assert repr(bad) in stack.axis.fault.reason  # type: ignore[union-attr]
    assert all(math.isfinite(r.output_u) for r in stack.records)
    assert stack.valve.stats()["fault"] is None  # the driver never got a non-finite command
    assert_loop_keeps_running(stack)
    assert reset(stack) is None
    assert_recovers(stack)


def test_controller_error_faults_as_non_finite(
        stack: SilStack, monkeypatch: pytest.MonkeyPatch) -> None:
    def fail() -> float:
        raise ControlError("non-finite estimate d_hat")

    controller = FailOnce(stack.axis.controller, fail)
    monkeypatch.setattr(stack.axis, "controller", controller)
    assert inject_and_detect(stack, lambda s: controller.arm(), 5) == 1
    assert_safe_in_detecting_cycle(stack, "non_finite")
    assert "d_hat" in stack.axis.fault.reason  # type: ignore[union-attr]


# --- timing ---------------------------------------------------------------------------------

def overrun_for(cycles: int) -> Callable[[SilStack], None]:
    """A hook whose cycle body takes 1.5 periods of virtual time, ``cycles`` times."""
    left = {"n": cycles}

    def hook(stack: SilStack) -> None:
        if left["n"] > 0:
            left["n"] -= 1
            stack.clock.advance(1.5 * PERIOD_S)
    return hook


@pytest.mark.parametrize("streak", [3, 10])
def test_overrun_streak_faults_in_the_cycle_after_the_streak(make_stack: Make,
                                                              streak: int) -> None:
    stack = make_stack(loop={"overrun_fault_streak": streak})
    stack.enable()
    stack.run_cycles(5)
    first = stack.cycles
    stack.hook = overrun_for(streak + 5)
    stack.run_until(is_fault, streak + 3, "FAULT")
    # cycles first .. first+streak-1 overran; the loop reports it to the next one
    assert stack.cycles - first == streak + 1
    assert_safe_in_detecting_cycle(stack, "overrun")
    assert stack.daemon.loop.overruns >= streak
    stack.hook = None
    assert_loop_keeps_running(stack)
    assert reset(stack) is None
    assert_recovers(stack)


def test_overruns_shorter_than_the_streak_do_not_fault(make_stack: Make) -> None:
    stack = make_stack(loop={"overrun_fault_streak": 5})
    stack.enable()
    for _ in range(3):
        stack.hook = overrun_for(4)
        stack.run_cycles(10)
    assert stack.axis_state() is AxisState.HOLDING
    assert stack.daemon.loop.overruns == 12
    assert stack.daemon.loop.max_overrun_streak == 4
