"""The run's story from synthetic runs written by the real telemetry writer."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from asmcd.inspect import InspectError, inspect_paths, load_sources, select_run, summarize
from asmcd.inspect.summary import MoveSummary, _Telemetry, render_text
from asmcd.telemetry import Flag, read_telemetry_files
from tests.unit.test_inspect_support import (
    DISABLED,
    FAULT,
    HOLDING,
    MOVING,
    OK_FLAGS,
    PERIOD_S,
    RunBuilder,
)


def _two_programs() -> tuple[RunBuilder, list[dict[str, object]]]:
    run = RunBuilder()
    run.log("state", t_s=0.0, old="starting", new="disabled")
    run.hold(5, state=DISABLED)
    run.log("state", t_s=run.t_s, old="disabled", new="holding")
    run.hold(5)
    done = run.program([0.07, 0.05], 40)
    run.hold(10, move_index=1)
    done += run.program([0.06], 30, end="fault")
    run.hold(5, state=FAULT, move_index=0)
    return run, done


def _figures(move: MoveSummary) -> tuple[float, ...]:
    f = move.figures
    return (f.cycles, f.max_abs_error_m, f.rms_error_m, f.final_error_m)


def test_each_move_from_telemetry_agrees_with_the_axis_move_done_lines(tmp_path: Path) -> None:
    run, done = _two_programs()
    run.write_telemetry(tmp_path / "telemetry")
    run.write_log(tmp_path / "asmcd.log")
    summary = inspect_paths([tmp_path])
    assert [m.number for m in summary.moves] == [0, 1, 2]
    assert [(m.program, m.index) for m in summary.moves] == [(1, 0), (1, 1), (2, 0)]
    for move, line in zip(summary.moves, done, strict=True):
        assert move.source == "log" and move.agree is True and move.rows_missing == 0
        assert move.telemetry is not None
        assert move.telemetry.cycles == line["cycles"]
        assert move.telemetry.max_abs_error_m == line["max_abs_error_m"]
        assert move.telemetry.final_error_m == line["final_error_m"]
        assert move.telemetry.rms_error_m == pytest.approx(line["rms_error_m"], rel=1e-12)
    assert [m.completed for m in summary.moves] == [True, True, False]
    assert summary.moves[1].from_m == 0.07 and summary.moves[1].to_m == 0.05


def test_telemetry_alone_finds_the_same_moves_as_the_axis_counted(tmp_path: Path) -> None:
    run, done = _two_programs()
    run.write_telemetry(tmp_path)
    summary = inspect_paths([tmp_path])
    assert [m.source for m in summary.moves] == ["telemetry"] * 3
    for move, line in zip(summary.moves, done, strict=True):
        assert _figures(move)[:2] == (line["cycles"], line["max_abs_error_m"])
        assert move.figures.final_error_m == line["final_error_m"]
    assert [s["new"] for s in summary.states] == ["holding", "moving", "holding", "moving",
                                                  "fault"]
    assert summary.faults[0]["source"] == "telemetry"


def test_a_row_whose_error_was_not_computed_in_its_cycle_does_not_count(tmp_path: Path) -> None:
    run = RunBuilder()
    run.hold(5)
    done = run.program([0.07], 30, end="abandon")
    run.hold(3, state=FAULT, move_index=0)
    run.write_telemetry(tmp_path)
    summary = inspect_paths([tmp_path])
    assert summary.moves[0].figures.cycles == done[0]["cycles"] == 30


def test_log_cycles_bound_the_move_so_a_stop_ramp_after_it_is_not_counted(
        tmp_path: Path) -> None:
    run = RunBuilder()
    run.hold(5)
    run.log("program_start", t_s=run.t_s, moves=1)
    errors = []
    for k in range(20):
        r = run.row(state=MOVING, move_index=0, x_d_m=0.05 + 1e-4 * k)
        errors.append(r[run.col["e_m"]])
    e = np.asarray(errors)
    run.log("move_done", t_s=run.t_s, index=0, to_m=0.07, completed=False, cycles=20,
            max_abs_error_m=float(np.abs(e).max()), rms_error_m=float(np.sqrt(np.mean(e * e))),
            final_error_m=float(e[-1]))
    for k in range(10):  # the stop ramp: still MOVING, not part of the move
        run.row(state=MOVING, move_index=0, x_d_m=0.052 + 1e-5 * k, e_m=0.01)
    run.hold(5)
    run.write_telemetry(tmp_path / "t")
    run.write_log(tmp_path / "asmcd.log")
    move = inspect_paths([tmp_path]).moves[0]
    assert move.agree is True and move.telemetry is not None
    assert move.telemetry.cycles == 20 and move.telemetry.max_abs_error_m < 0.001


def test_dropped_rows_are_counted_against_the_move_and_the_log_figures_stay(
        tmp_path: Path) -> None:
    run, done = _two_programs()
    first_move_start = 10
    run.write_telemetry(tmp_path / "t", drop=[(first_move_start + 12, 7)])
    run.write_log(tmp_path / "asmcd.log")
    summary = inspect_paths([tmp_path])
    move = summary.moves[0]
    assert move.rows_missing == 7 and move.agree is False
    assert _figures(move)[0] == done[0]["cycles"]  # the log's, complete
    assert move.telemetry is not None and move.telemetry.cycles == done[0]["cycles"] - 7
    assert summary.moves[1].agree is True
    assert any("7 rows were dropped" in n for n in summary.notes)
    assert "7 missing" in render_text(summary)


def test_rows_missing_at_a_moves_start_still_match_it_to_its_log_line(tmp_path: Path) -> None:
    run, _ = _two_programs()
    run.write_telemetry(tmp_path / "t", drop=[(10, 5)])
    run.write_log(tmp_path / "asmcd.log")
    moves = inspect_paths([tmp_path]).moves
    assert len(moves) == 3
    assert moves[0].rows_missing == 5 and moves[0].t_start_s == pytest.approx(10 * PERIOD_S)
    assert math.isnan(moves[0].from_m)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.integers(min_value=1, max_value=30), min_size=1, max_size=8),
       st.integers(min_value=0, max_value=2**31))
def test_vectorised_figures_equal_a_direct_computation(lengths: list[int], seed: int) -> None:
    rng = np.random.default_rng(seed)
    gaps = rng.integers(0, 4, size=len(lengths))
    starts, ends, at = [], [], 0
    for length, gap in zip(lengths, gaps, strict=True):
        at += int(gap)
        starts.append(at)
        at += length
        ends.append(at)
    e = rng.normal(0.0, 1e-4, at + 2)
    tel = _Telemetry.__new__(_Telemetry)  # figures() reads only the error column
    tel.e = e
    figures = tel.figures(np.array(starts), np.array(ends))
    for s, end, f in zip(starts, ends, figures, strict=True):
        seg = e[s:end]
        assert f is not None
        assert f.cycles == len(seg)
        assert f.max_abs_error_m == max(abs(v) for v in seg)
        assert f.final_error_m == seg[-1]
        assert f.rms_error_m == pytest.approx(math.sqrt(sum(v * v for v in seg) / len(seg)),
                                              rel=1e-12)


def test_timing_counts_overruns_and_skipped_ticks_from_the_rows(tmp_path: Path) -> None:
    run = RunBuilder()
    run.hold(50)
    late = run.rows[20]
    late[run.col["flags"]] = OK_FLAGS + float(Flag.SKIPPED)
    for r in run.rows[20:]:
        r[run.col["tick"]] += 3  # three ticks skipped before row 20
    run.rows[30][run.col["lateness_s"]] = 0.004
    run.write_telemetry(tmp_path)
    timing = inspect_paths([tmp_path]).timing["telemetry"]
    assert timing["overruns"] == 1 and timing["skipped_ticks"] == 3
    assert timing["lateness_max_s"] == 0.004
    assert timing["cycles"] == 50


def test_encoder_streaks_valve_states_and_estimates_come_from_the_rows(tmp_path: Path) -> None:
    run = RunBuilder()
    run.hold(30)
    for r in run.rows[10:14]:
        r[run.col["flags"]] = float(Flag.VALVE_ACTIVE)
    for r in run.rows[25:]:
        r[run.col["valve_state"]] = 7
        r[run.col["flags"]] = float(Flag.ENCODER_OK | Flag.VALVE_FAULT | Flag.OUTPUT_SAFE)
    run.write_telemetry(tmp_path)
    summary = inspect_paths([tmp_path])
    assert summary.encoder["invalid_samples"] == 4
    assert summary.encoder["longest_invalid_streak_cycles"] == 4
    assert summary.valve["cycles_in_state"] == {"active": 25, "fault_hold": 5}
    assert summary.valve["valve_fault_cycles"] == 5
    m_hat = summary.estimates["params"]["m_hat"]
    assert (m_hat["start"], m_hat["end"]) == (1.0, pytest.approx(1.0 + 29e-3))


def test_a_log_alone_tells_moves_faults_and_an_unclean_end(tmp_path: Path) -> None:
    run, done = _two_programs()
    path = run.write_log(tmp_path / "asmcd.log", stopped=False)
    summary = inspect_paths([path])
    assert [m.source for m in summary.moves] == ["log"] * 3
    assert [m.figures.max_abs_error_m for m in summary.moves] == [d["max_abs_error_m"]
                                                                  for d in done]
    assert summary.faults[0]["code"] == "following_error"
    assert summary.end["clean"] is False and "did not shut down cleanly" in summary.end["how"]


def test_a_telemetry_file_cut_mid_block_is_read_up_to_the_damage(tmp_path: Path) -> None:
    run, _ = _two_programs()
    files = run.write_telemetry(tmp_path / "t", block_rows=20)
    run.write_log(tmp_path / "asmcd.log")
    size = files[0].stat().st_size
    with open(files[0], "r+b") as handle:
        handle.truncate(size - 700)
    summary = inspect_paths([tmp_path])
    assert summary.end["telemetry_closed"] is False
    assert any("file ends mid-block" in n for n in summary.notes)
    assert summary.moves[0].agree is True  # the early moves are intact
    assert summary.moves[-1].rows_missing > 0


def test_a_file_that_claims_to_be_telemetry_but_has_a_broken_header_is_an_error(
        tmp_path: Path) -> None:
    path = tmp_path / "bad.tlm"
    path.write_bytes(b"ASMCDTLM" + (1).to_bytes(4, "little") + (20).to_bytes(4, "little")
                     + b"{not json at all....")
    with pytest.raises(InspectError, match="not an asmcd telemetry file"):
        inspect_paths([path])


def test_a_telemetry_file_cut_inside_its_header_is_skipped_with_a_note(tmp_path: Path) -> None:
    run, _ = _two_programs()
    run.write_telemetry(tmp_path / "t")
    run.write_log(tmp_path / "asmcd.log")
    (tmp_path / "t" / "telemetry-test-run-00009.tlm").write_bytes(b"ASMCDTLM\x01\x00")
    summary = inspect_paths([tmp_path])
    assert any("no rows" in n for n in summary.notes)
    assert len(summary.moves) == 3


def test_the_json_form_is_one_strict_json_object_with_every_section(tmp_path: Path) -> None:
    from asmcd.cli.common import dumps

    run, _ = _two_programs()
    run.write_telemetry(tmp_path / "t")
    run.write_log(tmp_path / "asmcd.log")
    inputs = select_run(load_sources([tmp_path]))
    data = read_telemetry_files(inputs.telemetry_files)
    out = json.loads(dumps(summarize(inputs, data=data).as_json()))
    assert {"run", "start", "end", "config", "moves", "states", "faults", "timing",
            "estimates", "encoder", "valve", "can", "warnings", "notes"} <= set(out)
    assert out["moves"][0]["source"] == "log" and out["moves"][0]["agree"] is True
    assert out["config"]["period_s"] == PERIOD_S


def test_holding_rows_between_programs_are_no_move(tmp_path: Path) -> None:
    run = RunBuilder()
    run.hold(5)
    run.program([0.07], 10)
    run.hold(20, state=HOLDING, move_index=0)
    run.write_telemetry(tmp_path)
    (move,) = inspect_paths([tmp_path]).moves
    assert move.figures.cycles == 10


def test_a_move_ended_in_the_cycle_a_new_program_starts_stays_with_its_program(
        tmp_path: Path) -> None:
    run = RunBuilder()
    figures = {"cycles": 10, "max_abs_error_m": 1e-4, "rms_error_m": 5e-5,
               "final_error_m": 1e-5}
    run.log("program_start", t_s=1.0, moves=2)
    run.log("move_done", t_s=1.5, index=0, to_m=0.07, completed=True, **figures)
    run.log("move_done", t_s=2.0, index=1, to_m=0.05, completed=False, **figures)  # quick stop
    run.log("program_start", t_s=2.0, moves=1)  # ... and a new program, same cycle
    run.log("move_done", t_s=2.5, index=0, to_m=0.06, completed=True, **figures)
    summary = inspect_paths([run.write_log(tmp_path / "asmcd.log")])
    assert [(m.program, m.index, m.t_start_s) for m in summary.moves] == [
        (1, 0, 1.0), (1, 1, 1.5), (2, 0, 2.0)]


def test_journal_lines_of_other_units_in_the_runs_span_are_shown(tmp_path: Path) -> None:
    from tests.unit.test_inspect_support import journal_entry, json_line

    ours = [json_line({"event": e}, "run-k", 1.7e9 + i) for i, e in enumerate(
        ["starting", "ready"])]
    lines = [journal_entry(line, 1.7e9 + i) for i, line in enumerate(ours)]
    lines.append(journal_entry("asmcd.service: Main process exited, code=killed, status=9/KILL",
                               1.7e9 + 5, unit="init.scope"))
    lines.append(journal_entry("unrelated, before the run", 1.7e9 - 100, unit="init.scope"))
    path = tmp_path / "journal.json"
    path.write_text("\n".join(lines) + "\n")
    summary = inspect_paths([path])
    assert [j["message"] for j in summary.journal] == [
        "asmcd.service: Main process exited, code=killed, status=9/KILL"]
    assert summary.end["clean"] is False
    assert "status=9/KILL" in render_text(summary)


def test_a_wall_clock_step_back_does_not_reorder_the_log(tmp_path: Path) -> None:
    from tests.unit.test_inspect_support import json_line

    figures = {"cycles": 10, "max_abs_error_m": 1e-4, "rms_error_m": 5e-5,
               "final_error_m": 1e-5}
    events = [{"event": "program_start", "t_s": 1.0},
              {"event": "move_done", "t_s": 1.5, "index": 0, "to_m": 0.07, **figures},
              {"event": "program_start", "t_s": 2.0},
              {"event": "move_done", "t_s": 2.5, "index": 0, "to_m": 0.05, **figures}]
    stamps = [1.7e9, 1.7e9 + 1, 1.7e9 - 3600, 1.7e9 - 3599]  # NTP stepped back an hour
    path = tmp_path / "asmcd.log"
    path.write_text("".join(json_line(e, "run-ntp", t) + "\n"
                            for e, t in zip(events, stamps, strict=True)))
    moves = inspect_paths([path]).moves
    assert [(m.program, m.to_m) for m in moves] == [(1, 0.07), (2, 0.05)]
