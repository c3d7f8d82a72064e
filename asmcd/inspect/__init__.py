"""Inspecting a run after the fact: ``asmcd inspect``, ``asmcd plot``, ``asmcd export``.

::

    paths (files, folders)  --sources.load_sources-->  Sources (logs read, telemetry indexed)
                            --sources.select_run--->   RunInputs (one run: records, files)
    summary.summarize(RunInputs)                  ->   RunSummary  (text or --json)
    plot.plot_run(RunInputs | TelemetryData, ...) ->   matplotlib Figure (optional extra)
    export.export_csv(TelemetryData, path, ...)   ->   CSV + a column sidecar
    can_capture.summarize_capture(path)           ->   CaptureSummary (CiA 301 / 408 decoded)

Modules: :mod:`~asmcd.inspect.logs` (structlog JSON files and journal exports),
:mod:`~asmcd.inspect.sources` (what each file is, which run it belongs to),
:mod:`~asmcd.inspect.summary` (the run's story), :mod:`~asmcd.inspect.plot`,
:mod:`~asmcd.inspect.export`, :mod:`~asmcd.inspect.can_capture`.
"""

from __future__ import annotations

from asmcd.inspect.errors import InspectError
from asmcd.inspect.logs import LogFile, LogFormatError, read_log
from asmcd.inspect.sources import RunInputs, Sources, load_sources, select_run
from asmcd.inspect.summary import (
    MoveFigures,
    MoveSummary,
    RunSummary,
    inspect_paths,
    load_telemetry,
    summarize,
)

__all__ = [
    "InspectError", "LogFile", "LogFormatError", "MoveFigures", "MoveSummary", "RunInputs",
    "RunSummary", "Sources", "inspect_paths", "load_sources", "load_telemetry", "read_log",
    "select_run", "summarize",
]
