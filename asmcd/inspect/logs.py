"""Reading the daemon's structlog JSON logs, as a file or as a journal export.

Three shapes reach the inspector, in any mix, even within one file:

* the JSON lines the daemon writes (:mod:`asmcd.logs`; ``asmcd demo`` leaves
  ``asmcd.log``), which is also what ``journalctl -u asmcd -o cat`` prints;
* ``journalctl -u asmcd -o json`` (or ``-o json-seq``): one journal entry per line
  whose ``MESSAGE`` field holds our JSON line; entries that are not ours (systemd's
  "Main process exited, code=killed" ...) are kept apart as :class:`JournalLine`,
  because they often say how a run ended;
* ``journalctl -o short`` / ``short-iso``: ``prefix asmcd[PID]: {...}``.

Every line of ours carries ``run``, ``event``, ``level`` and ``timestamp``. A line
that cannot be read is skipped and counted, with a note naming its line number: a
last line cut short (a crash mid-write), NUL padding (a file system that lost the
tail after a power cut), text that is not JSON. A file with not one line of ours
raises :class:`LogFormatError` saying what it looks like.
"""

from __future__ import annotations

import datetime as dt
import json
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from asmcd.inspect.errors import InspectError

Record = dict[str, Any]
"""One log line of ours: its JSON object, plus ``_line`` (its line number)."""

_SHORT_PREFIX = re.compile(r"^\S.*?\[\d+\]: (?=\{)")
_CONSOLE_LINE = re.compile(r"^\d{4}-\d\d-\d\dT\S+\s+\[\s*(debug|info|warning|error|critical)\s*\]")
_JOURNAL_KEYS = ("__REALTIME_TIMESTAMP", "__CURSOR", "_PID", "_SYSTEMD_UNIT", "PRIORITY")
_MAX_NOTED_LINES = 5


class LogFormatError(InspectError):
    """A file given as a log holds no line of an asmcd log."""


@dataclass(frozen=True, slots=True)
class JournalLine:
    """A journal entry that is not an asmcd JSON line (systemd, a traceback...)."""

    unix_s: float
    unit: str
    message: str


@dataclass(slots=True)
class LogFile:
    """What one file yielded: our records in file order, other journal lines, notes."""

    path: Path
    records: list[Record] = field(default_factory=list)
    journal: list[JournalLine] = field(default_factory=list)
    formats: dict[str, int] = field(default_factory=dict)
    """Lines per shape: ``json`` (file or ``-o cat``), ``journal-json``, ``journal-short``."""
    lines: int = 0
    skipped: int = 0
    notes: list[str] = field(default_factory=list)

    @property
    def format(self) -> str:
        """The shape most lines had (``json``, ``journal-json``, ``journal-short``)."""
        return max(self.formats, key=lambda k: self.formats[k]) if self.formats else "empty"


def parse_timestamp(text: Any) -> float | None:
    """Unix seconds of an ISO-8601 ``timestamp`` field (structlog's, UTC), None if unreadable."""
    if not isinstance(text, str):
        return None
    try:
        stamp = dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        return None
    if stamp.tzinfo is None:
        stamp = stamp.replace(tzinfo=dt.UTC)
    return stamp.timestamp()


def _is_ours(obj: Any) -> bool:
    return isinstance(obj, dict) and isinstance(obj.get("event"), str) and "run" in obj


class _Skips:
    """Skipped lines by reason, with the first few line numbers of each."""

    def __init__(self) -> None:
        self.by_reason: dict[str, list[int]] = {}
        self.count = 0

    def add(self, reason: str, line: int) -> None:
        self.count += 1
        numbers = self.by_reason.setdefault(reason, [])
        if len(numbers) <= _MAX_NOTED_LINES:
            numbers.append(line)

    def notes(self, counts: dict[str, int]) -> list[str]:
        out = []
        for reason, numbers in self.by_reason.items():
            shown = ", ".join(str(n) for n in numbers[:_MAX_NOTED_LINES])
            more = " ..." if counts[reason] > _MAX_NOTED_LINES else ""
            out.append(f"{counts[reason]} line(s) skipped: {reason} (line {shown}{more})")
        return out


def read_log(path: str | Path) -> LogFile:
    """Read one log file (any of the shapes in the module docstring), tolerating damage.

    Raises :class:`LogFormatError` when the file has lines but none of them is ours,
    naming what it looks like; OSError is translated into it as well.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise LogFormatError(f"{path}: cannot read: {err.strerror or err}") from err
    result = LogFile(path)
    if not raw.strip(b"\x00 \t\r\n"):
        result.notes.append("empty file: no log lines")
        return result
    text = raw.decode("utf-8", errors="replace")
    lines = text.split("\n")
    ends_clean = text.endswith("\n")
    if ends_clean:
        lines.pop()
    skips = _Skips()
    counts: dict[str, int] = {}
    console = 0

    def skip(reason: str, number: int) -> None:
        skips.add(reason, number)
        counts[reason] = counts.get(reason, 0) + 1

    last = len(lines)
    for number, line in enumerate(lines, start=1):
        result.lines += 1
        stripped = line.strip().lstrip("\x1e")
        if not stripped:
            continue
        if not stripped.strip("\x00"):
            skip("NUL bytes (unwritten file tail after a crash or power cut?)", number)
            continue
        shape = "json"
        if not stripped.startswith("{"):
            match = _SHORT_PREFIX.match(stripped)
            if match is None:
                if _CONSOLE_LINE.match(stripped):
                    console += 1
                skip("not JSON", number)
                continue
            stripped = stripped[match.end():]
            shape = "journal-short"
        try:
            obj = json.loads(stripped)
        except ValueError:
            if number == last and not ends_clean:
                skip("last line cut short (crash mid-write?)", number)
            else:
                skip("damaged JSON", number)
            continue
        if isinstance(obj, dict) and "MESSAGE" in obj and any(k in obj for k in _JOURNAL_KEYS):
            shape = "journal-json"
            message = obj["MESSAGE"]
            if isinstance(message, list):  # journald: non-UTF-8 fields are byte arrays
                try:
                    message = bytes(message).decode("utf-8", errors="replace")
                except (TypeError, ValueError):
                    message = None
            if message is None:
                skip("journal MESSAGE omitted as too long (export with journalctl --all)",
                     number)
                continue
            if not isinstance(message, str):
                skip("journal MESSAGE is not text", number)
                continue
            inner: Any = None
            if message.lstrip().startswith("{"):
                try:
                    inner = json.loads(message)
                except ValueError:
                    inner = None
            if not _is_ours(inner):
                result.journal.append(JournalLine(
                    _journal_time_s(obj), str(obj.get("_SYSTEMD_UNIT") or obj.get("UNIT")
                                              or obj.get("SYSLOG_IDENTIFIER") or ""),
                    message.rstrip()))
                result.formats[shape] = result.formats.get(shape, 0) + 1
                continue
            obj = inner
        if not _is_ours(obj):
            skip("JSON without asmcd's run/event fields", number)
            continue
        obj["_line"] = number
        result.records.append(obj)
        result.formats[shape] = result.formats.get(shape, 0) + 1
    result.skipped = skips.count
    result.notes.extend(skips.notes(counts))
    if not result.records and not result.journal:
        hint = ""
        if console:
            hint = ("; it looks like the console renderer's output: set [logging] "
                    "format = \"json\" (the default under systemd)")
        first = next((ln.strip() for ln in lines if ln.strip()), "")[:60]
        raise LogFormatError(f"{path}: not an asmcd log: none of its {result.lines} line(s) "
                             f"is an asmcd JSON log line (first: {first!r}){hint}")
    return result


def _journal_time_s(entry: dict[str, Any]) -> float:
    try:
        return int(entry["__REALTIME_TIMESTAMP"]) / 1e6
    except (KeyError, TypeError, ValueError):
        return float("nan")


def runs_in(records: Iterable[Record]) -> dict[str, list[Record]]:
    """Records grouped by their ``run`` field, each group in file order."""
    runs: dict[str, list[Record]] = {}
    for record in records:
        runs.setdefault(str(record["run"]), []).append(record)
    return runs
