"""Reading logs: the daemon's JSON file, journal exports, damage, wrong files, runs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import structlog

from asmcd import logs
from asmcd.inspect import InspectError, LogFormatError, load_sources, read_log, select_run
from asmcd.inspect.sources import classify
from tests.unit.test_inspect_support import journal_entry, json_line


def _lines(run: str, events: list[str], start_unix_s: float = 1.7e9) -> list[str]:
    return [json_line({"event": e, "t_s": 0.01 * i}, run, start_unix_s + i)
            for i, e in enumerate(events)]


def test_a_log_written_by_the_daemons_logging_set_up_is_read_with_every_field(
        tmp_path: Path) -> None:
    path = tmp_path / "asmcd.log"
    run = logs.configure(fmt="json", path=path, run_id="run-a")
    try:
        log = structlog.get_logger("asmcd")
        log.info("starting", period_s=0.01)
        log.error("fault", code="encoder", reason="silent", t_s=1.5)
    finally:
        logs.reset()
    result = read_log(path)
    assert [r["event"] for r in result.records] == ["starting", "fault"]
    fault = result.records[1]
    assert (fault["run"], fault["level"], fault["code"], fault["t_s"]) == (run, "error",
                                                                        "encoder", 1.5)
    assert "timestamp" in fault and result.format == "json" and result.skipped == 0


def test_journal_json_export_unwraps_message_and_keeps_other_units_lines_apart(
        tmp_path: Path) -> None:
    ours = _lines("run-j", ["starting", "ready", "stopped"])
    entries = [journal_entry(line, 1.7e9 + i) for i, line in enumerate(ours)]
    entries.insert(2, journal_entry("asmcd.service: Main process exited, code=killed",
                                    1.7e9 + 1.5, unit="init.scope"))
    path = tmp_path / "journal.json"
    path.write_text("\n".join(entries) + "\n")
    result = read_log(path)
    assert [r["event"] for r in result.records] == ["starting", "ready", "stopped"]
    assert result.format == "journal-json"
    assert [j.message for j in result.journal] == [
        "asmcd.service: Main process exited, code=killed"]
    assert result.journal[0].unix_s == pytest.approx(1.7e9 + 1.5)


def test_journal_cat_short_and_json_seq_exports_read_the_same_records(tmp_path: Path) -> None:
    ours = _lines("run-c", ["starting", "state", "stopped"])
    cat = tmp_path / "cat.log"
    cat.write_text("\n".join(ours) + "\n")
    short = tmp_path / "short.log"
    short.write_text("\n".join(f"Jan 31 12:00:0{i} rig asmcd[1234]: {line}"
                               for i, line in enumerate(ours)) + "\n")
    seq = tmp_path / "seq.json"
    seq.write_text("".join("\x1e" + journal_entry(line, 1.7e9) + "\n" for line in ours))
    expected = [json.loads(line) for line in ours]
    for path, shape in ((cat, "json"), (short, "journal-short"), (seq, "journal-json")):
        result = read_log(path)
        assert [{k: v for k, v in r.items() if k != "_line"} for r in result.records] \
            == expected, path
        assert result.format == shape


def test_a_last_line_cut_mid_write_is_skipped_with_a_note_and_the_rest_read(
        tmp_path: Path) -> None:
    ours = _lines("run-t", ["starting", "ready", "state"])
    path = tmp_path / "crash.log"
    path.write_text("\n".join(ours) + "\n" + ours[0][:40])
    result = read_log(path)
    assert len(result.records) == 3
    assert result.skipped == 1
    assert any("cut short" in n and "line 4" in n for n in result.notes)


def test_nul_padding_and_damaged_lines_are_noted_by_line_number(tmp_path: Path) -> None:
    ours = _lines("run-d", ["starting", "ready", "state", "stopped"])
    damaged = ours[2][:30] + "#garbage#" + ours[2][30:]
    path = tmp_path / "damaged.log"
    path.write_bytes(("\n".join([ours[0], ours[1], damaged, ours[3]]) + "\n").encode()
                     + b"\x00" * 300 + b"\n")
    result = read_log(path)
    assert [r["event"] for r in result.records] == ["starting", "ready", "stopped"]
    assert any("damaged JSON" in n and "line 3" in n for n in result.notes)
    assert any("NUL" in n and "line 5" in n for n in result.notes)


def test_a_journal_message_omitted_as_too_long_says_to_export_with_all(tmp_path: Path) -> None:
    path = tmp_path / "journal.json"
    entry = json.loads(journal_entry("x", 1.7e9))
    entry["MESSAGE"] = None
    path.write_text(json.dumps(entry) + "\n" + journal_entry(_lines("r", ["ready"])[0], 1.7e9)
                    + "\n")
    result = read_log(path)
    assert len(result.records) == 1
    assert any("--all" in n for n in result.notes)


def test_a_text_file_that_is_no_asmcd_log_is_an_error_naming_what_it_starts_with(
        tmp_path: Path) -> None:
    path = tmp_path / "notes.log"
    path.write_text("hello\nthis is not json\n")
    with pytest.raises(InspectError, match="not an asmcd log, telemetry file or CAN capture"):
        classify(path)
    json_text = tmp_path / "other.json"
    json_text.write_text('{"a": 1}\n{"b": 2}\n')
    with pytest.raises(LogFormatError, match="none of its 2 line"):
        read_log(json_text)


def test_a_console_rendered_log_gets_a_hint_to_log_json(tmp_path: Path) -> None:
    path = tmp_path / "console.json"
    path.write_text('{"x": 0}\n2024-01-31T12:00:00.000000Z [info     ] starting  period_s=0.01\n')
    with pytest.raises(LogFormatError, match='format = "json"'):
        read_log(path)


def test_a_binary_file_is_refused_with_its_first_bytes(tmp_path: Path) -> None:
    path = tmp_path / "figure.png"
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(100))
    with pytest.raises(InspectError, match=r"starts with b'\\x89PNG"):
        load_sources([path])


def test_the_latest_run_is_chosen_by_default_and_others_are_listed(tmp_path: Path) -> None:
    path = tmp_path / "two.log"
    path.write_text("\n".join(_lines("run-old", ["starting", "stopped"], 1.7e9)
                              + _lines("run-new", ["starting", "stopped"], 1.7e9 + 100))
                    + "\n")
    inputs = select_run(load_sources([path]))
    assert inputs.run == "run-new"
    assert [info.run for info in inputs.other_runs] == ["run-old"]
    assert any("--run" in n for n in inputs.notes)
    assert select_run(load_sources([path]), "old").run == "run-old"
    with pytest.raises(InspectError, match="matches several runs"):
        select_run(load_sources([path]), "run-")
    with pytest.raises(InspectError, match=r"no such run.*run-old, run-new"):
        select_run(load_sources([path]), "nope")


def test_the_same_lines_from_a_file_and_its_journal_export_are_counted_once(
        tmp_path: Path) -> None:
    ours = _lines("run-dup", ["starting", "ready", "stopped"])
    (tmp_path / "asmcd.log").write_text("\n".join(ours) + "\n")
    (tmp_path / "journal.json").write_text("\n".join(journal_entry(line, 1.7e9)
                                                     for line in ours) + "\n")
    inputs = select_run(load_sources([tmp_path / "asmcd.log", tmp_path / "journal.json"]))
    assert [r["event"] for r in inputs.records] == ["starting", "ready", "stopped"]
