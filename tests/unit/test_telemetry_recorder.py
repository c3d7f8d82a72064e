"""The loop side of telemetry: schema from the controller, one row per cycle, right values."""

from __future__ import annotations

import math
import random
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from asmcd.axis import Axis, AxisLimits, AxisState, Enable, RunProgram
from asmcd.clock import VirtualClock
from asmcd.control import Controller, make_controller
from asmcd.daemon import ControlCycle
from asmcd.estimate import VelocityEstimator
from asmcd.loop import FixedPeriodLoop, Tick
from asmcd.telemetry import (
    BASE_COLUMNS,
    STATE_CODES,
    VALVE_STATE_CODES,
    CycleRecorder,
    Flag,
    Telemetry,
    TelemetryError,
    TelemetryRing,
    TelemetrySchema,
    make_run_id,
    read_telemetry_files,
    telemetry_files,
)
from asmcd.telemetry.schema import component_column, param_column
from asmcd.trajectory import Move
from drivers.base import Encoder, EncoderSample, Valve, ValveState, ValveStatus
from drivers.errors import DriverError

PERIOD_S = 0.001
LIMITS = AxisLimits(min_position_m=0.0, max_position_m=0.5, max_speed_m_per_s=0.25,
                    following_error_m=0.05, min_following_error_m=0.02, encoder_stale_s=0.01)
ASMC_EXTENDED = {"velocity_asymmetry": True, "gamma_d_asym": 0.5, "rest_offset": True,
                 "gamma_offset": 0.5}


class RigEncoder(Encoder):
    """Reads a toy cylinder (velocity = 0.25 m/s x spool command)."""

    def __init__(self) -> None:
        self.position_m = 0.1
        self.seq = 0
        self.ok = True
        self.fail = False

    def read(self, now_s: float) -> EncoderSample:
        if self.fail:
            raise DriverError("port vanished")
        self.seq += 1
        return EncoderSample(self.position_m, now_s - 0.0002, self.seq, self.ok,
                             "ok" if self.ok else "error E03")

    def min_period_s(self) -> float:
        return 0.0

    def stats(self) -> dict[str, Any]:
        return {}

    def _close(self) -> None:
        pass


class RigValve(Valve):
    def __init__(self) -> None:
        self.state = ValveState.ACTIVE
        self.fault: str | None = None
        self.spool = 0.0

    def start(self, now_s: float) -> None:
        pass

    def command(self, u: float, now_s: float) -> None:
        self.spool = max(-1.0, min(1.0, u))

    def safe(self, now_s: float) -> None:
        self.spool = 0.0

    def poll(self, now_s: float) -> ValveStatus:
        return ValveStatus(self.state, self.spool, now_s, self.fault)

    def stop(self, now_s: float) -> None:
        pass

    def stats(self) -> dict[str, Any]:
        return {}

    def _close(self) -> None:
        pass


def build(controller: Controller, capacity: int = 4096) -> tuple[ControlCycle, CycleRecorder]:
    ring = TelemetryRing(TelemetrySchema.for_controller(controller), capacity)
    recorder = CycleRecorder(ring, controller)
    axis = Axis(controller, VelocityEstimator(PERIOD_S, 5e-6), LIMITS)
    return ControlCycle(RigEncoder(), RigValve(), axis, recorder), recorder


def last_row(recorder: CycleRecorder) -> dict[str, float]:
    rows = recorder._ring.take().rows
    return dict(zip(recorder.schema.names, rows[-1].tolist(), strict=True))


def test_the_asmc_schema_has_its_sliding_variable_and_one_column_per_estimate() -> None:
    names = TelemetrySchema.for_controller(make_controller("asmc", PERIOD_S, "paper")).names
    assert names[:len(BASE_COLUMNS)] == tuple(c.name for c in BASE_COLUMNS)
    assert names[len(BASE_COLUMNS):] == ("s_m_per_s", "eta", "yp", "kd_s", "u_unsat", "p_m_hat",
                                         "p_d_hat", "p_fc_pos_hat", "p_fc_neg_hat")


def test_the_estimates_of_switched_on_extensions_get_columns_too() -> None:
    names = TelemetrySchema.for_controller(
        make_controller("asmc", PERIOD_S, "paper", overrides=ASMC_EXTENDED)).names
    assert names[-2:] == ("p_d_asym_hat", "p_offset_hat")


def test_the_pid_schema_has_its_contributions_and_no_estimates() -> None:
    names = TelemetrySchema.for_controller(make_controller("pid", PERIOD_S)).names
    assert names[len(BASE_COLUMNS):] == ("pid_p", "pid_i", "pid_d", "ff_v", "ff_a", "u_unsat")


def test_a_ring_built_for_another_controller_is_refused() -> None:
    ring = TelemetryRing(TelemetrySchema.for_controller(make_controller("pid", PERIOD_S)), 8)
    with pytest.raises(TelemetryError, match="does not fit AsmcController"):
        CycleRecorder(ring, make_controller("asmc", PERIOD_S))


@pytest.mark.parametrize(("kind", "preset", "overrides"), [
    ("asmc", "paper", {}), ("asmc", "paper", ASMC_EXTENDED), ("asmc", None, {}),
    ("pid", None, {})])
def test_direct_slot_reads_equal_the_controllers_components_and_params(
        kind: str, preset: str | None, overrides: Mapping[str, Any]) -> None:
    controller = make_controller(kind, PERIOD_S, preset, overrides=overrides)
    cycle, recorder = build(controller)
    assert recorder.direct
    rnd = random.Random(5)
    tick = Tick()
    for _ in range(50):
        controller.update(0.1 + rnd.uniform(-1e-3, 1e-3), rnd.uniform(-0.1, 0.1),
                          rnd.uniform(-1, 1), 0.1 + rnd.uniform(-1e-3, 1e-3),
                          rnd.uniform(-0.1, 0.1))
        cycle.axis.output_safe = False
        recorder.record(tick, cycle)
        row = last_row(recorder)
        params = controller.params()
        for key, value in controller.components().items():
            if key not in ("e", "u") and key not in params:
                assert row[component_column(key).name] == value, key
        for name, value in params.items():
            assert row[param_column(name).name] == value, name


class OddController:
    """A controller the recorder does not know: read through components()/params()."""

    period_s = PERIOD_S
    saturated = True

    def update(self, x_d_m: float, v_d_m_per_s: float, a_d_m_per_s2: float,
               position_m: float, velocity_m_per_s: float) -> float:
        return 0.0

    def reset(self) -> None:
        pass

    def components(self) -> dict[str, float]:
        return {"e": 0.0, "gain": 3.5, "u": 0.0}

    def params(self) -> dict[str, float]:
        return {"k_hat": 0.25}

    def set_params(self, values: Mapping[str, float]) -> None:
        pass

    def reset_params(self) -> None:
        pass


def test_an_unknown_controller_is_read_through_its_components() -> None:
    cycle, recorder = build(OddController())
    assert not recorder.direct
    assert recorder.schema.names[-2:] == ("c_gain", "p_k_hat")
    cycle.axis.output_safe = False
    recorder.record(Tick(), cycle)
    row = last_row(recorder)
    assert (row["c_gain"], row["p_k_hat"]) == (3.5, 0.25)
    assert int(row["flags"]) & Flag.SATURATED


def tick_at(index: int, **fields: Any) -> Tick:
    return Tick(index=index, deadline_s=index * PERIOD_S, wake_s=index * PERIOD_S + 1e-5,
                lateness_s=1e-5, **fields)


def test_a_safe_cycle_records_nan_components_but_the_estimates() -> None:
    controller = make_controller("asmc", PERIOD_S)
    cycle, recorder = build(controller)
    cycle(tick_at(0))
    row = last_row(recorder)
    assert cycle.axis.output_safe
    assert int(row["flags"]) & Flag.OUTPUT_SAFE
    assert math.isnan(row["s_m_per_s"]) and math.isnan(row["u_unsat"])
    assert row["p_m_hat"] == controller.params()["m_hat"]
    assert row["state"] == STATE_CODES[AxisState.DISABLED]


def test_flags_show_encoder_valve_driver_and_overrun_conditions() -> None:
    cycle, recorder = build(make_controller("asmc", PERIOD_S))
    encoder = cycle.encoder
    valve = cycle.valve
    assert isinstance(encoder, RigEncoder) and isinstance(valve, RigValve)
    cycle(tick_at(0))
    flags = int(last_row(recorder)["flags"])
    assert flags & Flag.ENCODER_OK and flags & Flag.VALVE_ACTIVE
    assert not flags & (Flag.VALVE_FAULT | Flag.DRIVER_ERROR | Flag.SKIPPED)
    encoder.ok = False
    valve.state = ValveState.FAULT_HOLD
    cycle(tick_at(3, missed_before=2, overrun_streak=10, overrun_fault=True))
    row = last_row(recorder)
    flags = int(row["flags"])
    assert not flags & Flag.ENCODER_OK and not flags & Flag.VALVE_ACTIVE
    assert flags & Flag.VALVE_FAULT and flags & Flag.SKIPPED and flags & Flag.OVERRUN_FAULT
    assert row["valve_state"] == VALVE_STATE_CODES[ValveState.FAULT_HOLD]
    assert row["tick"] == 3
    encoder.fail = True
    cycle(tick_at(4))
    row = last_row(recorder)
    assert int(row["flags"]) & Flag.DRIVER_ERROR and math.isnan(row["x_meas_m"])
    encoder.fail = False
    cycle(tick_at(5))
    assert not int(last_row(recorder)["flags"]) & Flag.DRIVER_ERROR


def test_a_lock_step_run_records_what_the_axis_and_controller_held_each_cycle() -> None:
    controller = make_controller("asmc", PERIOD_S)
    cycle, recorder = build(controller)
    axis = cycle.axis
    encoder = cycle.encoder
    valve = cycle.valve
    assert isinstance(encoder, RigEncoder) and isinstance(valve, RigValve)

    def plant(from_s: float, to_s: float) -> None:
        encoder.position_m += 0.25 * valve.spool * (to_s - from_s)

    clock = VirtualClock(on_advance=plant)
    loop = FixedPeriodLoop(clock, PERIOD_S, cycle)
    expected: list[dict[str, float]] = []

    def observe(tick: Tick) -> None:
        comps = controller.components()
        expected.append({
            "t_s": tick.wake_s, "tick": tick.index, "prev_exec_s": tick.last_exec_s,
            "state": STATE_CODES[axis.state], "x_d_m": axis.x_d_m, "v_d_m_per_s": axis.v_d_m_per_s,
            "a_d_m_per_s2": axis.a_d_m_per_s2, "x_m": axis.position_m,
            "v_m_per_s": axis.velocity_m_per_s, "e_m": axis.following_error_m,
            "u": axis.output_u, "move_index": axis.move_index,
            "s_m_per_s": math.nan if axis.output_safe else comps["s"],
            "p_d_hat": controller.params()["d_hat"],
            "safe": float(axis.output_safe)})
        if tick.index == 5:
            axis.request(Enable())
        if tick.index == 10:
            axis.request(RunProgram((Move(0.11, duration_s=0.2),)))
        if tick.index == 299:
            cycle.stop_requested = True

    cycle.on_cycle = observe
    loop.run()
    rows = recorder._ring.take().rows
    assert rows.shape[0] == 300
    names = recorder.schema.names
    for key in expected[0]:
        if key == "safe":
            got = (rows[:, names.index("flags")].astype(int) & Flag.OUTPUT_SAFE) != 0
            np.testing.assert_array_equal(got, [bool(e["safe"]) for e in expected])
        else:
            np.testing.assert_array_equal(rows[:, names.index(key)], [e[key] for e in expected],
                                          err_msg=key)
    states = rows[:, names.index("state")]
    assert STATE_CODES[AxisState.MOVING] in states  # the run did control, not only hold safe


def test_telemetry_bundles_ring_recorder_and_writer_for_a_run(tmp_path: Path) -> None:
    controller = make_controller("asmc", PERIOD_S)
    telemetry = Telemetry(controller, tmp_path, run_id=make_run_id(0.0, 7), period_s=PERIOD_S,
                          header_extra={"config": "rig.toml"}, capacity_s=1.0)
    assert telemetry.ring.capacity == 1000
    axis = Axis(controller, VelocityEstimator(PERIOD_S, 5e-6), LIMITS)
    cycle = ControlCycle(RigEncoder(), RigValve(), axis, telemetry.recorder)
    telemetry.start()
    for i in range(50):
        cycle(tick_at(i))
    telemetry.close()
    data = read_telemetry_files(telemetry_files(tmp_path))
    assert len(data) == 50 and data.closed
    assert data.header["run_id"] == "19700101T000000Z-7"
    assert data.header["extra"]["config"] == "rig.toml"
    assert data.header["extra"]["period_s"] == PERIOD_S
    np.testing.assert_array_equal(data.column("tick"), np.arange(50))
