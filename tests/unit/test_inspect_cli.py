"""``asmcd inspect`` on the command line: exit codes, errors on one line, captures alone."""

from __future__ import annotations

from pathlib import Path

import pytest

from asmcd.cli import main
from tests.unit.test_inspect_support import RunBuilder


def test_a_wrong_file_type_exits_1_with_one_line_naming_the_file(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "photo.jpg"
    path.write_bytes(b"\xff\xd8\xff\xe0" + bytes(64))
    assert main(["inspect", str(path)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0
    assert str(path) in err and "not an asmcd log, telemetry file or CAN capture" in err


def test_a_missing_path_and_an_unknown_run_are_errors(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["inspect", str(tmp_path / "nope.log")]) == 1
    assert "no such file or folder" in capsys.readouterr().err
    run = RunBuilder()
    run.hold(5)
    log = run.write_log(tmp_path / "asmcd.log")
    assert main(["inspect", str(log), "--run", "other"]) == 1
    assert "no such run" in capsys.readouterr().err


def test_plot_and_export_without_telemetry_say_what_they_need(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = RunBuilder()
    run.hold(5)
    log = run.write_log(tmp_path / "asmcd.log")
    assert main(["export", str(log), "--csv", str(tmp_path / "x.csv")]) == 1
    assert "needs the run's *.tlm files" in capsys.readouterr().err


def test_a_capture_alone_is_decoded(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "bus.log"
    path.write_text("(1700000000.000000) can0 000#0120\n(1700000000.010000) can0 220#07000040\n"
                    "(1700000000.020000) can0 220#07000040\n")
    assert main(["inspect", str(path), "--frames", "3"]) == 0
    out = capsys.readouterr().out
    assert "NMT start node 32" in out
    assert "spool setpoint +100.00 %" in out
    assert "setpoint PDO interval: 2 frames" in out
