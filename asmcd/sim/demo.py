"""``asmcd demo``: the whole daemon stack against the in-process simulated rig.

What runs is what runs on the rig PC: :class:`~asmcd.daemon.Daemon` with the
production Heidenhain and CiA 408 drivers, the axis state machine and supervisor,
the fixed-period loop — only the devices are the emulators of a
:class:`~asmcd.sim.rig.LockStepRig` (virtual CAN bus, in-process serial line) and
time is virtual (as fast as the CPU goes) or, with ``realtime=True``, paced by the
wall clock. The program is the paper's experiment: moves of 100, 300 and 500 mm at
100 mm/min from 50 mm, each back to the start at a brisker return speed, with
dwells; the report gives each move's tracking error (true plant position minus the
reference, like the paper's figures 8-10) and the measured one (what the encoder
saw).
"""

from __future__ import annotations

import math
import time
from array import array
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from asmcd.axis import AxisState, Enable, RunProgram
from asmcd.clock import VirtualClock, pace_with_wall_clock
from asmcd.config import DaemonConfig, config_from_mapping
from asmcd.control import resolve_preset
from asmcd.daemon import Daemon, open_drivers
from asmcd.errors import ConfigError, SimulationError
from asmcd.loop import Tick
from asmcd.service import Service
from asmcd.sim.params import RigParams, load_rig_params
from asmcd.sim.plant import make_plant
from asmcd.sim.rig import LockStepRig
from asmcd.sim.scenario import Scenario, rig_params
from asmcd.telemetry import make_run_id
from asmcd.trajectory import Move

PAPER_SPEED_M_PER_S = 0.1 / 60.0
RETURN_SPEED_M_PER_S = 0.005
START_M = 0.05
DWELL_S = 5.0


def paper_program(start_m: float = START_M, dwell_s: float = DWELL_S) -> tuple[Move, ...]:
    """100, 300, 500 mm at 100 mm/min (cubic, eq. 10), each followed by a return."""
    moves: list[Move] = []
    for distance_m in (0.1, 0.3, 0.5):
        moves.append(Move(to_m=start_m + distance_m, average_speed_m_per_s=PAPER_SPEED_M_PER_S,
                          dwell_s=dwell_s))
        moves.append(Move(to_m=start_m, average_speed_m_per_s=RETURN_SPEED_M_PER_S,
                          dwell_s=dwell_s))
    return tuple(moves)


def demo_config(rig: LockStepRig, *, period_s: float, controller: str,
                preset: str | None, overrides: Mapping[str, Any] | None = None,
                telemetry: Mapping[str, Any] | None = None,
                capture: Mapping[str, Any] | None = None) -> DaemonConfig:
    """The embedded default configuration, pointed at the in-process rig."""
    controller_table: dict[str, Any] = {"kind": controller, **(overrides or {})}
    if preset is not None:
        controller_table["preset"] = preset
    return config_from_mapping({
        "loop": {"period_s": period_s},
        "encoder": {"driver": "heidenhain-nd", **rig.encoder_options()},
        "valve": {"driver": "cia408", **rig.valve_options()},
        "controller": controller_table,
        "estimator": {"resolution_m": 5e-6},
        "axis": {"min_position_m": 0.01, "max_position_m": 0.59, "max_speed_m_per_s": 0.1,
                 "following_error_m": 0.01, "min_following_error_m": 0.002},
        "telemetry": dict(telemetry or {}),
        "capture": dict(capture or {}),
    }, source="<demo>")


@dataclass
class MoveReport:
    index: int
    from_m: float
    to_m: float
    speed_m_per_s: float
    max_abs_error_m: float
    rms_error_m: float
    final_abs_error_m: float
    max_abs_measured_error_m: float

    @property
    def is_paper_move(self) -> bool:
        return math.isclose(self.speed_m_per_s, PAPER_SPEED_M_PER_S, rel_tol=1e-6)


@dataclass
class DemoResult:
    controller: str
    preset: str
    period_s: float
    cycles: int
    sim_time_s: float
    wall_time_s: float
    final_state: str
    fault: dict[str, Any] | None
    moves: list[MoveReport] = field(default_factory=list)
    timing: dict[str, float | int] = field(default_factory=dict)
    params_final: dict[str, float] = field(default_factory=dict)
    run_id: str = ""
    output: Path | None = None
    overall: dict[str, float] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        return {
            "controller": self.controller, "preset": self.preset, "period_s": self.period_s,
            "io": "drivers", "cycles": self.cycles, "sim_time_s": self.sim_time_s,
            "wall_time_s": self.wall_time_s,
            "real_time_factor": self.sim_time_s / self.wall_time_s if self.wall_time_s else None,
            "final_state": self.final_state, "fault": self.fault,
            **self.overall,
            "moves": [{**vars(m), "paper_move": m.is_paper_move} for m in self.moves],
            "timing": self.timing, "params_final": self.params_final,
            "run": self.run_id, "output": str(self.output) if self.output else None,
        }


class _Truth:
    """Per-cycle truth for the report, while moving: reference, true and measured position."""

    def __init__(self, daemon: Daemon, rig: LockStepRig) -> None:
        self.axis = daemon.axis
        self.plant = rig.plant
        self.x_d_m = array("d")
        self.x_true_m = array("d")
        self.x_est_m = array("d")
        self.move_index = array("l")
        self.u = array("d")
        self.saturated = array("b")

    def record(self) -> None:
        axis = self.axis
        if axis.state is AxisState.MOVING:
            self.x_d_m.append(axis.x_d_m)
            self.x_true_m.append(self.plant.position_m)
            self.x_est_m.append(axis.position_m)
            self.move_index.append(axis.move_index)
            self.u.append(axis.output_u)
            self.saturated.append(axis.controller.saturated)


def run_demo(*, period_s: float = 0.01, controller: str = "asmc", preset: str | None = None,
             realtime: bool = False, params: RigParams | None = None, seed: int = 1,
             moves: tuple[Move, ...] | None = None,
             overrides: Mapping[str, Any] | None = None,
             output: Path | None = None, run_id: str | None = None,
             capture: Path | None = None, start_m: float = START_M) -> DemoResult:
    """Run the program through the daemon stack; see the module docstring.

    With ``output`` the service shell writes its JSON log (``asmcd.log``) and its
    telemetry (``telemetry/``) there, as on the rig.
    """
    program = moves or paper_program()
    run = run_id or make_run_id()
    clock = VirtualClock()
    plant = make_plant("hydraulic", params or load_rig_params(), seed=seed)
    plant.reset(start_m)
    rig = LockStepRig(plant, clock)
    try:
        telemetry = {"directory": str(output / "telemetry")} if output is not None else None
        config = demo_config(rig, period_s=period_s, controller=controller, preset=preset,
                             overrides=overrides, telemetry=telemetry,
                             capture={"can_file": str(capture)} if capture else None)
        encoder, valve = open_drivers(config)
        service = Service(config, clock, encoder, valve, run_id=run)
        daemon = service.daemon
        truth = _Truth(daemon, rig)
        if realtime:
            pace_with_wall_clock(clock)
        enable_at = 5
        # Virtual time outruns the telemetry writer's real-time flushes; in lock-step the
        # loop may do I/O, so it drains the ring itself before the ring can overflow.
        ring_rows = service.telemetry.ring.capacity if service.telemetry else 0
        flush_every = max(1, ring_rows // 2)
        telemetry_sink = service.telemetry

        def script(tick: Tick) -> None:
            axis = daemon.axis
            truth.record()
            if telemetry_sink is not None and tick.index % flush_every == flush_every - 1:
                telemetry_sink.flush()
            if tick.index == enable_at:
                axis.request(Enable())
            elif tick.index == enable_at + 2:
                axis.request(RunProgram(program))
            elif tick.index > enable_at + 3 and axis.state is not AxisState.MOVING:
                daemon.request_stop()

        daemon.cycle.on_cycle = script
        try:
            with rig.serving():
                service.start()
            began = time.perf_counter()
            daemon.run(start_s=clock.now_s())
            wall_s = time.perf_counter() - began
        finally:
            service.shutdown()
        return DemoResult(
            controller=controller, preset=resolve_preset(controller, period_s, preset).name,
            period_s=period_s, cycles=daemon.loop.cycles,
            sim_time_s=daemon.loop.cycles * period_s, wall_time_s=wall_s,
            final_state=daemon.axis.state.value,
            fault=daemon.axis.fault.as_dict() if daemon.axis.fault else None,
            moves=_move_reports(truth, program, start_m),
            overall=_overall(truth),
            timing=daemon.loop.summary().as_dict(),
            params_final=daemon.controller.params(), run_id=run, output=output)
    finally:
        rig.close()


def _overall(truth: _Truth) -> dict[str, float]:
    """Errors over every cycle of the program (true position - reference), command range."""
    if not truth.x_d_m:
        return {}
    error = np.frombuffer(truth.x_true_m) - np.frombuffer(truth.x_d_m)
    u = np.frombuffer(truth.u)
    return {"max_abs_error_m": float(np.abs(error).max()),
            "rms_error_m": float(np.sqrt(np.mean(error * error))),
            "final_abs_error_m": float(abs(error[-1])),
            "max_abs_command": float(np.abs(u).max()),
            "saturated_fraction": float(np.frombuffer(truth.saturated, dtype=np.int8).mean())}


def _move_reports(recorder: _Truth, program: tuple[Move, ...],
                  start_m: float) -> list[MoveReport]:
    index = np.frombuffer(recorder.move_index, dtype=np.int_) if recorder.move_index else \
        np.zeros(0, dtype=np.int_)
    x_d = np.frombuffer(recorder.x_d_m) if recorder.x_d_m else np.zeros(0)
    x_true = np.frombuffer(recorder.x_true_m) if recorder.x_true_m else np.zeros(0)
    x_est = np.frombuffer(recorder.x_est_m) if recorder.x_est_m else np.zeros(0)
    reports: list[MoveReport] = []
    from_m = start_m
    for i, move in enumerate(program):
        mask = index == i
        if not mask.any():
            break
        error = x_true[mask] - x_d[mask]
        measured = x_est[mask] - x_d[mask]
        speed = move.average_speed_m_per_s or abs(move.to_m - from_m) / (move.duration_s or 1.0)
        reports.append(MoveReport(
            index=i, from_m=from_m, to_m=move.to_m, speed_m_per_s=speed,
            max_abs_error_m=float(np.abs(error).max()),
            rms_error_m=float(np.sqrt(np.mean(error * error))),
            final_abs_error_m=float(abs(error[-1])),
            max_abs_measured_error_m=float(np.abs(measured).max())))
        from_m = move.to_m
    return reports


def run_scenario_through_drivers(scenario: Scenario) -> dict[str, Any]:
    """``asmcd sim --io drivers``: a scenario's program run by the daemon stack.

    The same controller, plant and moves as the direct runner, but every position
    comes from the ND readout emulator over the serial protocol and every command goes
    to the CiA 408 valve emulator over CAN, through the production drivers, the axis
    and the loop. Needs a program of moves (a sine is not an axis command), the
    hydraulic plant (the valve emulator drives a spool) and a period the encoder link
    can feed. The summary has the keys of the direct runner's, with ``io: "drivers"``.
    """
    if scenario.reference is not None:
        raise ConfigError("--io", "the drivers path runs programs of moves; "
                                  f"{scenario.name} has a sine reference (run it --io direct)")
    if scenario.plant.model != "hydraulic":
        raise ConfigError("--io", "the drivers path needs the hydraulic plant (a spool valve)")
    if scenario.plant.computation_delay:
        raise ConfigError("--delay", "the drivers path has its real delays; --delay is for "
                                     "--io direct")
    ctrl = scenario.controller
    result = run_demo(period_s=ctrl.period_s, controller=ctrl.kind, preset=ctrl.preset,
                      params=rig_params(scenario.plant.overrides), seed=scenario.seed,
                      moves=scenario.moves, overrides=dict(ctrl.overrides),
                      start_m=scenario.start_position_m)
    if result.fault is not None:
        raise SimulationError(f"{scenario.name}: the axis faulted: {result.fault['reason']}")
    summary = result.summary()
    return {
        "scenario": scenario.name, "controller": ctrl.kind, "preset": result.preset,
        "plant": scenario.plant.model, "period_s": ctrl.period_s, "computation_delay": False,
        "io": "drivers", "cycles": result.cycles, "sim_time_s": result.sim_time_s,
        "wall_time_s": result.wall_time_s, "real_time_factor": summary["real_time_factor"],
        **result.overall, "params_final": result.params_final,
        "moves": [{"index": m.index, "to_m": m.to_m, "max_abs_error_m": m.max_abs_error_m,
                   "rms_error_m": m.rms_error_m, "final_abs_error_m": m.final_abs_error_m,
                   "max_abs_command": result.overall.get("max_abs_command", math.nan),
                   "saturated_fraction": result.overall.get("saturated_fraction", math.nan)}
                  for m in result.moves],
    }
