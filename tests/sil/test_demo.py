"""`asmcd demo`: the daemon stack against the simulated rig leaves a readable run behind."""

from __future__ import annotations

import json
from pathlib import Path

from asmcd import logs
from asmcd.cli import main
from asmcd.inspect import inspect_paths
from asmcd.sim.demo import paper_program, run_demo
from asmcd.telemetry import read_telemetry_files, telemetry_files
from asmcd.trajectory import Move


def test_paper_program_is_the_papers_three_moves_with_returns() -> None:
    program = paper_program()
    targets = [round(m.to_m, 6) for m in program]
    assert targets == [0.15, 0.05, 0.35, 0.05, 0.55, 0.05]
    assert all(m.average_speed_m_per_s == 0.1 / 60.0 for m in program[::2])


def test_demo_run_reports_each_move_and_leaves_log_and_telemetry(tmp_path: Path) -> None:
    moves = (Move(to_m=0.06, duration_s=2.0, dwell_s=0.5), Move(to_m=0.05, duration_s=2.0))
    logs.configure(fmt="json", path=tmp_path / "asmcd.log", run_id="demo-test")
    try:
        result = run_demo(period_s=0.01, controller="pid", moves=moves, output=tmp_path,
                          run_id="demo-test")
    finally:
        logs.reset()
    assert result.fault is None and result.final_state == "holding"
    assert [m.index for m in result.moves] == [0, 1]
    for move in result.moves:
        # a 10 mm move in 2 s through the drivers at 10 ms: a few hundred um at most
        assert 0.0 < move.max_abs_error_m < 5e-4
        assert move.rms_error_m <= move.max_abs_error_m
    lines = [json.loads(line) for line in (tmp_path / "asmcd.log").read_text().splitlines()]
    assert all(line["run"] == "demo-test" for line in lines)
    assert [line["index"] for line in lines if line["event"] == "move_done"] == [0, 1]
    data = read_telemetry_files(telemetry_files(tmp_path / "telemetry"))
    assert data.notes == []
    assert data.rows.shape[0] == result.cycles
    drivers = inspect_paths([tmp_path]).drivers
    assert drivers["encoder"]["frames_bad"] == 0
    assert drivers["encoder"]["frames_good"] >= result.cycles - 2
    assert drivers["valve"]["frames_tx"] >= 2 * result.cycles  # setpoint PDO + SYNC each cycle


def test_demo_command_prints_the_accuracy_table(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    code = main(["demo", "--controller", "pid", "--period", "0.1", "--output", str(tmp_path),
                 "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0
    assert out["io"] == "drivers" and len(out["moves"]) == 6
    assert [m["paper_move"] for m in out["moves"]] == [True, False] * 3
    assert (tmp_path / "asmcd.log").exists()
