"""Per-cycle telemetry: a lock-free ring on the loop thread, a background file writer.

::

    loop thread   CycleRecorder.record(tick, cycle) -> TelemetryRing   (pack_into, no I/O)
    writer thread TelemetryWriter: every flush_interval_s, ring -> one block in a file
    anyone        read_telemetry(path) / read_telemetry_files(paths) -> TelemetryData

Modules: :mod:`~asmcd.telemetry.schema` (columns, units, codes),
:mod:`~asmcd.telemetry.ring` (SPSC ring, drop counting, memory-ordering argument),
:mod:`~asmcd.telemetry.recorder` (the loop side), :mod:`~asmcd.telemetry.writer`
(rotation, size cap, fault handling, signals), :mod:`~asmcd.telemetry.fileformat`
(the documented file layout, a pure-numpy reader recipe, the tolerant reader).

:class:`Telemetry` bundles the three for one daemon run::

    telemetry = Telemetry(controller, "/var/lib/asmcd/telemetry", run_id=make_run_id(),
                          period_s=0.001, header_extra=config.summary(), on_report=log_it)
    daemon.cycle.recorder = telemetry.recorder
    telemetry.start()                  # opens the first file, starts the writer thread
    ...                                # SIGHUP handler: telemetry.request_reopen()
    telemetry.close()                  # after the loop stopped (SIGTERM): flush, fsync
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from asmcd.errors import ConfigError
from asmcd.telemetry.fileformat import (
    TelemetryData,
    TelemetryFormatError,
    TelemetryTruncatedError,
    read_header,
    read_telemetry,
    read_telemetry_files,
    telemetry_files,
)
from asmcd.telemetry.recorder import CycleRecorder
from asmcd.telemetry.ring import RowBatch, TelemetryRing
from asmcd.telemetry.schema import (
    BASE_COLUMNS,
    STATE_CODES,
    VALVE_STATE_CODES,
    Column,
    Flag,
    TelemetryError,
    TelemetrySchema,
)
from asmcd.telemetry.writer import Opener, OsFile, Report, TelemetryFile, TelemetryWriter

if TYPE_CHECKING:
    from asmcd.config import TelemetrySettings
    from asmcd.control import Controller

__all__ = [
    "BASE_COLUMNS", "STATE_CODES", "VALVE_STATE_CODES", "Column", "CycleRecorder", "Flag",
    "Opener", "OsFile", "Report", "RowBatch", "Telemetry", "TelemetryData", "TelemetryError",
    "TelemetryFile", "TelemetryFormatError", "TelemetryRing", "TelemetrySchema",
    "TelemetryTruncatedError", "TelemetryWriter", "make_run_id", "read_header",
    "read_telemetry", "read_telemetry_files", "telemetry_files",
]


def make_run_id(unix_s: float | None = None, pid: int | None = None) -> str:
    """``20240131T120000Z-1234``: UTC start time and process id (sortable, file-name safe)."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(time.time() if unix_s is None
                                                        else unix_s))
    return f"{stamp}-{os.getpid() if pid is None else pid}"


class Telemetry:
    """The ring, the recorder and the writer of one run (see the package docstring).

    The ring holds ``capacity_s`` of rows at ``period_s``: that is how long the writer
    may stall (a slow disk, an fsync) before rows are dropped (and counted).
    """

    def __init__(self, controller: Controller, directory: str | os.PathLike[str], *,
                 run_id: str, period_s: float, header_extra: Mapping[str, Any] | None = None,
                 capacity_s: float = 10.0, max_file_bytes: int = 256 * 1024 * 1024,
                 max_files: int = 8, flush_interval_s: float = 0.2,
                 fsync_interval_s: float | None = 5.0, on_report: Report | None = None,
                 opener: Opener = OsFile) -> None:
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ConfigError("loop.period_s", f"must be finite and > 0: {period_s!r}")
        if not (math.isfinite(capacity_s) and capacity_s >= 2.0 * flush_interval_s):
            raise ConfigError("telemetry.capacity_s",
                              f"must be >= 2 flush intervals ({2.0 * flush_interval_s:g} s): "
                              f"{capacity_s!r}")
        self.schema = TelemetrySchema.for_controller(controller)
        self.ring = TelemetryRing(self.schema, max(2, math.ceil(capacity_s / period_s)))
        self.recorder = CycleRecorder(self.ring, controller)
        self.writer = TelemetryWriter(
            self.ring, directory, run_id=run_id,
            header_extra={"period_s": period_s, **(header_extra or {})},
            max_file_bytes=max_file_bytes, max_files=max_files,
            flush_interval_s=flush_interval_s, fsync_interval_s=fsync_interval_s,
            on_report=on_report, opener=opener)

    @classmethod
    def from_settings(cls, settings: TelemetrySettings, controller: Controller, *,
                      run_id: str, period_s: float, header_extra: Mapping[str, Any] | None = None,
                      on_report: Report | None = None) -> Telemetry | None:
        """From the ``[telemetry]`` table; None when it names no directory (telemetry off)."""
        if settings.directory is None:
            return None
        return cls(controller, settings.directory, run_id=run_id, period_s=period_s,
                   header_extra=header_extra, max_file_bytes=settings.max_file_bytes,
                   max_files=settings.max_files, on_report=on_report)

    def start(self) -> None:
        self.writer.start()

    def request_reopen(self) -> None:
        """SIGHUP: a new file at the next flush (only sets a flag: signal-safe)."""
        self.writer.request_reopen()

    def flush(self) -> int:
        return self.writer.flush()

    def close(self) -> None:
        """Write every pending row, an end block, fsync, stop the thread (idempotent)."""
        self.writer.close()

    def stats(self) -> dict[str, Any]:
        return self.writer.stats()
