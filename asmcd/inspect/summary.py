"""The story of one run: how well it tracked, and whether anything went wrong.

:func:`summarize` joins what the log says (the daemon's own accounting: each move's
``move_done`` with the axis's measured errors, state changes, faults with their
reasons, timing windows) with what the telemetry shows (every cycle), and says for
each figure which source it comes from. Neither is required: a log alone, or
telemetry alone, tells what it can.

Per-move figures from telemetry (vectorised, no loop over rows). A move's rows are
found the way the axis counts them (:mod:`asmcd.axis`): a program starts in the
first MOVING row; each change of ``move_index`` starts the next move; the row that
leaves MOVING belongs to the last move when its error was computed in that cycle
(``e_m == x_m - x_d_m`` exactly: the program ended or the following-error check
tripped). Where the log has the move's ``move_done``, its ``cycles`` bound the rows
exactly (a stop ramp after an abandoned move is not counted), and the two sources
are compared: they agree when the telemetry holds every row of the move. The error
is the MEASURED one (position estimate minus reference): on the rig the true rod
position is unknown.

Times: ``t_s`` is the loop clock (the same clock in log events and telemetry);
``t0_s`` is the first cycle's, and the text shows times relative to it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from asmcd.inspect.can_capture import summarize_capture
from asmcd.inspect.errors import InspectError
from asmcd.inspect.logs import Record, parse_timestamp
from asmcd.inspect.sources import RunInputs, load_sources, select_run
from asmcd.telemetry.fileformat import TelemetryData, TelemetryFormatError, read_telemetry_files
from asmcd.telemetry.schema import STATE_CODES, VALVE_STATE_CODES, Flag

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

_META = frozenset({"event", "level", "logger", "timestamp", "run", "_line"})
_SERVICE_EVENTS = frozenset({
    "starting", "ready", "state", "program_start", "move_done", "program_done", "fault",
    "timing", "overruns", "command", "stopping", "stopped", "telemetry_closed",
    "telemetry_file_opened", "telemetry_rotated", "telemetry_reopened", "estimates_restored",
    "adaptation_reset", "realtime_step", "can_capture_started", "can_capture_stopped",
    "drivers"})
_AGREE_REL = 1e-9
_AGREE_ABS_M = 1e-12


# --- result types ---------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class MoveFigures:
    """Tracking error of one move (measured: position estimate - reference), metres."""

    cycles: int
    max_abs_error_m: float
    rms_error_m: float
    final_error_m: float


@dataclass(slots=True)
class MoveSummary:
    """One move: where and when, its figures from the log and from telemetry."""

    number: int
    """Order in the run (0-based, over all programs): what ``--move`` selects."""
    program: int
    """1-based program count in the run."""
    index: int
    """Index within its program (the axis's ``move_index``)."""
    to_m: float
    completed: bool | None
    t_start_s: float
    t_end_s: float
    from_m: float = math.nan
    log: MoveFigures | None = None
    """The axis's own accounting (the ``move_done`` log line)."""
    telemetry: MoveFigures | None = None
    """Computed from the telemetry rows of the move."""
    rows_missing: int = 0
    """Rows of the move the telemetry lacks (dropped by the writer, or files absent)."""
    agree: bool | None = None
    """Log and telemetry figures equal (None: only one source)."""

    @property
    def figures(self) -> MoveFigures:
        """The log's figures when present (exact, complete), else the telemetry's."""
        figures = self.log or self.telemetry
        assert figures is not None
        return figures

    @property
    def source(self) -> str:
        return "log" if self.log is not None else "telemetry"


@dataclass(slots=True)
class RunSummary:
    """Everything ``asmcd inspect`` tells about one run (``as_json`` for ``--json``)."""

    run: str
    inputs: dict[str, list[str]]
    t0_s: float
    period_s: float | None
    start: dict[str, Any]
    end: dict[str, Any]
    config: dict[str, Any]
    programs: list[dict[str, Any]]
    moves: list[MoveSummary]
    states: list[dict[str, Any]]
    faults: list[dict[str, Any]]
    timing: dict[str, Any]
    estimates: dict[str, Any]
    encoder: dict[str, Any]
    valve: dict[str, Any]
    can: list[dict[str, Any]]
    telemetry: dict[str, Any]
    warnings: list[dict[str, Any]]
    journal: list[dict[str, Any]]
    notes: list[str] = field(default_factory=list)
    drivers: dict[str, Any] = field(default_factory=dict)
    """The drivers' own counters, logged by the daemon at its stop ("drivers" event)."""
    other_runs: list[str] = field(default_factory=list)

    def as_json(self) -> dict[str, Any]:
        out = asdict(self)
        out["moves"] = [{**asdict(m), "source": m.source} for m in self.moves]
        return out


# --- entry points ---------------------------------------------------------------------------

def inspect_paths(paths: Sequence[str | Path], *, run: str | None = None,
                  node_id: int | None = None, frames: int = 0) -> RunSummary:
    """Read ``paths`` (files and folders, any mix) and summarise one run of them."""
    inputs = select_run(load_sources(paths), run)
    return summarize(inputs, node_id=node_id, frames=frames)


def load_telemetry(inputs: RunInputs) -> TelemetryData | None:
    """The run's telemetry (all its files, in order), or None when there is none."""
    if not inputs.telemetry_files:
        return None
    try:
        return read_telemetry_files(inputs.telemetry_files)
    except TelemetryFormatError as err:
        raise InspectError(str(err)) from err


def summarize(inputs: RunInputs, *, data: TelemetryData | None = None, node_id: int | None = None,
              frames: int = 0) -> RunSummary:
    """The story of the run in ``inputs``; ``data``: its telemetry if already read."""
    if data is None:
        data = load_telemetry(inputs)
    records = inputs.records
    events = _by_event(records)
    notes = list(inputs.notes)
    if data is not None:
        notes.extend(f"telemetry: {note}" for note in data.notes)
    header = data.header if data is not None else {}
    starting = _fields(events.get("starting", [{}])[-1])
    config = {**(header.get("extra") or {}), **starting}
    if header.get("controller"):
        config.setdefault("controller_class", header["controller"])
    period = config.get("period_s")
    period_s = float(period) if isinstance(period, int | float) else None
    tel = _Telemetry(data, period_s) if data is not None and len(data) else None
    if data is not None and not len(data):
        notes.append("telemetry: the files hold no rows")
    t0_s = _t0(tel, records)
    moves = _moves(_log_moves(records), tel, period_s)
    valve_node = node_id if node_id is not None else _int_or_none(config.get("valve_node_id"))
    can = [summarize_capture(path, node_id=valve_node, frames=frames).as_json()
           for path in inputs.captures]
    return RunSummary(
        run=inputs.run,
        inputs={"logs": [str(p) for p in inputs.log_paths],
                "telemetry": [str(p) for p in inputs.telemetry_files],
                "captures": [str(p) for p in inputs.captures]},
        t0_s=t0_s, period_s=period_s,
        start=_start(events, header), end=_end(events, records, inputs, tel),
        config=config, programs=_programs(records),
        moves=moves, states=_states(events, tel), faults=_faults(events, tel, period_s),
        timing=_timing(events, tel), estimates=_estimates(events, tel),
        encoder=tel.encoder() if tel else {}, valve=tel.valve() if tel else {},
        can=can, telemetry=_telemetry_info(data), warnings=_warnings(records),
        journal=[{"unix_s": ln.unix_s, "unit": ln.unit, "message": ln.message}
                 for ln in inputs.journal],
        notes=notes, other_runs=[info.run for info in inputs.other_runs],
        drivers=_drivers(events))


def _drivers(events: dict[str, list[Record]]) -> dict[str, Any]:
    found = events.get("drivers")
    if not found:
        return {}
    last = found[-1]
    return {key: last.get(key) for key in ("encoder", "valve", "driver_errors")
            if last.get(key) is not None}


# --- log helpers ----------------------------------------------------------------------------

def _by_event(records: Iterable[Record]) -> dict[str, list[Record]]:
    events: dict[str, list[Record]] = {}
    for record in records:
        events.setdefault(str(record["event"]), []).append(record)
    return events


def _fields(record: Mapping[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in record.items() if k not in _META}


def _float(value: Any) -> float:
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) \
        else math.nan


def _int_or_none(value: Any) -> int | None:
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def _start(events: Mapping[str, list[Record]], header: Mapping[str, Any]) -> dict[str, Any]:
    starting = events.get("starting")
    if starting:
        return {"timestamp": starting[0].get("timestamp"), "source": "log"}
    if header.get("opened_utc"):
        return {"timestamp": header["opened_utc"], "source": "telemetry header"}
    return {"timestamp": None, "source": None}


def _end(events: Mapping[str, list[Record]], records: Sequence[Record], inputs: RunInputs,
         tel: _Telemetry | None) -> dict[str, Any]:
    stopped = events.get("stopped")
    out: dict[str, Any] = {}
    if stopped:
        out = {"timestamp": stopped[-1].get("timestamp"), "clean": True,
               "how": "controlled stop ('stopped' logged)"}
    elif records:
        out = {"timestamp": records[-1].get("timestamp"), "clean": False,
               "how": "no 'stopped' line: the daemon did not shut down cleanly (crash, kill, "
                      "power loss) or the log is cut short; last line shown"}
    if tel is not None:
        out["telemetry_closed"] = tel.data.closed
        if not tel.data.closed:
            out.setdefault("clean", False)
    if records and (start := parse_timestamp(records[0].get("timestamp"))) is not None and (
            end := parse_timestamp(out.get("timestamp"))) is not None:
        out["wall_duration_s"] = end - start
    if tel is not None:
        out["loop_duration_s"] = tel.span_s()
    return out


def _programs(records: Sequence[Record]) -> list[dict[str, Any]]:
    """Each ``program_start`` with the ``program_done`` that followed it, in log order."""
    programs: list[dict[str, Any]] = []
    for record in records:
        if record["event"] == "program_start":
            programs.append({"program": len(programs) + 1, **_fields(record)})
        elif record["event"] == "program_done" and programs and "done" not in programs[-1]:
            programs[-1]["done"] = _fields(record)
    return programs


@dataclass(slots=True)
class _LogMove:
    program: int
    index: int
    t_start_s: float
    t_done_s: float
    to_m: float
    completed: bool
    figures: MoveFigures


def _log_moves(records: Sequence[Record]) -> list[_LogMove]:
    """The log's moves in log order, each tied to the last ``program_start`` before it.

    Log order, not time, decides: a quick stop ends a move and a new program may start
    in the same cycle (same ``t_s``), and the axis queues the two in that order.
    """
    moves: list[_LogMove] = []
    program = 0
    program_t = math.nan
    previous_done = math.nan
    for record in records:
        event = record["event"]
        if event == "program_start":
            program += 1
            program_t = previous_done = _float(record.get("t_s"))
            continue
        if event != "move_done":
            continue
        t_done = _float(record.get("t_s"))
        index = int(record.get("index", -1))
        t_start = program_t if index == 0 else previous_done
        previous_done = t_done
        moves.append(_LogMove(
            program, index, t_start, t_done, _float(record.get("to_m")),
            bool(record.get("completed")),
            MoveFigures(int(record.get("cycles", 0)), _float(record.get("max_abs_error_m")),
                        _float(record.get("rms_error_m")), _float(record.get("final_error_m")))))
    return moves


def _states(events: Mapping[str, list[Record]], tel: _Telemetry | None) -> list[dict[str, Any]]:
    logged = events.get("state")
    if logged:
        return [{"t_s": _float(r.get("t_s")), "old": r.get("old"), "new": r.get("new"),
                 "timestamp": r.get("timestamp"), "source": "log"} for r in logged]
    return tel.transitions() if tel is not None else []


def _faults(events: Mapping[str, list[Record]], tel: _Telemetry | None,
            period_s: float | None) -> list[dict[str, Any]]:
    faults = [{"t_s": _float(r.get("t_s")), "timestamp": r.get("timestamp"), "source": "log",
               **{k: v for k, v in _fields(r).items() if k != "t_s"}}
              for r in events.get("fault", [])]
    if tel is None:
        return faults
    window = 0.5 * (period_s or tel.period_s())
    for entry in tel.fault_entries():
        twin = next((f for f in faults if abs(f["t_s"] - entry["t_s"]) <= window), None)
        if twin is None:
            faults.append({**entry, "source": "telemetry",
                           "reason": "not in the log (state code FAULT in telemetry)"})
        else:
            twin.setdefault("e_m", entry["e_m"])
    faults.sort(key=lambda f: f["t_s"])
    return faults


def _timing(events: Mapping[str, list[Record]], tel: _Telemetry | None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if tel is not None:
        out["telemetry"] = tel.timing()
    windows = events.get("stopped") or events.get("timing")
    if windows:
        last = windows[-1]
        out["log"] = {**{k: v for k, v in _fields(last).items()},
                      "from": f"'{last['event']}' line at {last.get('timestamp')} (the loop's "
                              "last stats window)"}
    overruns = events.get("overruns")
    if overruns:
        out["log_overrun_lines"] = len(overruns)
        out["log_overruns_total"] = overruns[-1].get("total")
    return out


def _estimates(events: Mapping[str, list[Record]], tel: _Telemetry | None) -> dict[str, Any]:
    out: dict[str, Any] = tel.estimates() if tel is not None else {}
    restored = events.get("estimates_restored")
    if restored:
        out["restored_at_start"] = restored[-1].get("params")
    resets = events.get("adaptation_reset")
    if resets:
        out["resets"] = [_float(r.get("t_s")) for r in resets]
    return out


def _warnings(records: Sequence[Record]) -> list[dict[str, Any]]:
    """Warning and error lines other than faults, grouped by event: count, first, last."""
    groups: dict[str, dict[str, Any]] = {}
    for record in records:
        level = str(record.get("level", ""))
        if level not in ("warning", "error", "critical") or record["event"] == "fault":
            continue
        event = str(record["event"])
        group = groups.get(event)
        if group is None:
            groups[event] = {"event": event, "level": level, "count": 1,
                             "first": {"timestamp": record.get("timestamp"), **_fields(record)},
                             "last_timestamp": record.get("timestamp")}
        else:
            group["count"] += 1
            group["last_timestamp"] = record.get("timestamp")
            if event == "telemetry_rows_dropped" and "total" in record:
                group["total_rows"] = record["total"]
    return list(groups.values())


def _telemetry_info(data: TelemetryData | None) -> dict[str, Any]:
    if data is None:
        return {}
    return {"rows": len(data), "files": len(data.paths), "blocks": data.blocks,
            "dropped_rows": data.dropped_rows, "closed": data.closed,
            "columns": list(data.names), "controller": data.header.get("controller")}


def _t0(tel: _Telemetry | None, records: Sequence[Record]) -> float:
    candidates = [t for r in records if math.isfinite(t := _float(r.get("t_s")))]
    if tel is not None:
        if tel.row[0] == 0:
            return float(tel.t[0])
        candidates.append(float(tel.t[0]))
    return min(candidates) if candidates else 0.0


# --- telemetry ------------------------------------------------------------------------------

def _codes(header: Mapping[str, Any], kind: str, defaults: Mapping[str, int]) -> dict[str, int]:
    codes = (header.get("codes") or {}).get(kind)
    if isinstance(codes, dict) and codes:
        return {str(k): int(v) for k, v in codes.items()}
    return dict(defaults)


class _Telemetry:
    """Column views and vectorised figures of one run's telemetry."""

    def __init__(self, data: TelemetryData, period_s: float | None) -> None:
        self.data = data
        self.header = data.header
        self.t = data.column("t_s")
        self.row = data.row_index
        self.state = data.column("state")
        self.flags = data.column("flags").astype(np.int64)
        self.e = data.column("e_m")
        self.state_codes = _codes(self.header, "state",
                                  {s.value: c for s, c in STATE_CODES.items()})
        self.valve_codes = _codes(self.header, "valve_state",
                                  {s.value: c for s, c in VALVE_STATE_CODES.items()})
        self.flag_bits = _codes(self.header, "flags",
                                {f.name.lower(): int(f.value) for f in Flag if f.name})
        self._period_s = period_s
        self._state_names = {c: n for n, c in self.state_codes.items()}

    def period_s(self) -> float:
        if self._period_s:
            return self._period_s
        dt = np.diff(self.t[: min(len(self.t), 10_000)])
        return float(np.median(dt)) if dt.size else math.nan

    def span_s(self) -> float:
        return float(self.t[-1] - self.t[0] + self.period_s())

    def flag(self, name: str) -> BoolArray:
        bit = self.flag_bits.get(name)
        if bit is None:
            return np.zeros(len(self.t), dtype=bool)
        mask: BoolArray = (self.flags & bit) != 0
        return mask

    # --- moves ---

    def segments(self) -> tuple[IntArray, IntArray, IntArray, FloatArray]:
        """Moves as row ranges ``[start, end)``: (starts, ends, program number, move index)."""
        moving = self.state == self.state_codes.get("moving", -1)
        n = len(moving)
        prev_moving = np.empty(n, dtype=bool)
        prev_moving[0] = False
        prev_moving[1:] = moving[:-1]
        x = self.data.column("x_m")
        xd = self.data.column("x_d_m")
        closing = ~moving & prev_moving & (self.e == x - xd)
        in_move = moving | closing
        program_start = moving & ~prev_moving
        index = self.data.column("move_index")
        new_index = np.empty(n, dtype=bool)
        new_index[0] = True
        new_index[1:] = index[1:] != index[:-1]
        seg_start = in_move & (program_start | new_index)
        next_starts = np.empty(n, dtype=bool)
        next_starts[-1] = True
        next_starts[:-1] = ~in_move[1:] | seg_start[1:]
        seg_end = in_move & next_starts
        starts = np.flatnonzero(seg_start)
        ends = np.flatnonzero(seg_end) + 1
        programs = np.cumsum(program_start)[starts]
        return starts, ends, programs.astype(np.int64), index[starts]

    def figures(self, starts: IntArray, ends: IntArray) -> list[MoveFigures | None]:
        """Count, max |e|, RMS and final e over each row range (vectorised reductions)."""
        lengths = ends - starts
        keep = lengths > 0
        out: list[MoveFigures | None] = [None] * len(starts)
        if not keep.any():
            return out
        s, lens = starts[keep], lengths[keep]
        offsets = np.cumsum(lens) - lens
        rows = np.repeat(s - offsets, lens) + np.arange(int(lens.sum()))
        e = self.e[rows]
        peak = np.maximum.reduceat(np.abs(e), offsets)
        sumsq = np.add.reduceat(e * e, offsets)
        final = e[offsets + lens - 1]
        rms = np.sqrt(sumsq / lens)
        for k, i in enumerate(np.flatnonzero(keep)):
            out[i] = MoveFigures(int(lens[k]), float(peak[k]), float(rms[k]), float(final[k]))
        return out

    def range_by_rows(self, start: int, cycles: int) -> tuple[int, int]:
        """Positions of the rows numbered ``row[start] .. row[start] + cycles - 1``."""
        end = int(np.searchsorted(self.row, self.row[start] + cycles, side="left"))
        return start, end

    # --- the rest ---

    def transitions(self) -> list[dict[str, Any]]:
        changes = np.flatnonzero(self.state[1:] != self.state[:-1]) + 1
        return [{"t_s": float(self.t[i]), "old": self._state_names.get(int(self.state[i - 1])),
                 "new": self._state_names.get(int(self.state[i])), "source": "telemetry"}
                for i in changes]

    def fault_entries(self) -> list[dict[str, Any]]:
        code = self.state_codes.get("fault")
        if code is None:
            return []
        fault = self.state == code
        entries = np.flatnonzero(fault[1:] & ~fault[:-1]) + 1
        if fault[0]:
            entries = np.concatenate(([0], entries))
        x = self.data.column("x_m")
        return [{"t_s": float(self.t[i]), "position_m": float(x[i]), "e_m": float(self.e[i])}
                for i in entries]

    def timing(self) -> dict[str, Any]:
        late = self.data.column("lateness_s")
        exe = self.data.column("prev_exec_s")[1:]
        tick = self.data.column("tick")
        contiguous = np.diff(self.row) == 1
        skipped = (np.diff(tick) - 1.0)[contiguous]
        out: dict[str, Any] = {"from": f"telemetry, all {len(self.t)} rows",
                               "cycles": len(self.t)}
        for name, values in (("lateness", late), ("exec", exe)):
            finite = values[np.isfinite(values)]
            if finite.size:
                p50, p99 = np.percentile(finite, [50, 99])
                out[f"{name}_p50_s"] = float(p50)
                out[f"{name}_p99_s"] = float(p99)
                out[f"{name}_max_s"] = float(finite.max())
        out["overruns"] = int(self.flag("skipped").sum())
        out["skipped_ticks"] = int(skipped[skipped > 0].sum()) if skipped.size else 0
        out["overrun_fault_cycles"] = int(self.flag("overrun_fault").sum())
        periods = np.diff(self.t)[contiguous]
        if periods.size:
            out["period_max_s"] = float(periods.max())
        return out

    def estimates(self) -> dict[str, Any]:
        names = [n for n in self.data.names if n.startswith("p_")]
        if not names:
            return {"note": "the controller has no adaptive estimates"}
        units = {c.name: c.unit for c in self.data.schema.columns}
        out: dict[str, Any] = {"source": "telemetry, first and last row", "params": {}}
        for name in names:
            column = self.data.column(name)
            out["params"][name[2:]] = {"start": float(column[0]), "end": float(column[-1]),
                                       "min": float(np.nanmin(column)),
                                       "max": float(np.nanmax(column)), "unit": units[name]}
        return out

    def encoder(self) -> dict[str, Any]:
        ok = self.flag("encoder_ok")
        bad = ~ok
        age = self.data.column("sample_age_s")[ok]
        age = age[np.isfinite(age)]
        out: dict[str, Any] = {"source": "telemetry", "cycles": len(ok),
                               "valid_samples": int(ok.sum()),
                               "invalid_samples": int(bad.sum()),
                               "longest_invalid_streak_cycles": _longest_run(bad)}
        if age.size:
            p50, p99 = np.percentile(age, [50, 99])
            out.update(sample_age_p50_s=float(p50), sample_age_p99_s=float(p99),
                       sample_age_max_s=float(age.max()))
        return out

    def valve(self) -> dict[str, Any]:
        codes = self.data.column("valve_state").astype(np.int64)
        counts = np.bincount(np.clip(codes, 0, None), minlength=max(self.valve_codes.values()) + 1)
        names = {c: n for n, c in self.valve_codes.items()}
        cycles_in = {names.get(c, f"code {c}"): int(k) for c, k in enumerate(counts) if k}
        safe = self.flag("output_safe")
        u = self.data.column("u")[~safe]
        out: dict[str, Any] = {
            "source": "telemetry", "cycles_in_state": cycles_in,
            "valve_fault_cycles": int(self.flag("valve_fault").sum()),
            "driver_error_cycles": int(self.flag("driver_error").sum()),
            "reset_requests": int(self.flag("valve_reset").sum()),
            "safe_output_cycles": int(safe.sum()),
            "saturated_cycles": int(self.flag("saturated").sum()),
        }
        if u.size:
            out["command_min"] = float(u.min())
            out["command_max"] = float(u.max())
        return out


def _longest_run(mask: BoolArray) -> int:
    if not mask.any():
        return 0
    padded = np.concatenate(([False], mask, [False])).astype(np.int8)
    edges = np.diff(padded)
    return int((np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)).max())


# --- moves: the two sources joined ----------------------------------------------------------

def _close(a: float, b: float) -> bool:
    return abs(a - b) <= max(_AGREE_ABS_M, _AGREE_REL * max(abs(a), abs(b)))


def _agree(log: MoveFigures, tel: MoveFigures) -> bool:
    return (log.cycles == tel.cycles and _close(log.max_abs_error_m, tel.max_abs_error_m)
            and _close(log.rms_error_m, tel.rms_error_m)
            and _close(log.final_error_m, tel.final_error_m))


def _moves(logged: list[_LogMove], tel: _Telemetry | None,
           period_s: float | None) -> list[MoveSummary]:
    out: list[MoveSummary] = []
    matched: set[int] = set()
    if tel is not None:
        starts, ends, programs, indices = tel.segments()
        t = tel.t
        xd = tel.data.column("x_d_m")
        window = 0.5 * (period_s or tel.period_s())
        period = period_s or tel.period_s()
        by_index: dict[int, list[int]] = {}
        for k in sorted(range(len(logged)), key=lambda k: logged[k].t_start_s):
            by_index.setdefault(logged[k].index, []).append(k)
        log_starts = {i: np.array([logged[k].t_start_s for k in ks]) for i, ks in
                      by_index.items()}
        ranges: list[tuple[int, int]] = []
        pairs: list[_LogMove | None] = []
        starts_present: dict[int, int] = {}
        for s, e, i in zip(starts, ends, indices, strict=True):
            twin = None
            missing_before = 0
            t_first = float(t[s])
            candidates = by_index.get(int(i), [])
            if candidates:
                j = int(np.searchsorted(log_starts[int(i)], t_first + window, side="right")) - 1
                if j >= 0 and candidates[j] not in matched and \
                        t_first <= logged[candidates[j]].t_done_s + window:
                    twin = logged[candidates[j]]
                    matched.add(candidates[j])
            if twin is None:
                ranges.append((int(s), int(e)))
            else:
                # rows before the first one present (dropped) still count in the move
                missing_before = max(0, round((t_first - twin.t_start_s) / period))
                ranges.append(tel.range_by_rows(int(s), twin.figures.cycles - missing_before))
            pairs.append(twin)
            if twin is None or missing_before == 0:
                starts_present[int(s)] = int(s)
        figures = tel.figures(np.array([r[0] for r in ranges], dtype=np.int64),
                              np.array([r[1] for r in ranges], dtype=np.int64))
        for (s, e), twin, figs, p, i in zip(ranges, pairs, figures, programs, indices,
                                            strict=True):
            last = max(s, e - 1)
            move = MoveSummary(
                number=0, program=twin.program if twin else int(p), index=int(i),
                to_m=twin.to_m if twin else float(xd[last]),
                completed=twin.completed if twin else None,
                t_start_s=twin.t_start_s if twin else float(t[s]),
                t_end_s=twin.t_done_s if twin else float(t[last]),
                from_m=float(xd[s]) if s == starts_present.get(int(s), -1) else math.nan,
                log=twin.figures if twin else None, telemetry=figs)
            if twin is not None:
                move.rows_missing = twin.figures.cycles - (figs.cycles if figs else 0)
                move.agree = figs is not None and _agree(twin.figures, figs)
            out.append(move)
    for k, lm in enumerate(logged):
        if k not in matched:
            out.append(MoveSummary(number=0, program=lm.program, index=lm.index, to_m=lm.to_m,
                                   completed=lm.completed, t_start_s=lm.t_start_s,
                                   t_end_s=lm.t_done_s, log=lm.figures,
                                   rows_missing=lm.figures.cycles if tel is not None else 0))
    out.sort(key=lambda m: (m.t_start_s if math.isfinite(m.t_start_s) else m.t_end_s))
    previous: MoveSummary | None = None
    for number, move in enumerate(out):
        move.number = number
        if move.index > 0 and previous is not None and previous.program == move.program:
            move.from_m = previous.to_m  # a program's moves start at the previous target
        previous = move
    return out


# --- text -----------------------------------------------------------------------------------

_STATE_LIST_MAX = 40
_WARNING_FIELDS_MAX = 4


def _ms(value: Any) -> str:
    return f"{value * 1e3:.3f}" if isinstance(value, int | float) and math.isfinite(value) \
        else "-"


def _um(value: float) -> str:
    return f"{value * 1e6:9.1f}" if math.isfinite(value) else f"{'-':>9}"


def _mm(value: float) -> str:
    return f"{value * 1e3:8.3f}" if math.isfinite(value) else f"{'-':>8}"


def _rel(t_s: float, t0_s: float) -> str:
    return f"{t_s - t0_s:9.3f}" if math.isfinite(t_s) else f"{'-':>9}"


def _check(move: MoveSummary) -> str:
    if move.log is None:
        return "telemetry only (no move_done line)"
    if move.telemetry is None:
        return "log only" + (f" ({move.rows_missing} rows missing)" if move.rows_missing else "")
    if move.agree:
        return "telemetry agrees"
    tel = move.telemetry
    text = (f"telemetry: max {tel.max_abs_error_m * 1e6:.1f}, rms {tel.rms_error_m * 1e6:.1f}, "
            f"final {tel.final_error_m * 1e6:.1f}")
    if move.rows_missing:
        text += f" over {tel.cycles} rows ({move.rows_missing} missing)"
    return text


def render_text(summary: RunSummary) -> str:
    """The summary as the terminal report of ``asmcd inspect``."""
    s = summary
    out: list[str] = []
    add = out.append
    t0 = s.t0_s
    add(f"run {s.run or '(none: capture only)'}")
    inputs = [f"{kind} {', '.join(Path(p).name for p in paths)}"
              for kind, paths in s.inputs.items() if paths]
    add("  inputs: " + ("; ".join(inputs) if inputs else "none"))
    end = s.end
    add(f"  start {s.start.get('timestamp') or '-'} ({s.start.get('source') or 'unknown'}); "
        f"end {end.get('timestamp') or '-'}: {end.get('how', 'unknown')}")
    spans = []
    if isinstance(end.get("loop_duration_s"), float):
        spans.append(f"loop time {end['loop_duration_s']:.1f} s")
    if isinstance(end.get("wall_duration_s"), float):
        spans.append(f"wall time {end['wall_duration_s']:.1f} s")
    if "telemetry_closed" in end:
        spans.append("telemetry closed cleanly" if end["telemetry_closed"]
                     else "telemetry NOT closed (crash or still running)")
    if spans:
        add("  " + ", ".join(spans) + f"; times below: loop clock since t0 = {t0:g} s")
    c = s.config
    if c:
        limits = c.get("limits_m")
        add(f"  config: controller {c.get('controller', '?')} (preset {c.get('preset') or '-'}), "
            f"period {_ms(c.get('period_s'))} ms; encoder {c.get('encoder', '?')} "
            f"({c.get('encoder_port') or '-'}); valve {c.get('valve', '?')} (channel "
            f"{c.get('valve_channel') or '-'}, node {c.get('valve_node_id') or '-'})"
            + (f"; limits {limits[0] * 1e3:.1f} .. {limits[1] * 1e3:.1f} mm"
               if isinstance(limits, list) and len(limits) == 2 else ""))
    if s.programs:
        add("")
        add("programs")
        for program in s.programs:
            done = program.get("done")
            add(f"  {program['program']}: t {_rel(_float(program.get('t_s')), t0).strip()} s, "
                f"{program.get('moves')} move(s), {_float(program.get('duration_s')):.1f} s planned"
                + (f", done: final error {_float(done.get('final_error_m')) * 1e6:.1f} um, "
                   f"peak {_float(done.get('peak_following_error_m')) * 1e6:.1f} um"
                   if done else ", not completed"))
    add("")
    if s.moves:
        add("moves: measured error = position estimate - reference (um); figures from the "
            "axis's move_done log line where present, else from telemetry")
        add(f"  {'#':>3} {'prog':>4} {'idx':>3} {'t start':>9} {'from mm':>8} {'to mm':>8} "
            f"{'done':>4} {'cycles':>7} {'max|e|':>9} {'rms':>9} {'final':>9}  check")
        for m in s.moves:
            f = m.figures
            done = "-" if m.completed is None else ("yes" if m.completed else "NO")
            add(f"  {m.number:3d} {m.program:4d} {m.index:3d} {_rel(m.t_start_s, t0)} "
                f"{_mm(m.from_m)} {_mm(m.to_m)} {done:>4} {f.cycles:7d} "
                f"{_um(f.max_abs_error_m)} {_um(f.rms_error_m)} {_um(f.final_error_m)}  "
                f"{_check(m)}")
    else:
        add("moves: none")
    add("")
    if s.faults:
        add("faults")
        for fault in s.faults:
            extra = []
            if isinstance(fault.get("position_m"), float):
                extra.append(f"position {fault['position_m'] * 1e3:.3f} mm")
            if isinstance(fault.get("peak_following_error_m"), float):
                extra.append(f"peak error {fault['peak_following_error_m'] * 1e6:.1f} um")
            wall = fault.get("timestamp") or "no wall time"
            add(f"  t {_rel(fault['t_s'], t0).strip()} s ({wall}): "
                f"{fault.get('code', '?')}: {fault.get('reason')}"
                + (f" [{', '.join(extra)}]" if extra else "") + f" ({fault['source']})")
    else:
        add("faults: none")
    if s.states:
        shown = s.states if len(s.states) <= _STATE_LIST_MAX else s.states[:_STATE_LIST_MAX]
        add(f"states ({len(s.states)} change(s), from {s.states[0]['source']}): " + "; ".join(
            f"{_rel(st['t_s'], t0).strip()} {st['old']}->{st['new']}" for st in shown)
            + (" ..." if len(shown) < len(s.states) else ""))
    add("")
    timing = s.timing
    tel = timing.get("telemetry")
    if tel:
        add(f"timing ({tel['from']}): lateness p50/p99/max {_ms(tel.get('lateness_p50_s'))} / "
            f"{_ms(tel.get('lateness_p99_s'))} / {_ms(tel.get('lateness_max_s'))} ms; "
            f"execution {_ms(tel.get('exec_p50_s'))} / {_ms(tel.get('exec_p99_s'))} / "
            f"{_ms(tel.get('exec_max_s'))} ms; overruns {tel['overruns']}, skipped ticks "
            f"{tel['skipped_ticks']}, overrun-fault cycles {tel['overrun_fault_cycles']}")
    logged = timing.get("log")
    if logged:
        add(f"timing (log, {logged['from']}): {logged.get('cycles', '?')} cycles; lateness "
            f"p50/p99/max {_ms(logged.get('lateness_p50_s'))} / "
            f"{_ms(logged.get('lateness_p99_s'))} / {_ms(logged.get('lateness_max_s'))} ms; "
            f"execution {_ms(logged.get('exec_p50_s'))} / {_ms(logged.get('exec_p99_s'))} / "
            f"{_ms(logged.get('exec_max_s'))} ms; overruns {logged.get('overruns', '?')}")
    est = s.estimates
    if est.get("params"):
        add(f"adaptive estimates ({est['source']})")
        for name, v in est["params"].items():
            add(f"  {name:<11} {v['start']:12.6g} -> {v['end']:12.6g} {v['unit']:<6} "
                f"(range {v['min']:.6g} .. {v['max']:.6g})")
    elif est.get("note"):
        add(f"adaptive estimates: {est['note']}")
    if est.get("restored_at_start"):
        add(f"  restored from the state file at start: {est['restored_at_start']}")
    enc = s.encoder
    if enc:
        add(f"encoder ({enc['source']}): {enc['invalid_samples']} of {enc['cycles']} cycles "
            f"without a valid sample (longest streak {enc['longest_invalid_streak_cycles']}); "
            f"sample age p50/p99/max {_ms(enc.get('sample_age_p50_s'))} / "
            f"{_ms(enc.get('sample_age_p99_s'))} / {_ms(enc.get('sample_age_max_s'))} ms")
    valve = s.valve
    if valve:
        states = ", ".join(f"{k} {v}" for k, v in valve["cycles_in_state"].items())
        add(f"valve ({valve['source']}): cycles in state: {states}; fault cycles "
            f"{valve['valve_fault_cycles']}, driver errors {valve['driver_error_cycles']}, "
            f"reset requests {valve['reset_requests']}, safe outputs "
            f"{valve['safe_output_cycles']}, saturated {valve['saturated_cycles']}"
            + (f"; command {valve['command_min'] * 100:+.2f} .. {valve['command_max'] * 100:+.2f} %"
               if "command_min" in valve else ""))
    enc_driver = s.drivers.get("encoder")
    if isinstance(enc_driver, dict):
        add(f"encoder driver (log, at stop): frames good {enc_driver.get('frames_good')}, bad "
            f"{enc_driver.get('frames_bad')}, fault {enc_driver.get('frames_fault')}, timeouts "
            f"{enc_driver.get('timeouts')}, I/O errors {enc_driver.get('io_errors')}; last error: "
            f"{enc_driver.get('last_error') or 'none'}")
    valve_driver = s.drivers.get("valve")
    if isinstance(valve_driver, dict):
        add(f"valve driver (log, at stop): frames tx {valve_driver.get('frames_tx')}, rx "
            f"{valve_driver.get('frames_rx')}, unknown {valve_driver.get('unknown_frames')}, "
            f"malformed {valve_driver.get('malformed_frames')}, EMCY "
            f"{valve_driver.get('emcy_count')}, bus errors {valve_driver.get('bus_errors')}; "
            f"last fault: {valve_driver.get('last_fault') or 'none'}")
    for capture in s.can:
        out.extend(render_capture(capture))
    if s.warnings:
        add("")
        add("warnings and errors in the log (besides faults)")
        for w in s.warnings:
            first = {k: v for k, v in w["first"].items() if k != "timestamp"}
            fields = ", ".join(f"{k}={v}" for k, v in list(first.items())[:_WARNING_FIELDS_MAX])
            add(f"  {w['event']} ({w['level']}) x{w['count']}"
                + (f", {w['total_rows']} rows in all" if "total_rows" in w else "")
                + f": first at {w['first'].get('timestamp')}: {fields}")
    if s.journal:
        add("")
        add("other journal lines in the run's time span")
        for line in s.journal[:20]:
            add(f"  {line['unit']}: {line['message']}")
    if s.notes:
        add("")
        add("notes")
        out.extend(f"  {note}" for note in s.notes)
    return "\n".join(out)


def render_capture(capture: Mapping[str, Any]) -> list[str]:
    """The lines of one decoded CAN capture (see :mod:`asmcd.inspect.can_capture`)."""
    out = [""]
    add = out.append
    add(f"CAN capture {Path(capture['path']).name}: {capture['frames']} frames over "
        f"{capture['duration_s']:.3f} s, valve node {capture['node_id']} "
        f"({capture['node_id_source']})")
    add("  frames: " + ", ".join(f"{k} {v}" for k, v in sorted(capture["by_kind"].items())))
    for name in ("setpoint", "status", "heartbeat"):
        st = capture[name]
        if st.get("frames", 0) >= 2:
            add(f"  {name} PDO interval" if name != "heartbeat" else "  valve heartbeat interval")
            out[-1] += (f": {st['frames']} frames, mean {_ms(st['interval_mean_s'])} ms, "
                        f"p50 {_ms(st['interval_p50_s'])}, p99 {_ms(st['interval_p99_s'])}, "
                        f"min {_ms(st['interval_min_s'])}, max {_ms(st['interval_max_s'])} ms, "
                        f"std {_ms(st['interval_std_s'])} ms; {st['late_intervals']} interval(s) "
                        "> 1.5 x median")
    if capture["events"]:
        add("  events (s from the first frame):")
        out.extend(f"    {e}" for e in capture["events"])
        if capture["events_omitted"]:
            add(f"    ... {capture['events_omitted']} more")
    if capture["lines"]:
        add("  frames (s from the first frame, COB-ID, service, decoded):")
        out.extend(f"    {line}" for line in capture["lines"])
    out.extend(f"  note: {n}" for n in capture["notes"])
    return out


# --- row windows (plot, export) -------------------------------------------------------------

def window_rows(data: TelemetryData, *, t0_s: float = 0.0, start_s: float | None = None,
                end_s: float | None = None, move: MoveSummary | None = None) -> slice:
    """The rows from ``start_s`` to ``end_s`` (seconds since ``t0_s``, inclusive), within
    ``move`` if given: a slice (the loop clock only grows within a run).
    """
    t = data.column("t_s")
    lo, hi = -math.inf, math.inf
    if move is not None:
        lo, hi = move.t_start_s, move.t_end_s
    if start_s is not None:
        lo = max(lo, t0_s + start_s)
    if end_s is not None:
        hi = min(hi, t0_s + end_s)
    first = int(np.searchsorted(t, lo, side="left"))
    last = int(np.searchsorted(t, hi, side="right"))
    if last <= first:
        raise InspectError(f"no telemetry rows in the window t = {lo - t0_s:g} .. {hi - t0_s:g} s "
                           f"(the telemetry covers {t[0] - t0_s:g} .. {t[-1] - t0_s:g} s)"
                           if len(t) else "the telemetry holds no rows")
    return slice(first, last)


def pick_move(summary: RunSummary, number: int) -> MoveSummary:
    """Move ``number`` of the run (as ``asmcd inspect`` lists them); InspectError if none."""
    for move in summary.moves:
        if move.number == number:
            return move
    count = len(summary.moves)
    raise InspectError(f"--move {number}: the run has {count} move(s)"
                       + (f" (0 .. {count - 1})" if count else ""))
