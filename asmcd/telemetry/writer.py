"""The background writer: drains the ring into rotated, size-capped telemetry files.

Every ``flush_interval_s`` the writer thread takes all committed rows from the
:class:`~asmcd.telemetry.ring.TelemetryRing` and appends them to the current file as
one block (format: :mod:`asmcd.telemetry.fileformat`). It never raises into the loop
and never dies of an I/O error: ENOSPC, EIO, a permission problem, a removed file or
directory are counted, the last one kept (:meth:`TelemetryWriter.stats`) and
reported through ``on_report(event, fields)`` (the daemon logs it) -- once when a
failure streak starts or its cause changes, and once on recovery with the rows
lost. Rows that could not be written are counted as dropped, and the next block
written says how many are missing before it. The writer retries on every flush:
a failed write is cut back to the last whole block (``ftruncate``) so the file stays
readable; a file that cannot be cut back is abandoned and a new one opened.

Files are ``<directory>/telemetry-<run_id>-<index>.tlm``; a file is rotated before a
block would take it past ``max_file_bytes`` (a block is split if needed), and the
oldest ``*.tlm`` files in the directory beyond ``max_files`` are deleted -- the cap
holds across restarts. A file that is removed or renamed under the writer (the
operator, logrotate) is noticed at the next flush and a new file opened.

Signals: :meth:`TelemetryWriter.request_reopen` only sets a flag (safe in a signal
handler: SIGHUP); the writer thread closes the current file and opens a new one at
its next flush. :meth:`TelemetryWriter.close` (the SIGTERM path, after the loop
stopped) writes everything still in the ring, an end block and fsyncs.

Tests and the daemon's shutdown call :meth:`TelemetryWriter.flush` /
:meth:`TelemetryWriter.step` directly: both are synchronous and thread-safe.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import threading
import time
import traceback
import zlib
from collections import deque
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any, Protocol

from asmcd.errors import ConfigError
from asmcd.telemetry.fileformat import (
    BLOCK_HEADER_BYTES,
    FILE_STEM,
    FILE_SUFFIX,
    KIND_DATA,
    KIND_END,
    encode_block_header,
    encode_file_header,
    file_header,
    file_name,
)
from asmcd.telemetry.ring import FloatArray, RowBatch, TelemetryRing

Report = Callable[[str, dict[str, Any]], None]
"""``on_report(event, fields)``: called by whichever thread ran the writer's step (the
writer thread, or a caller of flush/close), after the writer released its lock; must
not block long."""

_RUN_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,99}\Z")


class TelemetryFile(Protocol):
    """The few file operations the writer needs (injectable to simulate faults)."""

    path: Path

    def write(self, data: bytes) -> int:
        """Write some of ``data``; return how many bytes (may be fewer), or raise OSError."""
        ...

    def truncate(self, size: int) -> None: ...

    def sync(self) -> None: ...

    def moved(self) -> bool:
        """The file is no longer at :attr:`path` (removed or renamed)."""
        ...

    def close(self) -> None: ...


Opener = Callable[[Path], TelemetryFile]
"""Create a new file at a path (exclusively: FileExistsError if it exists)."""


class OsFile:
    """A file descriptor opened with ``O_CREAT | O_EXCL``, written with ``os.write``."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o640)
        st = os.fstat(self._fd)
        self._identity = (st.st_dev, st.st_ino)

    def write(self, data: bytes) -> int:
        return os.write(self._fd, data)

    def truncate(self, size: int) -> None:
        os.ftruncate(self._fd, size)
        os.lseek(self._fd, size, os.SEEK_SET)

    def sync(self) -> None:
        os.fsync(self._fd)

    def moved(self) -> bool:
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            return True
        return (st.st_dev, st.st_ino) != self._identity

    def close(self) -> None:
        if self._fd >= 0:
            fd, self._fd = self._fd, -1
            os.close(fd)


def _write_all(file: TelemetryFile, data: bytes) -> None:
    """Write all of ``data``, going on after short writes (a filling disk writes some)."""
    offset = 0
    while offset < len(data):
        written = file.write(data[offset:] if offset else data)
        if written <= 0:
            raise OSError(errno.EIO, "write made no progress")
        offset += written


class TelemetryWriter:
    """Drain ``ring`` into files in ``directory``; see the module docstring."""

    def __init__(self, ring: TelemetryRing, directory: str | os.PathLike[str], *, run_id: str,
                 header_extra: Mapping[str, Any] | None = None,
                 max_file_bytes: int = 256 * 1024 * 1024, max_files: int = 8,
                 flush_interval_s: float = 0.2, fsync_interval_s: float | None = 5.0,
                 on_report: Report | None = None, opener: Opener = OsFile) -> None:
        if not _RUN_ID.match(run_id):
            raise ConfigError("telemetry.run_id",
                              f"must be 1-100 of [A-Za-z0-9._-], not starting with . or -: "
                              f"{run_id!r}")
        if isinstance(max_file_bytes, bool) or not isinstance(max_file_bytes, int) \
                or max_file_bytes < 4096:
            raise ConfigError("telemetry.max_file_bytes", f"must be an int >= 4096: "
                                                          f"{max_file_bytes!r}")
        if isinstance(max_files, bool) or not isinstance(max_files, int) or max_files < 1:
            raise ConfigError("telemetry.max_files", f"must be an int >= 1: {max_files!r}")
        if not flush_interval_s > 0.0:
            raise ConfigError("telemetry.flush_interval_s", f"must be > 0: {flush_interval_s!r}")
        if fsync_interval_s is not None and not fsync_interval_s >= 0.0:
            raise ConfigError("telemetry.fsync_interval_s",
                              f"must be >= 0 or None: {fsync_interval_s!r}")
        self.ring = ring
        self.directory = Path(directory)
        self.run_id = run_id
        self.header_extra = dict(header_extra or {})
        self.max_file_bytes = max_file_bytes
        self.max_files = max_files
        self.flush_interval_s = float(flush_interval_s)
        self.fsync_interval_s = fsync_interval_s
        self.on_report = on_report
        self._opener = opener
        self._lock = threading.Lock()
        self._reports: deque[tuple[str, dict[str, Any]]] = deque()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._reopen_requested = False
        self._closed = False
        self._directory_made = False
        self._file: TelemetryFile | None = None
        self._file_size = 0
        self._file_blocks = 0
        self._next_index = 0
        self._written_end = ring.next_row
        self._last_sync_s = time.monotonic()
        self._failing = False
        self._outage_rows = 0
        self._outage_errors = 0
        self._last_reported_error = ""
        # statistics (read by stats() from any thread)
        self.files_opened = 0
        self.rotations = 0
        self.files_deleted = 0
        self.files_lost = 0
        self.rows_written = 0
        self.rows_dropped_io = 0
        self.blocks_written = 0
        self.bytes_written = 0
        self.write_errors = 0
        self.last_error: str | None = None
        self.last_error_errno: int | None = None
        self.last_error_unix_s: float | None = None
        self.callback_errors = 0
        self.last_callback_error: str | None = None
        self.writer_bugs = 0

    # --- lifecycle ---------------------------------------------------------------------------

    def start(self) -> None:
        """Open the first file now (a failure is reported, not raised) and start the thread."""
        if self._thread is not None or self._closed:
            return
        with self._locked():
            if self._file is None:
                try:
                    self._open_locked()
                except OSError as err:
                    self._failure(err, "open", 0)
        self._thread = threading.Thread(target=self._run, name="asmcd-telemetry", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.flush_interval_s):
            try:
                self.step()
            except Exception as err:  # a bug must not end telemetry silently: count, report
                self.writer_bugs += 1
                self._report("telemetry_writer_error", error=repr(err),
                             traceback=traceback.format_exc())
                self._deliver_reports()

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        """Hold the writer's lock; deliver the reports queued meanwhile after releasing it.

        So ``on_report`` runs with no lock held and may call back into the writer.
        """
        self._lock.acquire()
        try:
            yield
        finally:
            self._lock.release()
            self._deliver_reports()

    def request_reopen(self) -> None:
        """Close the current file and open a new one at the next flush (signal-safe)."""
        self._reopen_requested = True

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop the thread, write every row still in the ring, an end block; fsync. Idempotent."""
        if self._closed:
            return
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
        with self._locked():
            if self._closed:
                return
            self._drain_locked()
            if self._file is not None:
                try:
                    self._close_file_locked(end_block=True)
                except OSError as err:
                    self._failure(err, "close", 0)
            self._closed = True

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def current_path(self) -> Path | None:
        file = self._file
        return file.path if file is not None else None

    # --- work --------------------------------------------------------------------------------

    def step(self) -> int:
        """One flush: reopen if asked, drain the ring into the current file; rows written."""
        with self._locked():
            if self._closed:
                return 0
            if self._reopen_requested:
                self._reopen_requested = False
                self._reopen_locked()
            return self._drain_locked()

    def flush(self, sync: bool = True) -> int:
        """Write everything committed so far and (``sync``) fsync it; rows written."""
        with self._locked():
            if self._closed:
                return 0
            written = self._drain_locked()
            if sync and self._file is not None:
                try:
                    self._file.sync()
                    self._last_sync_s = time.monotonic()
                except OSError as err:
                    self._failure(err, "fsync", 0)
            return written

    def reopen(self) -> None:
        """Write what is pending, close the current file and open a new one now."""
        with self._locked():
            if not self._closed:
                self._reopen_locked()

    def stats(self) -> dict[str, Any]:
        """Counters, the current file and the last error (for status and the logs)."""
        ring = self.ring
        return {
            "path": str(self.current_path) if self._file is not None else None,
            "rows_recorded": ring.head,
            "rows_written": self.rows_written,
            "rows_dropped": ring.dropped + self.rows_dropped_io,
            "rows_dropped_ring": ring.dropped,
            "rows_dropped_io": self.rows_dropped_io,
            "backlog_rows": ring.backlog,
            "blocks_written": self.blocks_written,
            "bytes_written": self.bytes_written,
            "files_opened": self.files_opened,
            "rotations": self.rotations,
            "files_deleted": self.files_deleted,
            "files_lost": self.files_lost,
            "write_errors": self.write_errors,
            "failing": self._failing,
            "last_error": self.last_error,
            "last_error_errno": self.last_error_errno,
            "last_error_unix_s": self.last_error_unix_s,
            "callback_errors": self.callback_errors,
            "writer_bugs": self.writer_bugs,
        }

    # --- internals (hold self._lock) ----------------------------------------------------------

    def _drain_locked(self) -> int:
        file = self._file
        if file is not None:
            try:
                moved = file.moved()
            except OSError as err:
                moved = False
                self._failure(err, "stat", 0)
            if moved:
                self.files_lost += 1
                self._report("telemetry_file_removed", path=str(file.path),
                             detail="the file was removed or renamed; its rows are gone with "
                                    "it; writing to a new file")
                self._abandon_file_locked()
        batch = self.ring.take()
        if batch.dropped_before:
            self._report("telemetry_rows_dropped", rows=batch.dropped_before,
                         total=self.ring.dropped,
                         reason="ring overrun: the writer fell behind the loop")
        written = self._write_batch_locked(batch)
        if (self.fsync_interval_s is not None and self._file is not None
                and time.monotonic() - self._last_sync_s >= self.fsync_interval_s):
            try:
                self._file.sync()
                self._last_sync_s = time.monotonic()
            except OSError as err:
                self._failure(err, "fsync", 0)
        return written

    def _write_batch_locked(self, batch: RowBatch) -> int:
        rows = batch.rows
        count = len(rows)
        if count == 0:
            return 0
        done = 0
        row_bytes = self.ring.schema.row_bytes
        try:
            while done < count:
                if self._file is None:
                    self._open_locked()
                room = (self.max_file_bytes - self._file_size - 2 * BLOCK_HEADER_BYTES) // row_bytes
                if room < 1 and self._file_blocks > 0:
                    self._rotate_locked()
                    continue
                take = min(count - done, max(room, 1))
                self._write_block_locked(KIND_DATA, batch.first_row + done, rows[done:done + take])
                done += take
        except OSError as err:
            lost = count - done
            self.rows_dropped_io += lost
            self._failure(err, "write", lost)
            return done
        self._success()
        return done

    def _write_block_locked(self, kind: int, first_row: int, rows: FloatArray | None) -> None:
        file = self._file
        assert file is not None
        payload = rows.tobytes() if rows is not None else b""
        count = len(rows) if rows is not None else 0
        head = encode_block_header(kind, first_row, first_row - self._written_end, count,
                                   zlib.crc32(payload), time.time_ns())
        data = head + payload
        try:
            _write_all(file, data)
        except OSError:
            try:
                file.truncate(self._file_size)
            except OSError as err:
                self._report("telemetry_file_abandoned", path=str(file.path),
                             error=_describe(err),
                             detail="a failed write could not be cut back; a new file follows")
                self._abandon_file_locked()
            raise
        self._file_size += len(data)
        self._file_blocks += 1
        self.blocks_written += 1
        self.bytes_written += len(data)
        if kind == KIND_DATA:
            self._written_end = first_row + count
            self.rows_written += count

    def _ensure_directory_locked(self) -> None:
        if not self._directory_made:
            self.directory.mkdir(parents=True, exist_ok=True)
            self._directory_made = True
        elif not self.directory.is_dir():
            self.directory.mkdir()  # the leaf only: a missing parent (unmounted) stays an error
            self._report("telemetry_directory_recreated", directory=str(self.directory))

    def _open_locked(self) -> None:
        self._ensure_directory_locked()
        index = self._next_index
        for _ in range(1000):
            path = self.directory / file_name(self.run_id, index)
            try:
                file = self._opener(path)
            except FileExistsError:
                index += 1
                continue
            break
        else:
            raise OSError(errno.EEXIST, "no free telemetry file name", str(path))
        header = encode_file_header(file_header(
            self.ring.schema, run_id=self.run_id, file_index=index, first_row=self._written_end,
            opened_unix_ns=time.time_ns(), opened_monotonic_ns=time.monotonic_ns(),
            extra={**self.header_extra, "flush_interval_s": self.flush_interval_s,
                   "max_file_bytes": self.max_file_bytes, "max_files": self.max_files,
                   "ring_capacity_rows": self.ring.capacity}))
        try:
            _write_all(file, header)
        except OSError:
            file.close()
            try:
                os.unlink(path)
            except OSError as err:
                self._report("telemetry_cleanup_failed", path=str(path), error=_describe(err))
            raise
        self._next_index = index + 1
        self._file = file
        self._file_size = len(header)
        self._file_blocks = 0
        self.files_opened += 1
        self._report("telemetry_file_opened", path=str(path), index=index,
                     first_row=self._written_end)
        self._prune_locked()

    def _close_file_locked(self, end_block: bool) -> None:
        file = self._file
        assert file is not None
        try:
            if end_block:
                self._write_block_locked(KIND_END, self._written_end, None)
            file.sync()
        finally:
            self._file = None
            file.close()

    def _abandon_file_locked(self) -> None:
        file = self._file
        self._file = None
        if file is not None:
            try:
                file.close()
            except OSError as err:
                self._failure(err, "close", 0)

    def _rotate_locked(self) -> None:
        old = self.current_path
        self._close_file_locked(end_block=True)
        self.rotations += 1
        self._open_locked()
        self._report("telemetry_rotated", old=str(old), new=str(self.current_path))

    def _reopen_locked(self) -> None:
        self._drain_locked()
        try:
            if self._file is not None:
                self._close_file_locked(end_block=True)
            self._open_locked()
        except OSError as err:
            self._failure(err, "reopen", 0)
        else:
            self._report("telemetry_reopened", path=str(self.current_path))

    def _prune_locked(self) -> None:
        current = self.current_path
        try:
            entries = []
            for path in self.directory.glob(f"{FILE_STEM}-*{FILE_SUFFIX}"):
                try:
                    entries.append((path.stat().st_mtime_ns, path.name, path))
                except FileNotFoundError:
                    continue
            entries.sort()
            excess = len(entries) - self.max_files
            for _, _, path in entries:
                if excess <= 0:
                    break
                if path == current:
                    continue
                path.unlink(missing_ok=True)
                self.files_deleted += 1
                excess -= 1
                self._report("telemetry_file_deleted", path=str(path),
                             reason=f"more than max_files = {self.max_files}")
        except OSError as err:
            self._report("telemetry_prune_failed", directory=str(self.directory),
                         error=_describe(err))

    # --- reporting ---------------------------------------------------------------------------

    def _failure(self, err: OSError, action: str, rows_lost: int) -> None:
        cause = _describe(err)
        message = f"{action}: {cause}"
        self.write_errors += 1
        self.last_error = message
        self.last_error_errno = err.errno
        self.last_error_unix_s = time.time()
        self._outage_rows += rows_lost
        self._outage_errors += 1
        if not self._failing or cause != self._last_reported_error:
            self._report("telemetry_write_failed", error=message, errno=err.errno,
                         path=str(self.current_path or self.directory), rows_lost=rows_lost,
                         detail="control goes on; rows are counted as dropped until a "
                                "write succeeds")
            self._last_reported_error = cause
        self._failing = True

    def _success(self) -> None:
        if self._failing:
            self._report("telemetry_recovered", path=str(self.current_path),
                         errors=self._outage_errors, rows_lost=self._outage_rows)
            self._failing = False
            self._outage_rows = 0
            self._outage_errors = 0
            self._last_reported_error = ""

    def _report(self, event: str, **fields: Any) -> None:
        if self.on_report is not None:
            self._reports.append((event, fields))

    def _deliver_reports(self) -> None:
        callback = self.on_report
        while self._reports:
            try:
                event, fields = self._reports.popleft()
            except IndexError:  # another thread delivered the last one
                return
            if callback is None:
                continue
            try:
                callback(event, fields)
            except Exception as err:  # the daemon's logger must not stop the writer: count it
                self.callback_errors += 1
                self.last_callback_error = repr(err)


def _describe(err: OSError) -> str:
    name = errno.errorcode.get(err.errno, "") if err.errno is not None else ""
    text = err.strerror or str(err)
    where = f" ({err.filename})" if err.filename else ""
    return f"{name} {text}{where}".strip()
