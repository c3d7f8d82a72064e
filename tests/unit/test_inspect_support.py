"""Shared helpers for the inspection tests: synthetic runs written by the real writers.

:class:`RunBuilder` lays out a run cycle by cycle the way the axis records it (state,
move index, reference, position, error; the row that ends a program is HOLDING with
its error computed in that cycle) and writes it with the real
:class:`~asmcd.telemetry.TelemetryWriter`, plus the log lines the axis would have
written, as structlog JSON lines.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from asmcd.axis import AxisState
from asmcd.control import make_controller
from asmcd.telemetry import Flag, TelemetryRing, TelemetrySchema, TelemetryWriter
from asmcd.telemetry.schema import STATE_CODES

PERIOD_S = 0.01
RUN = "test-run"
MOVING = STATE_CODES[AxisState.MOVING]
HOLDING = STATE_CODES[AxisState.HOLDING]
DISABLED = STATE_CODES[AxisState.DISABLED]
FAULT = STATE_CODES[AxisState.FAULT]
OK_FLAGS = float(Flag.ENCODER_OK | Flag.VALVE_ACTIVE)


def asmc_schema() -> TelemetrySchema:
    return TelemetrySchema.for_controller(make_controller("asmc", PERIOD_S))


@dataclass
class RunBuilder:
    """Rows and log lines of a synthetic run (see the module docstring)."""

    schema: TelemetrySchema = field(default_factory=asmc_schema)
    seed: int = 1
    rows: list[np.ndarray] = field(default_factory=list)
    lines: list[dict[str, Any]] = field(default_factory=list)
    _position_m: float = 0.05

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)
        self.col = {name: i for i, name in enumerate(self.schema.names)}

    @property
    def cycles(self) -> int:
        return len(self.rows)

    @property
    def t_s(self) -> float:
        """Loop time of the next cycle."""
        return self.cycles * PERIOD_S

    def row(self, *, state: int, move_index: int, x_d_m: float, e_m: float | None = None,
            x_m: float | None = None, flags: float = OK_FLAGS, **values: float) -> np.ndarray:
        """Append one cycle; ``e_m`` defaults to ``x_m - x_d_m`` (computed this cycle)."""
        r = np.zeros(self.schema.width)
        c = self.col
        n = self.cycles
        x = x_m if x_m is not None else x_d_m + float(self.rng.normal(0.0, 2e-5))
        r[c["t_s"]] = n * PERIOD_S
        r[c["tick"]] = n
        r[c["lateness_s"]] = abs(float(self.rng.normal(5e-5, 2e-5)))
        r[c["prev_exec_s"]] = abs(float(self.rng.normal(2e-4, 5e-5)))
        r[c["state"]] = state
        r[c["flags"]] = flags
        r[c["valve_state"]] = 5
        r[c["move_index"]] = move_index
        r[c["x_d_m"]] = x_d_m
        r[c["x_m"]] = x
        r[c["x_meas_m"]] = x
        r[c["sample_age_s"]] = 0.9 * PERIOD_S
        r[c["e_m"]] = x - x_d_m if e_m is None else e_m
        r[c["u"]] = float(self.rng.normal(0.0, 0.01))
        r[c["spool_actual"]] = r[c["u"]]
        for name in self.schema.names:
            if name.startswith("p_"):
                r[c[name]] = 1.0 + 1e-3 * n
        for name, value in values.items():
            r[c[name]] = value
        self.rows.append(r)
        self._position_m = x
        return r

    def hold(self, cycles: int, state: int = HOLDING, move_index: int = -1) -> None:
        for _ in range(cycles):
            self.row(state=state, move_index=move_index, x_d_m=self._position_m)

    def log(self, event: str, **fields: Any) -> None:
        self.lines.append({"event": event, **fields})

    def program(self, targets_m: Sequence[float], cycles_per_move: int, *,
                end: str = "done", stop_after: int | None = None) -> list[dict[str, Any]]:
        """A program of moves; ``end``: "done", "fault" (following error, in the last
        cycle) or "abandon" (a supervisor trip or disable: the row is not counted).

        Returns the ``move_done`` lines it logged (the axis's accounting).
        """
        start_t = self.t_s
        self.log("program_start", t_s=start_t, moves=len(targets_m),
                 targets_m=list(targets_m), duration_s=len(targets_m) * cycles_per_move
                 * PERIOD_S)
        self.log("state", t_s=start_t, old="holding", new="moving")
        done: list[dict[str, Any]] = []
        start_m = self._position_m
        for index, target in enumerate(targets_m):
            errors: list[float] = []
            last_move = index == len(targets_m) - 1
            for k in range(cycles_per_move):
                if stop_after is not None and len(errors) >= stop_after and last_move:
                    break
                x_d = start_m + (target - start_m) * (k + 1) / cycles_per_move
                final_cycle = last_move and k == cycles_per_move - 1
                state = MOVING
                if final_cycle and end == "done":
                    state = HOLDING  # the program ends in this cycle, error counted
                if final_cycle and end == "fault":
                    state = FAULT
                r = self.row(state=state, move_index=index, x_d_m=x_d)
                errors.append(float(r[self.col["e_m"]]))
            e = np.asarray(errors)
            t_done = self.t_s - PERIOD_S if last_move else self.t_s
            if end == "abandon" and last_move:
                # the cycle that abandons: FAULT, stale error, not counted
                t_done = self.t_s
                self.row(state=FAULT, move_index=index, x_d_m=self._position_m,
                         e_m=float(e[-1]), x_m=self._position_m + 1e-4)
            line = {"t_s": t_done, "index": index, "to_m": target,
                    "completed": not (last_move and end != "done"), "cycles": len(e),
                    "max_abs_error_m": float(np.abs(e).max()),
                    "rms_error_m": float(np.sqrt(np.sum(e * e) / len(e))),
                    "final_error_m": float(e[-1])}
            self.log("move_done", **line)
            done.append(line)
            start_m = target
        if end == "done":
            self.log("program_done", t_s=self.t_s - PERIOD_S,
                     final_error_m=done[-1]["final_error_m"])
        else:
            self.log("fault", t_s=done[-1]["t_s"], code="following_error" if end == "fault"
                     else "encoder", reason="injected", position_m=self._position_m,
                     peak_following_error_m=max(d["max_abs_error_m"] for d in done))
            self.log("state", t_s=done[-1]["t_s"], old="moving", new="fault")
        return done

    def array(self) -> np.ndarray:
        return np.vstack(self.rows)

    def write_telemetry(self, directory: Path, *, run_id: str = RUN, block_rows: int = 50,
                        drop: Iterable[tuple[int, int]] = (), close: bool = True,
                        max_file_bytes: int = 256 * 1024 * 1024) -> list[Path]:
        """Write the rows in blocks; ``drop``: (first, count) row ranges the writer loses.

        A drop is a real ring overrun: ``count`` more rows than the ring holds are
        published before the writer's next step, so the file says what was lost.
        """
        data = self.array()
        drops = dict(drop)
        capacity = block_rows
        ring = TelemetryRing(self.schema, capacity)
        writer = TelemetryWriter(ring, directory, run_id=run_id, fsync_interval_s=None,
                                 max_file_bytes=max_file_bytes, max_files=64,
                                 header_extra={"period_s": PERIOD_S, "controller": "asmc",
                                               "valve_node_id": 32})
        at = 0
        while at < len(data):
            if at in drops:
                stop = min(at + drops[at] + capacity, len(data))
            else:
                later = [d for d in drops if d > at]
                stop = min(at + block_rows, len(data), *later)
            for values in data[at:stop]:
                ring.append(values)
            writer.step()
            at = stop
        if close:
            writer.close()
        else:
            writer.flush(sync=False)
        return sorted(directory.glob("*.tlm"))

    def write_log(self, path: Path, *, run_id: str = RUN, start_unix_s: float = 1.7e9,
                  extra_lines: Iterable[Mapping[str, Any]] = (), stopped: bool = True) -> Path:
        """The log as structlog JSON lines (``starting`` first, ``stopped`` last)."""
        lines = [{"event": "starting", "period_s": PERIOD_S, "controller": "asmc",
                  "valve_node_id": 32}, *self.lines, *extra_lines]
        if stopped:
            lines.append({"event": "stopped", "cycles": self.cycles})
        with open(path, "w", encoding="utf-8") as out:
            for n, line in enumerate(lines):
                out.write(json_line(line, run_id, start_unix_s + 0.01 * n) + "\n")
        return path


def json_line(fields: Mapping[str, Any], run_id: str, unix_s: float) -> str:
    """One structlog JSON line as :mod:`asmcd.logs` renders it."""
    import datetime as dt

    stamp = dt.datetime.fromtimestamp(unix_s, tz=dt.UTC).isoformat().replace("+00:00", "Z")
    level = fields.get("level") or ("error" if fields.get("event") == "fault" else "info")
    body = {k: v for k, v in fields.items() if k != "level"}
    return json.dumps({**body, "level": level, "logger": "asmcd", "timestamp": stamp,
                       "run": run_id})


def journal_entry(message: str, unix_s: float, unit: str = "asmcd.service") -> str:
    """One ``journalctl -o json`` line carrying ``message``."""
    return json.dumps({"__CURSOR": "s=1;i=1", "__REALTIME_TIMESTAMP": str(int(unix_s * 1e6)),
                       "_SYSTEMD_UNIT": unit, "PRIORITY": "6", "_PID": "1234",
                       "MESSAGE": message})
