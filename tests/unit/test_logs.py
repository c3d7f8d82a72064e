"""Log lines are JSON with the run id, for structlog and stdlib loggers alike."""

from __future__ import annotations

import io
import json
import logging
from collections.abc import Iterator
from pathlib import Path

import pytest
import structlog

from asmcd import logs


@pytest.fixture(autouse=True)
def _restore_logging() -> Iterator[None]:
    yield
    logs.reset()


def test_json_lines_carry_the_run_id_for_structlog_and_stdlib() -> None:
    stream = io.StringIO()
    run = logs.configure(fmt="json", stream=stream, run_id="abc123")
    structlog.get_logger("asmcd.test").info("state", old="disabled", new="holding")
    logging.getLogger("can.interfaces").warning("bus error %d", 5)
    lines = [json.loads(line) for line in stream.getvalue().splitlines()]
    assert run == "abc123"
    assert [line["run"] for line in lines] == ["abc123", "abc123"]
    assert lines[0]["event"] == "state" and lines[0]["new"] == "holding"
    assert lines[0]["level"] == "info" and "timestamp" in lines[0]
    assert lines[1]["event"] == "bus error 5" and lines[1]["logger"] == "can.interfaces"


def test_exceptions_are_structured_not_lost() -> None:
    stream = io.StringIO()
    logs.configure(fmt="json", stream=stream)
    try:
        raise ValueError("bad byte 0x7f")
    except ValueError:
        structlog.get_logger("asmcd.test").exception("parse_failed")
    line = json.loads(stream.getvalue().splitlines()[-1])
    assert line["event"] == "parse_failed"
    assert "bad byte 0x7f" in json.dumps(line["exception"])


def test_auto_format_is_json_when_not_a_terminal() -> None:
    stream = io.StringIO()
    logs.configure(fmt="auto", stream=stream)
    structlog.get_logger("asmcd.test").info("hello")
    assert json.loads(stream.getvalue())["event"] == "hello"


def test_reopen_writes_to_a_new_file_after_rotation(tmp_path: Path) -> None:
    path = tmp_path / "asmcd.log"
    logs.configure(fmt="json", path=path)
    structlog.get_logger("asmcd.test").info("before")
    path.rename(tmp_path / "asmcd.log.1")
    logs.reopen()
    structlog.get_logger("asmcd.test").info("after")
    assert json.loads(path.read_text())["event"] == "after"
    assert json.loads((tmp_path / "asmcd.log.1").read_text())["event"] == "before"
