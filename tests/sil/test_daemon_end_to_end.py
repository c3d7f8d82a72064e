"""The daemon core end to end on the lock-step rig: start-up, enable, move, stop.

Production drivers and daemon against the emulators and the hydraulic plant, virtual
time (10 ms period). Positions asserted are the plant's TRUE rod position, not what
the encoder reported.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import pytest

from asmcd.axis import AxisState, Disable, Enable, RunProgram
from asmcd.control import make_controller
from asmcd.daemon import Daemon
from asmcd.sim.plant import make_plant
from asmcd.trajectory import Move
from drivers import cia408_protocol as p
from drivers.base import ValveState
from drivers.errors import DriverError
from tests.sil.conftest import (
    COUNT_M,
    NMT_COB_ID,
    PERIOD_S,
    START_M,
    DisturbedPlant,
    SilStack,
    rig_params,
    setpoint_frames,
)

Make = Callable[..., SilStack]

MOVE_M = 0.020
MOVE_S = 2.0


def moving(stack: SilStack) -> list[float]:
    """True tracking error (plant minus reference) of every MOVING cycle."""
    return [r.true_position_m - r.x_d_m for r in stack.records if r.state is AxisState.MOVING]


def test_start_up_brings_the_valve_to_active_and_the_axis_to_disabled(stack: SilStack) -> None:
    # the real CiA 408 start-up over SDO and NMT, answered by the emulator
    assert stack.valve_state() is ValveState.ACTIVE
    assert stack.emulator.nmt_state == p.NMT_STATE_OPERATIONAL
    assert stack.axis_state() is AxisState.STARTING
    stack.run_until(lambda s: s.axis.state is AxisState.DISABLED, 5, "DISABLED")
    # the encoder answers a period after the first request: DISABLED in cycle 1
    assert [r.state for r in stack.records] == [AxisState.STARTING, AxisState.DISABLED]
    assert all(r.exchange == "safe" for r in stack.records)
    stack.run_cycles(20)
    assert stack.valve_state() is ValveState.HOLD  # the safe frame while disabled
    assert stack.emulator.spool_setpoint == 0.0


def test_move_of_20_mm_in_2_s_returns_to_holding_at_the_target(stack: SilStack) -> None:
    target_m = START_M + MOVE_M
    stack.enable()
    ticket = stack.request(RunProgram((Move(to_m=target_m, duration_s=MOVE_S),)))
    assert ticket.error is None
    assert stack.axis_state() is AxisState.MOVING
    cycles = stack.run_until(lambda s: s.axis.state is AxisState.HOLDING,
                             round(MOVE_S / PERIOD_S) + 5, "HOLDING")
    # the profile ends on the first cycle at or after its duration (virtual time is a
    # float sum of periods: 200 or 201 cycles)
    assert round(MOVE_S / PERIOD_S) <= cycles <= round(MOVE_S / PERIOD_S) + 1
    assert stack.valve_state() is ValveState.ACTIVE
    done = [e for e in stack.axis.drain_events() if e["event"] == "move_done"]
    assert len(done) == 1 and done[0]["completed"]
    errors = moving(stack)
    # PID + velocity feed-forward tuned for the rig: well inside the following-error
    # limit (5 mm at 0.1 m/s, so 1.5 mm at this move's 15 mm/s peak) all the way
    assert max(abs(e) for e in errors) < 0.5e-3
    stack.run_cycles(round(1.0 / PERIOD_S))
    # after 1 s of holding: the integrator has removed the tracking lag; the bound is
    # two encoder counts (5 um quantisation of what the loop sees, plus the residual
    # of the integral action's slowest pole, ~0.6 s at these gains)
    assert abs(stack.plant.position_m - target_m) < 2 * COUNT_M
    assert stack.axis_state() is AxisState.HOLDING


def test_asmc_move_returns_to_holding_near_the_target(make_stack: Make) -> None:
    """The paper's controller through the whole stack, with bounds that do not hang on tuning.

    ``asmcd sim --scenario paper-300mm-1khz --json`` (direct I/O, 1 kHz) gives 4 um max
    error; here the period is 10 ms (the ND link at 38400 baud cannot feed 1 kHz), where
    the ASMC presets are not the paper's operating point. Measured: 165 um max tracking
    error, 26 um one second after the move; the bounds are a third of the following-error
    limit and ten encoder counts.
    """
    target_m = START_M + MOVE_M
    stack = make_stack(controller={"kind": "asmc"})
    stack.enable()
    assert stack.request(RunProgram((Move(to_m=target_m, duration_s=MOVE_S),))).error is None
    stack.run_until(lambda s: s.axis.state is not AxisState.MOVING, 300, "move end")
    assert stack.axis_state() is AxisState.HOLDING, stack.axis.fault
    assert max(abs(e) for e in moving(stack)) < stack.config.axis.min_following_error_m / 3
    stack.run_cycles(round(1.0 / PERIOD_S))
    assert stack.axis_state() is AxisState.HOLDING
    assert abs(stack.plant.position_m - target_m) < 10 * COUNT_M


@pytest.mark.parametrize("kind", ["pid", "asmc"])
def test_bumpless_enable_from_rest(make_stack: Make, kind: str) -> None:
    # no piston leakage: the rod stands still with the spool centred, so any motion
    # after enable is the enable's own doing
    plant = make_plant("hydraulic", rig_params(cylinder__leakage_m3_per_s_pa=0.0), seed=1)
    stack = make_stack(plant=plant, controller={"kind": kind})
    stack.run_cycles(20)
    before_m = stack.plant.position_m
    first = stack.cycles
    stack.enable()
    stack.run_cycles(round(0.2 / PERIOD_S))
    after = [r for r in stack.since(first) if r.state is not AxisState.DISABLED]
    assert len(after) == 1 + round(0.2 / PERIOD_S)
    assert all(r.state is AxisState.HOLDING for r in after)
    assert after[0].exchange == "command"
    assert max(abs(r.output_u) for r in after) < 1e-3  # holding command: 0 (no bias)
    assert max(abs(r.true_position_m - before_m) for r in after) <= COUNT_M


def test_re_enable_holds_where_the_rod_is_not_where_the_reference_was(make_stack: Make) -> None:
    plant = DisturbedPlant(make_plant("hydraulic",
                                      rig_params(cylinder__leakage_m3_per_s_pa=0.0), seed=1))
    stack = make_stack(plant=plant)
    stack.enable()
    stack.request(RunProgram((Move(to_m=START_M + MOVE_M, duration_s=MOVE_S),)))
    stack.run_until(lambda s: s.axis.state is AxisState.HOLDING, 300, "HOLDING")
    assert stack.request(Disable()).error is None
    # while disabled (valve in HOLD) the rod is pushed 2 mm away from the old target
    plant.valve_offset = 0.05
    stack.run_until(lambda s: s.plant.position_m > START_M + MOVE_M + 0.002, 100, "pushed")
    plant.valve_offset = 0.0
    stack.run_cycles(30)
    rest_m = stack.plant.position_m
    first = stack.cycles
    assert stack.request(Enable()).error is None
    stack.run_cycles(round(0.2 / PERIOD_S))
    after = stack.since(first)
    assert all(r.state is AxisState.HOLDING for r in after)
    # holding the old target would command 22 / m x 2 mm = 0.045 at once
    assert max(abs(r.output_u) for r in after) < 2e-3
    assert max(abs(r.true_position_m - rest_m) for r in after) <= 2 * COUNT_M
    assert stack.axis.x_d_m == pytest.approx(rest_m, abs=COUNT_M)


def test_valve_fails_safe_on_its_own_when_the_daemon_stops_calling(stack: SilStack) -> None:
    stack.enable()
    stack.run_cycles(10)
    assert stack.valve_state() is ValveState.ACTIVE
    last_frame_s = stack.clock.now_s()
    # the daemon's loop no longer runs: only the rig advances
    timeout_s = stack.valve.settings.rpdo_timeout_s
    while not stack.emulator.state.is_fault:
        stack.clock.advance(PERIOD_S)
        assert stack.clock.now_s() - last_frame_s <= timeout_s + 2 * PERIOD_S
    detected_s = stack.clock.now_s() - last_frame_s
    stack.clock.advance(PERIOD_S)
    assert stack.valve_state() is ValveState.FAULT_HOLD
    assert stack.emulator.spool_setpoint == 0.0
    # the deadline is measured from the frame the rig delivered one period after it was sent
    assert timeout_s < detected_s <= timeout_s + 2 * PERIOD_S
    codes = {e.code for e in stack.emulator.stats.emcy_log}
    assert codes & {p.EMCY_RPDO_TIMEOUT, p.EMCY_HEARTBEAT}


def test_controlled_stop_disables_the_valve_stops_nmt_closes_and_saves(
        make_stack: Make, tmp_path: Path) -> None:
    state_file = tmp_path / "estimates.json"
    stack = make_stack(controller={"kind": "pid", "state_file": str(state_file)}, sniff=True)
    stack.enable()
    stack.run_cycles(10)

    def stop_now(s: SilStack) -> None:
        s.daemon.request_stop()

    first = stack.cycles
    stack.hook = stop_now
    stack.run_cycles(50)
    assert stack.cycles == first + 1  # the loop ended after the cycle that asked
    stack.sniffed()
    stack.daemon.shutdown()
    frames = stack.sniffed()
    setpoints = setpoint_frames(frames)
    # the safe state first (Daemon.shutdown and Cia408Valve.stop each send it), then DISABLED
    assert setpoints[-1] == (p.CONTROL_WORD_DISABLED, 0)
    assert setpoints[:-1] and set(setpoints[:-1]) == {(p.CONTROL_WORD_HOLD, 0)}
    nmt = [bytes(m.data) for m in frames if m.arbitration_id == NMT_COB_ID]
    assert nmt == [p.nmt_payload(p.NMT_STOP, stack.rig.node_id)]
    stack.serve_emulator()
    assert stack.valve_state() is ValveState.DISABLED
    assert stack.emulator.nmt_state == p.NMT_STATE_STOPPED
    assert stack.emulator.spool_setpoint == 0.0
    with pytest.raises(DriverError, match="closed"):
        stack.encoder.read(stack.clock.now_s())
    with pytest.raises(DriverError, match="closed"):
        stack.valve.start(stack.clock.now_s())
    assert json.loads(state_file.read_text()) == {"kind": "pid", "params": {}}


def test_asmc_estimates_survive_a_restart_through_the_state_file(
        make_stack: Make, tmp_path: Path) -> None:
    state_file = tmp_path / "estimates.json"
    controller = {"kind": "asmc", "state_file": str(state_file)}
    # generous supervision: this proves persistence, whatever the ASMC tuning does
    axis = {"following_error_m": 0.05, "min_following_error_m": 0.02}
    stack = make_stack(controller=controller, axis=axis)
    initial = make_controller("asmc", PERIOD_S).params()
    assert stack.daemon.controller.params() == initial  # no state file yet
    stack.enable()
    stack.request(RunProgram((Move(to_m=START_M + MOVE_M, duration_s=MOVE_S),)))
    stack.run_until(lambda s: s.axis.state is not AxisState.MOVING, 300, "move end")
    learnt = stack.daemon.controller.params()
    assert learnt != initial
    assert all(math.isfinite(v) for v in learnt.values())
    stack.close()
    assert json.loads(state_file.read_text()) == {"kind": "asmc", "params": learnt}

    restarted = make_stack(controller=controller, axis=axis)
    assert restarted.daemon.controller.params() == learnt
    # a daemon running the other controller kind ignores the file
    config = restarted.config
    pid = replace(config, controller=replace(config.controller, kind="pid"))
    assert Daemon(pid, restarted.clock, restarted.encoder, restarted.valve).controller.params() \
        == {}
