"""``asmcd inspect`` on what a lock-step run of the whole service really wrote.

The production stack (service shell, daemon, Heidenhain and CiA 408 drivers, axis,
loop) runs against the simulated rig in virtual time with its JSON log, telemetry and
a CAN capture on, through a script with known events: two programs, a 1 mm encoder
jump in the first move (a known error), then the encoder falls silent mid-move (an
injected fault) and the valve raises an EMCY. The summary must tell the run's own
figures: the axis's move accounting, its fault and states, the loop's timing, the
controller's estimates, and the capture must hold and decode the bus traffic.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from asmcd import logs
from asmcd.axis import AxisState, Enable, RunProgram
from asmcd.cli import main
from asmcd.clock import VirtualClock
from asmcd.config import config_from_mapping
from asmcd.daemon import open_drivers
from asmcd.inspect import inspect_paths
from asmcd.inspect.summary import render_text
from asmcd.loop import Tick
from asmcd.service import Service
from asmcd.sim.params import load_rig_params
from asmcd.sim.plant import make_plant
from asmcd.sim.rig import LockStepRig
from asmcd.trajectory import Move

PERIOD_S = 0.01
JUMP_M = 0.001
RUN_ID = "sil-inspect"


@dataclass
class Run:
    """What the run left, and its own figures to check the summary against."""

    directory: Path
    controller: str
    events: list[dict[str, Any]] = field(default_factory=list)
    timing: dict[str, Any] = field(default_factory=dict)
    params_start: dict[str, float] = field(default_factory=dict)
    params_end: dict[str, float] = field(default_factory=dict)
    cycles: int = 0
    transitions: int = 0
    emcy_raised: bool = False

    def of(self, kind: str) -> list[dict[str, Any]]:
        return [e for e in self.events if e["event"] == kind]


def _run(directory: Path, controller: str) -> Run:
    result = Run(directory, controller)
    logs.configure(fmt="json", path=directory / "asmcd.log", run_id=RUN_ID)
    clock = VirtualClock()
    plant = make_plant("hydraulic", load_rig_params(), seed=3)
    plant.reset(0.05)
    rig = LockStepRig(plant, clock)
    config = config_from_mapping({
        "loop": {"period_s": PERIOD_S},
        "encoder": {"driver": "heidenhain-nd", **rig.encoder_options()},
        "valve": {"driver": "cia408", **rig.valve_options()},
        "controller": {"kind": controller},
        "axis": {"min_position_m": 0.01, "max_position_m": 0.59, "max_speed_m_per_s": 0.1,
                 "following_error_m": 0.005, "min_following_error_m": 0.002},
        "telemetry": {"directory": str(directory / "telemetry")},
        "capture": {"can_file": str(directory / "can-{run}.log")},
    })
    encoder, valve = open_drivers(config)
    service = Service(config, clock, encoder, valve, run_id=RUN_ID)
    daemon = service.daemon
    axis = daemon.axis
    telemetry = service.telemetry
    assert telemetry is not None
    first = (Move(to_m=0.07, average_speed_m_per_s=0.02, dwell_s=0.2),
             Move(to_m=0.05, average_speed_m_per_s=0.02, dwell_s=0.2))
    second = (Move(to_m=0.08, average_speed_m_per_s=0.02, dwell_s=0.2),)
    step = {"phase": 0, "at": 0}
    result.params_start = dict(daemon.controller.params())

    def script(tick: Tick) -> None:
        n = daemon.loop.cycles
        if n % 200 == 0:
            telemetry.writer.flush(sync=False)  # virtual time outruns the writer thread
        phase = step["phase"]
        if n == 5:
            axis.request(Enable())
        elif n == 7:
            axis.request(RunProgram(first))
        elif n == 60:
            rig.encoder.faults.jump_m = JUMP_M  # the known error: one sample 1 mm off
        elif n == 61:
            rig.encoder.faults.jump_m = 0.0
        elif phase == 0 and n > 10 and axis.state is AxisState.HOLDING:
            axis.request(RunProgram(second))
            step.update(phase=1, at=n)
        elif phase == 1 and n == step["at"] + 60:
            rig.encoder.faults.silent = True  # the injected fault, mid-move
            step.update(phase=2)
        elif phase == 2 and axis.state is AxisState.FAULT:
            rig.valve.raise_fault(now_s=clock.now_s())
            step.update(phase=3, at=n)
        elif (phase == 3 and n >= step["at"] + 30) or n > 3000:
            daemon.request_stop()

    daemon.cycle.on_cycle = script
    try:
        with rig.serving():
            service.start(housekeeping_thread=False)
        daemon.run(start_s=clock.now_s())
        result.events = [dict(e) for e in axis.events]  # before the service logs (pops) them
        result.timing = daemon.loop.summary().as_dict()
        result.params_end = dict(daemon.controller.params())
        result.cycles = daemon.loop.cycles
        result.transitions = axis.transitions
        result.emcy_raised = step["phase"] >= 3
        service.housekeeping_step(clock.now_s())
    finally:
        service.shutdown()
        rig.close()
        logs.reset()
    return result


@pytest.fixture(scope="module", params=["pid", "asmc"])
def run(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
        ) -> Iterator[Run]:
    yield _run(tmp_path_factory.mktemp(f"inspect-{request.param}"), request.param)


def test_each_move_matches_the_axis_own_accounting_in_both_sources(run: Run) -> None:
    summary = inspect_paths([run.directory])
    done = run.of("move_done")
    assert done and len(summary.moves) == len(done)
    for move, line in zip(summary.moves, done, strict=True):
        assert move.source == "log" and move.agree is True, (move, line)
        assert move.index == line["index"] and move.to_m == line["to_m"]
        assert move.completed == line["completed"]
        f = move.figures
        assert (f.cycles, f.max_abs_error_m, f.rms_error_m, f.final_error_m) == (
            line["cycles"], line["max_abs_error_m"], line["rms_error_m"], line["final_error_m"])
        assert move.telemetry is not None and move.telemetry.cycles == line["cycles"]
    if run.controller == "pid":  # the scenario as scripted (ASMC tuning is not fixed here)
        assert len(done) == 3
        assert summary.moves[0].figures.max_abs_error_m > 0.5 * JUMP_M  # the jump shows


def test_faults_states_and_the_end_are_the_runs_own(run: Run) -> None:
    summary = inspect_paths([run.directory])
    faults = run.of("fault")
    assert [(f["code"], f["reason"], f["t_s"]) for f in summary.faults] == [
        (f["code"], f["reason"], f["t_s"]) for f in faults]
    if run.controller == "pid":
        assert faults[0]["code"] == "encoder" and summary.moves[-1].completed is False
        assert run.emcy_raised
    assert len(summary.states) == run.transitions
    assert [(s["old"], s["new"]) for s in summary.states] == [
        (e["old"], e["new"]) for e in run.of("state")]
    assert summary.end["clean"] is True and summary.end["telemetry_closed"] is True
    assert summary.run == RUN_ID


def test_timing_and_estimates_are_the_loops_and_the_controllers(run: Run) -> None:
    summary = inspect_paths([run.directory])
    tel = summary.timing["telemetry"]
    assert tel["cycles"] == run.cycles
    assert tel["overruns"] == run.timing["overruns"] == 0
    assert tel["exec_max_s"] <= run.timing["exec_max_s"]
    assert summary.timing["log"]["cycles"] == run.cycles
    if run.controller == "asmc":
        params = summary.estimates["params"]
        assert {k: v["start"] for k, v in params.items()} == run.params_start
        assert {k: v["end"] for k, v in params.items()} == run.params_end
    else:
        assert "no adaptive estimates" in summary.estimates["note"]
        assert summary.encoder["invalid_samples"] >= 3  # the silent encoder


def test_the_capture_holds_the_bus_traffic_and_decodes_it(run: Run) -> None:
    summary = inspect_paths([run.directory])
    (capture,) = summary.can
    kinds = capture["by_kind"]
    # every cycle sent one setpoint RPDO and a SYNC; the valve answered with a TPDO
    assert kinds["setpoint"] >= run.cycles and kinds["sync"] == kinds["setpoint"]
    assert kinds["status"] >= run.cycles - 5
    assert kinds["heartbeat"] > 0 and kinds["master_heartbeat"] > 0
    assert kinds["sdo_request"] == kinds["sdo_response"] > 5  # the bring-up
    events = "\n".join(capture["events"])
    assert "NMT start node 32" in events and "NMT stop node 32" in events
    assert "status word 0x000F (ACTIVE)" in events
    if run.emcy_raised:
        assert "EMCY 0x5000 (device hardware)" in events
    text = render_text(summary)
    assert "setpoint PDO interval" in text
    first = (run.directory / f"can-{RUN_ID}.log").read_text().splitlines()[0]
    assert first.startswith("(") and " asmcd-rig-" in first


def test_the_cli_prints_the_story_and_the_same_as_json(run: Run,
                                                      capsys: pytest.CaptureFixture[str]
                                                      ) -> None:
    assert main(["inspect", str(run.directory)]) == 0
    text = capsys.readouterr().out
    assert f"run {RUN_ID}" in text and "telemetry agrees" in text
    assert main(["inspect", str(run.directory), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert len(data["moves"]) == len(run.of("move_done"))
    assert all(m["agree"] for m in data["moves"])
    assert data["faults"][0]["reason"] == run.of("fault")[0]["reason"]
    assert not any(isinstance(v, float) and math.isnan(v) for v in data["timing"].values())
