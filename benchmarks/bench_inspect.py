"""How long ``asmcd inspect`` (and plot, export) take on one hour of 1 kHz telemetry.

Run from the repository root::

    PYTHONPATH=. /work/venv/bin/python benchmarks/bench_inspect.py [--rows 3600000]
        [--dir /tmp/asmcd-bench-inspect] [--keep]

It synthesises a run as the daemon leaves it: ``--rows`` telemetry rows (default one
hour at 1 kHz) of the ASMC controller's schema, written by the real
:class:`~asmcd.telemetry.TelemetryWriter` in 200-row blocks (one per 0.2 s flush)
into rotated 256 MiB files, and a JSON log with the matching ``program_start`` /
``move_done`` lines (programs of two 20 s moves with 5 s dwells, back and forth),
state changes and timing lines. Then it times, in this process:

1. ``asmcd inspect DIR`` (text) and ``asmcd inspect DIR --json``: the target is
   under 10 s for the hour;
2. ``asmcd plot DIR -o FILE.png`` (min/max envelope of 3.6 M points);
3. ``asmcd export DIR --csv FILE --start 0 --end 60`` (one minute: the CSV rate).

and checks that every move's telemetry figures agree with its ``move_done`` line.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import io
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from asmcd.axis import AxisState
from asmcd.cli import main
from asmcd.control import make_controller
from asmcd.inspect import inspect_paths
from asmcd.telemetry import Flag, TelemetryRing, TelemetrySchema, TelemetryWriter
from asmcd.telemetry.schema import STATE_CODES

PERIOD_S = 0.001
MOVE_S = 20.0
DWELL_S = 5.0
BLOCK_ROWS = 200
RUN = "bench-hour"


def synthesise(schema: TelemetrySchema, rows: int,
               seed: int = 1) -> tuple[np.ndarray, list[dict[str, Any]]]:
    """Rows of a run of back-and-forth programs, and the log lines the axis would write."""
    rng = np.random.default_rng(seed)
    k = np.arange(rows, dtype=np.float64)
    t = k * PERIOD_S
    data = np.zeros((rows, schema.width))
    col = {name: i for i, name in enumerate(schema.names)}
    data[:, col["t_s"]] = t
    data[:, col["tick"]] = k
    data[:, col["lateness_s"]] = np.abs(rng.normal(20e-6, 8e-6, rows))
    data[:, col["prev_exec_s"]] = np.abs(rng.normal(150e-6, 30e-6, rows))
    segment = 2.0 * (MOVE_S + DWELL_S) + 1.0  # two moves, then one second holding
    enable_s = 1.0
    phase = t - enable_s
    program = np.floor(phase / segment)
    within = phase - program * segment
    moving = (phase >= 0) & (within < 2.0 * (MOVE_S + DWELL_S))
    index = np.where(within < MOVE_S + DWELL_S, 0.0, 1.0)
    tau = np.clip(np.where(index == 0, within, within - MOVE_S - DWELL_S) / MOVE_S, 0.0, 1.0)
    cubic = 3.0 * tau**2 - 2.0 * tau**3  # eq. 10
    x_d = np.where(index == 0, 0.05 + 0.1 * cubic, 0.15 - 0.1 * cubic)
    x_d = np.where(phase < 0, 0.05, x_d)
    x = x_d + rng.normal(0.0, 20e-6, rows)
    state = np.full(rows, STATE_CODES[AxisState.HOLDING], dtype=np.float64)
    state[moving] = STATE_CODES[AxisState.MOVING]
    state[t < enable_s] = STATE_CODES[AxisState.DISABLED]
    data[:, col["state"]] = state
    data[:, col["flags"]] = float(Flag.ENCODER_OK | Flag.VALVE_ACTIVE)
    data[:, col["valve_state"]] = 5.0
    data[:, col["move_index"]] = np.where(phase < 0, -1.0, index)
    data[:, col["x_d_m"]] = x_d
    data[:, col["x_m"]] = x
    data[:, col["x_meas_m"]] = x
    data[:, col["sample_age_s"]] = 0.9e-3
    data[:, col["e_m"]] = x - x_d
    data[:, col["u"]] = np.clip(rng.normal(0.0, 0.02, rows), -1, 1)
    data[:, col["spool_actual"]] = data[:, col["u"]]
    for name in schema.names:
        if name.startswith("p_"):
            data[:, col[name]] = 1.0 + 0.1 * np.tanh(t / 600.0)
    # the program ends in the cycle its last move (with dwell) ends: that row is HOLDING
    ends = np.flatnonzero(moving[:-1] & ~moving[1:]) + 1
    state[ends] = STATE_CODES[AxisState.HOLDING]
    data[:, col["state"]] = state
    return data, _log_lines(data, col, moving, ends)


def _log_lines(data: np.ndarray, col: dict[str, int], moving: np.ndarray,
               program_ends: np.ndarray) -> list[dict[str, Any]]:
    t = data[:, col["t_s"]]
    e = data[:, col["e_m"]]
    index = data[:, col["move_index"]]
    lines: list[dict[str, Any]] = [{"event": "starting", "period_s": PERIOD_S, "controller": "asmc",
                                    "valve_node_id": 32}]
    starts = np.flatnonzero(moving & ~np.concatenate(([False], moving[:-1])))
    for s in starts:
        lines.append({"event": "program_start", "t_s": float(t[s]), "moves": 2,
                      "duration_s": 2.0 * (MOVE_S + DWELL_S)})
        end_candidates = program_ends[program_ends > s]
        if not end_candidates.size:
            break  # the run ends inside this program: no move_done lines yet
        stop = int(end_candidates[0]) + 1
        second = np.flatnonzero(index[s:stop] == 1.0)
        switch = int(s) + int(second[0])
        bounds: tuple[tuple[int, int], ...] = ((int(s), switch), (switch, stop))
        for i, (a, b) in enumerate(bounds):
            seg = e[a:b]
            lines.append({"event": "move_done", "t_s": float(t[b] if i == 0 else t[b - 1]),
                          "index": i, "to_m": 0.15 if i == 0 else 0.05, "completed": True,
                          "cycles": int(seg.size), "max_abs_error_m": float(np.abs(seg).max()),
                          "rms_error_m": float(np.sqrt(np.mean(seg * seg))),
                          "final_error_m": float(seg[-1])})
        lines.append({"event": "program_done", "t_s": float(t[stop - 1]),
                      "final_error_m": float(e[stop - 1])})
    lines.append({"event": "stopped", "cycles": len(t)})
    return lines


def write_run(directory: Path, rows: int) -> None:
    schema = TelemetrySchema.for_controller(make_controller("asmc", PERIOD_S))
    began = time.perf_counter()
    data, lines = synthesise(schema, rows)
    made_s = time.perf_counter() - began
    ring = TelemetryRing(schema, 4 * BLOCK_ROWS)
    writer = TelemetryWriter(ring, directory / "telemetry", run_id=RUN, fsync_interval_s=None,
                             max_files=64, header_extra={"period_s": PERIOD_S})
    began = time.perf_counter()
    for at in range(0, rows, BLOCK_ROWS):
        block = data[at:at + BLOCK_ROWS]
        head = ring.head  # a bulk producer: rows into their slots, then published
        ring.array[(head + np.arange(len(block))) % ring.slots] = block
        ring.head = head + len(block)
        writer.step()
    writer.close()
    written_s = time.perf_counter() - began
    start = dt.datetime(2024, 1, 31, 12, tzinfo=dt.UTC)
    with open(directory / "asmcd.log", "w") as log:
        for line in lines:
            stamp = start + dt.timedelta(seconds=float(line.get("t_s", 0.0)))
            log.write(json.dumps({**line, "level": "info", "logger": "asmcd",
                                  "timestamp": stamp.isoformat().replace("+00:00", "Z"),
                                  "run": RUN}) + "\n")
    size = sum(p.stat().st_size for p in (directory / "telemetry").glob("*.tlm"))
    print(f"synthesised {rows} rows x {schema.width} columns in {made_s:.1f} s, written in "
          f"{written_s:.1f} s ({size / 1e6:.0f} MB, "
          f"{len(list((directory / 'telemetry').glob('*.tlm')))} files); "
          f"{len(lines)} log lines")


def timed(argv: list[str]) -> float:
    began = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        code = main(argv)
    elapsed = time.perf_counter() - began
    if code != 0:
        raise SystemExit(f"asmcd {' '.join(argv)} exited {code}")
    return elapsed


def main_bench(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rows", type=int, default=3_600_000)
    parser.add_argument("--dir", type=Path, default=Path("/tmp/asmcd-bench-inspect"))
    parser.add_argument("--keep", action="store_true", help="keep the synthesised run")
    args = parser.parse_args(argv)
    shutil.rmtree(args.dir, ignore_errors=True)
    args.dir.mkdir(parents=True)
    try:
        write_run(args.dir, args.rows)
        target = str(args.dir)
        for label, command in (("inspect (text)", ["inspect", target]),
                               ("inspect --json", ["inspect", target, "--json"]),
                               ("plot", ["plot", target, "-o", str(args.dir / "run.png")]),
                               ("export 60 s to CSV", ["export", target, "--csv",
                                                       str(args.dir / "minute.csv"),
                                                       "--start", "0", "--end", "60"])):
            print(f"asmcd {label}: {timed(command):.2f} s")
        summary = inspect_paths([target])
        agree = sum(1 for m in summary.moves if m.agree)
        print(f"moves: {len(summary.moves)}, telemetry agrees with move_done on {agree}")
    finally:
        if not args.keep:
            shutil.rmtree(args.dir, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main_bench())
