"""``asmcd inspect``, ``asmcd plot``, ``asmcd export``: a run after the fact.

All three take the same inputs: logs (the daemon's JSON log file, ``journalctl -u
asmcd -o json`` or ``-o cat`` exports), telemetry files (``*.tlm``), CAN captures
(``.blf``, ``.asc``, candump ``.log``) and folders holding them, in any mix; ``--run
ID`` picks one run out of inputs holding several (default: the latest). See
:mod:`asmcd.inspect`.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from asmcd.cli.common import dumps, finite_float


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0: {text!r}")
    return value


def _inputs(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("paths", nargs="+", type=Path, metavar="PATH",
                        help="log file, journal export, *.tlm, CAN capture, or a folder")
    parser.add_argument("--run", metavar="ID",
                        help="the run to show (an id or a unique part of one; default: latest)")


def _window(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--move", type=_non_negative_int, metavar="N",
                        help="only move N (numbered as 'asmcd inspect' lists them)")
    parser.add_argument("--start", type=finite_float, metavar="S",
                        help="from S seconds after the run's first cycle")
    parser.add_argument("--end", type=finite_float, metavar="S",
                        help="up to S seconds after the run's first cycle")


def add_inspect_parsers(subparsers: Any) -> None:
    inspect = subparsers.add_parser(
        "inspect", help="a run's story from its logs, telemetry and CAN captures",
        description="How well did it track, and did anything go wrong? Start and end, "
                    "configuration, each move's max / RMS / final error, states, faults, "
                    "loop timing, adaptive estimates, encoder and CAN statistics.")
    _inputs(inspect)
    inspect.add_argument("--json", action="store_true", help="print one JSON object")
    inspect.add_argument("--node-id", type=int, metavar="N",
                         help="the valve's CANopen node id for decoding captures "
                              "(default: from the run's configuration, else guessed)")
    inspect.add_argument("--frames", type=_non_negative_int, default=0, metavar="N",
                         help="also print the first N decoded frames of each capture")
    inspect.set_defaults(handler=_inspect)

    plot = subparsers.add_parser(
        "plot", help="reference, position, error, valve, estimates and lateness in one figure",
        description="Figures like the paper's 5-10 from a run's telemetry (needs matplotlib: "
                    "pip install 'asmcd[plot]').")
    _inputs(plot)
    plot.add_argument("-o", "--output", type=Path, required=True, metavar="FILE",
                      help="image to write (.png, .svg, .pdf)")
    _window(plot)
    plot.add_argument("--dpi", type=int, default=110)
    plot.set_defaults(handler=_plot)

    export = subparsers.add_parser(
        "export", help="telemetry to CSV (pandas, spreadsheets)",
        description="One row per cycle, one named column per telemetry column; units and "
                    "codes in FILE.columns.csv.")
    _inputs(export)
    export.add_argument("--csv", type=Path, required=True, metavar="FILE",
                        help="CSV file to write (.csv, or .csv.gz compressed)")
    _window(export)
    export.add_argument("--columns", metavar="A,B,...",
                        help="only these columns, in this order (e.g. t_s,x_d_m,x_m,e_m)")
    export.add_argument("--every", type=int, default=1, metavar="N", help="every N-th row")
    export.add_argument("--units-row", action="store_true",
                        help="a second header row with the units (spreadsheets)")
    export.set_defaults(handler=_export)


def _inspect(args: argparse.Namespace) -> int:
    from asmcd.inspect.summary import inspect_paths, render_text

    summary = inspect_paths(args.paths, run=args.run, node_id=args.node_id, frames=args.frames)
    print(dumps(summary.as_json()) if args.json else render_text(summary))
    return 0


def _telemetry_window(args: argparse.Namespace) -> tuple[Any, Any, slice]:
    from asmcd.inspect.errors import InspectError
    from asmcd.inspect.sources import load_sources, select_run
    from asmcd.inspect.summary import load_telemetry, pick_move, summarize, window_rows

    inputs = select_run(load_sources(args.paths), args.run)
    data = load_telemetry(inputs)
    if data is None or not len(data):
        raise InspectError(f"run {inputs.run or '?'}: no telemetry rows among the inputs; "
                           f"asmcd {args.command} needs the run's *.tlm files")
    summary = summarize(inputs, data=data)
    move = pick_move(summary, args.move) if args.move is not None else None
    rows = window_rows(data, t0_s=summary.t0_s, start_s=args.start, end_s=args.end, move=move)
    return summary, data, rows


def _plot(args: argparse.Namespace) -> int:
    from asmcd.inspect.plot import plot_run, save_figure

    summary, data, rows = _telemetry_window(args)
    what = f"move {args.move}" if args.move is not None else "run"
    title = (f"run {summary.run}, {what}: {summary.config.get('controller', '?')} at "
             f"{(summary.period_s or 0.0) * 1e3:g} ms")
    fig = plot_run(data, rows=rows, t0_s=summary.t0_s, moves=summary.moves,
                   faults=summary.faults, title=title)
    path = save_figure(fig, args.output, dpi=args.dpi)
    print(f"{path}: {rows.stop - rows.start} rows plotted, {path.stat().st_size} bytes")
    return 0


def _export(args: argparse.Namespace) -> int:
    from asmcd.inspect.export import export_csv

    _, data, rows = _telemetry_window(args)
    columns = [c.strip() for c in args.columns.split(",") if c.strip()] if args.columns \
        else None
    result = export_csv(data, args.csv, columns=columns, rows=rows, every=args.every,
                        units_row=args.units_row)
    print(f"{result.path}: {result.rows} rows x {len(result.columns)} columns; units and "
          f"codes in {result.columns_path}")
    return 0
