"""The inputs of an inspection: which file is what, and which run each belongs to.

``asmcd inspect PATH...`` takes logs, telemetry files, CAN captures and folders
holding them (``asmcd demo --output DIR`` leaves ``DIR/asmcd.log`` and
``DIR/telemetry/*.tlm``), in any mix. A file's type is read from its first bytes,
never from its name alone: telemetry starts with ``ASMCDTLM``, a BLF capture with
``LOGG``, an ASC capture with ``date``/``base``, a candump ``-L`` capture with
``(seconds) channel id#data``; a log is JSON lines (or a journal export of them).
A file named on the command line that is none of these is an error naming what it
starts with; inside a folder it is skipped with a note.

Logs and telemetry carry the run id (the ``run`` field of every line, ``run_id`` in
each telemetry header; the daemon uses one id for both). A capture carries none: it
is attached to the run being inspected, with a note when its time span does not
overlap the run's.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from asmcd.inspect.errors import InspectError
from asmcd.inspect.logs import JournalLine, LogFile, Record, parse_timestamp, read_log, runs_in
from asmcd.telemetry.fileformat import (
    FILE_MAGIC,
    TelemetryFormatError,
    TelemetryTruncatedError,
    read_header,
)

Kind = Literal["log", "telemetry", "capture"]

_FOLDER_SUFFIXES = frozenset({".tlm", ".log", ".json", ".jsonl", ".ndjson", ".txt", ".blf",
                              ".asc"})
_CANDUMP_LINE = re.compile(rb"^\(\d+(\.\d+)?\)\s+\S+\s+[0-9A-Fa-f]{3,8}#")
_JOURNAL_SHORT = re.compile(rb"^\S.*?\[\d+\]: \{")
_SNIFF_BYTES = 4096


def classify(path: Path) -> Kind:
    """What ``path`` holds, from its first bytes; InspectError when it is none of ours."""
    try:
        with open(path, "rb") as handle:
            head = handle.read(_SNIFF_BYTES)
    except OSError as err:
        raise InspectError(f"{path}: cannot read: {err.strerror or err}") from err
    if head[:8] and (head.startswith(FILE_MAGIC) or FILE_MAGIC.startswith(head[:8])):
        return "telemetry"
    if head.startswith(b"LOGG"):
        return "capture"
    first = next((line.strip() for line in head.splitlines() if line.strip()), b"")
    lowered = first.lower()
    if lowered.startswith((b"date ", b"base hex", b"base dec")):
        return "capture"
    if _CANDUMP_LINE.match(first):
        return "capture"
    if first.lstrip(b"\x1e").startswith(b"{") or _JOURNAL_SHORT.match(first):
        return "log"
    if not head:
        return "log"  # an empty log: read_log notes it
    shown = head[:16]
    raise InspectError(f"{path}: not an asmcd log, telemetry file or CAN capture (.blf, .asc, "
                       f"candump .log); it starts with {shown!r}")


@dataclass(frozen=True, slots=True)
class RunInfo:
    """One run found among the inputs."""

    run: str
    start_unix_s: float
    log_lines: int
    telemetry_files: int


@dataclass(slots=True)
class Sources:
    """Every input, read or indexed; nothing chosen yet."""

    logs: list[LogFile] = field(default_factory=list)
    telemetry: dict[str, list[Path]] = field(default_factory=dict)
    """Telemetry files by run id, in the order given (sorted by header at selection)."""
    headers: dict[Path, dict[str, object]] = field(default_factory=dict)
    captures: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def runs(self) -> list[RunInfo]:
        """The runs found, oldest first (by first log timestamp or telemetry open time)."""
        starts: dict[str, float] = {}
        lines: dict[str, int] = {}
        for log in self.logs:
            for run, records in runs_in(log.records).items():
                lines[run] = lines.get(run, 0) + len(records)
                first = next((t for r in records
                              if (t := parse_timestamp(r.get("timestamp"))) is not None), None)
                if first is not None:
                    starts[run] = min(starts.get(run, math.inf), first)
        for run, paths in self.telemetry.items():
            for path in paths:
                opened = self.headers[path].get("opened_unix_ns")
                if isinstance(opened, int):
                    starts[run] = min(starts.get(run, math.inf), opened / 1e9)
        names = set(lines) | set(self.telemetry)
        infos = [RunInfo(run, starts.get(run, math.inf), lines.get(run, 0),
                         len(self.telemetry.get(run, ()))) for run in names]
        return sorted(infos, key=lambda info: (info.start_unix_s, info.run))


@dataclass(slots=True)
class RunInputs:
    """The inputs of one run: its log records, telemetry files and the captures."""

    run: str
    records: list[Record]
    journal: list[JournalLine]
    telemetry_files: list[Path]
    captures: list[Path]
    log_paths: list[Path]
    notes: list[str]
    other_runs: list[RunInfo]


def expand(paths: Sequence[str | Path]) -> tuple[list[tuple[Path, Kind]], list[str]]:
    """Each input file with its kind; folders walked (recursively) for known suffixes."""
    found: list[tuple[Path, Kind]] = []
    notes: list[str] = []
    for raw in paths:
        path = Path(raw)
        if path.is_dir():
            members = sorted(p for p in path.rglob("*") if p.is_file()
                             and p.suffix.lower() in _FOLDER_SUFFIXES
                             and not p.name.startswith("."))
            if not members:
                raise InspectError(f"{path}: a folder without logs, telemetry (*.tlm) or CAN "
                                   "captures")
            for member in members:
                try:
                    found.append((member, classify(member)))
                except InspectError as err:
                    notes.append(f"skipped {err}")
        elif path.exists():
            found.append((path, classify(path)))
        else:
            raise InspectError(f"{path}: no such file or folder")
    return found, notes


def load_sources(paths: Sequence[str | Path]) -> Sources:
    """Read the logs, index the telemetry files by run, list the captures."""
    found, notes = expand(paths)
    sources = Sources(notes=notes)
    for path, kind in found:
        if kind == "log":
            log = read_log(path)
            sources.logs.append(log)
            sources.notes.extend(f"{path.name}: {note}" for note in log.notes)
        elif kind == "telemetry":
            try:
                header = read_header(path)
            except TelemetryTruncatedError as err:
                sources.notes.append(f"skipped {err} (no rows)")
                continue
            except TelemetryFormatError as err:
                raise InspectError(str(err)) from err
            run = str(header.get("run_id", "?"))
            sources.telemetry.setdefault(run, []).append(path)
            sources.headers[path] = header
        else:
            sources.captures.append(path)
    return sources


def _match_run(wanted: str, runs: Iterable[RunInfo]) -> RunInfo:
    infos = list(runs)
    exact = [info for info in infos if info.run == wanted]
    if exact:
        return exact[0]
    partial = [info for info in infos if wanted in info.run]
    if len(partial) == 1:
        return partial[0]
    known = ", ".join(info.run for info in infos) or "none"
    if partial:
        raise InspectError(f"--run {wanted!r} matches several runs: "
                           + ", ".join(info.run for info in partial))
    raise InspectError(f"--run {wanted!r}: no such run among the inputs (runs: {known})")


def select_run(sources: Sources, run: str | None = None) -> RunInputs:
    """The inputs of ``run`` (an id or a unique part of one); by default the latest run."""
    runs = sources.runs()
    if not runs:
        if sources.captures:
            return RunInputs("", [], [], [], list(sources.captures), [], list(sources.notes), [])
        raise InspectError("no run found in the inputs: no asmcd log line and no telemetry row")
    chosen = _match_run(run, runs) if run is not None else runs[-1]
    notes = list(sources.notes)
    others = [info for info in runs if info.run != chosen.run]
    if others and run is None:
        notes.append(f"the inputs hold {len(runs)} runs; this is the latest, pick another with "
                     "--run ID (" + ", ".join(info.run for info in others) + ")")
    records: list[Record] = []
    seen: set[tuple[object, ...]] = set()
    log_paths: list[Path] = []
    journal: list[JournalLine] = []
    per_file: list[tuple[float, list[Record]]] = []
    for log in sources.logs:
        mine = [r for r in log.records if str(r["run"]) == chosen.run]
        if mine:
            log_paths.append(log.path)
            first = next((t for r in mine if (t := parse_timestamp(r.get("timestamp")))
                          is not None), math.inf)
            per_file.append((first, mine))
        journal.extend(log.journal)
    # files in time order (rotated logs), lines in file order: the wall clock may step
    # back (NTP) within a run, the order the daemon wrote in does not
    for _, mine in sorted(per_file, key=lambda item: item[0]):
        for record in mine:
            key = (record.get("timestamp"), record.get("event"), record.get("t_s"),
                   record.get("level"))
            if key in seen:
                continue  # the same line read twice (a file and a journal export of it)
            seen.add(key)
            records.append(record)
    journal = _journal_of_run(journal, chosen, runs)
    files = sorted(sources.telemetry.get(chosen.run, []),
                   key=lambda p: (_int(sources.headers[p].get("file_index")),
                                  _int(sources.headers[p].get("opened_unix_ns")), p.name))
    return RunInputs(chosen.run, records, journal, files, list(sources.captures), log_paths,
                     notes, others)


def _int(value: object) -> int:
    return value if isinstance(value, int) else 0


def _journal_of_run(lines: list[JournalLine], chosen: RunInfo,
                    runs: list[RunInfo]) -> list[JournalLine]:
    """Other journal lines from the run's start to the next run's start."""
    later = [info.start_unix_s for info in runs if info.start_unix_s > chosen.start_unix_s]
    end = min(later) if later else math.inf
    begin = chosen.start_unix_s - 1.0
    return sorted((ln for ln in lines if begin <= ln.unix_s < end), key=lambda ln: ln.unix_s)
