"""The background writer: faults never stop it, they are reported; rotation; signals."""

from __future__ import annotations

import errno
import os
import shutil
import signal
import threading
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
import pytest

from asmcd.errors import ConfigError
from asmcd.telemetry import (
    Column,
    OsFile,
    TelemetryFile,
    TelemetryRing,
    TelemetrySchema,
    TelemetryWriter,
    read_telemetry,
    read_telemetry_files,
    telemetry_files,
)

SCHEMA = TelemetrySchema([Column("row", "1", ""), Column("x_m", "m", "")])


def produce(ring: TelemetryRing, count: int) -> None:
    for _ in range(count):
        ring.append([float(ring.head), 1e-3 * ring.head])


class Events:
    """Collects the writer's reports."""

    def __init__(self) -> None:
        self.seen: list[tuple[str, dict[str, Any]]] = []

    def __call__(self, event: str, fields: dict[str, Any]) -> None:
        self.seen.append((event, fields))

    def named(self, event: str) -> list[dict[str, Any]]:
        return [fields for name, fields in self.seen if name == event]


class Disk:
    """A filesystem with a settable amount of free space (None: unlimited)."""

    def __init__(self) -> None:
        self.free_bytes: int | None = None

    def open(self, path: Path) -> TelemetryFile:
        return _DiskFile(self, path)


class _DiskFile:
    def __init__(self, disk: Disk, path: Path) -> None:
        self._disk = disk
        self._file = OsFile(path)
        self.path = path
        self.size = 0

    def write(self, data: bytes) -> int:
        free = self._disk.free_bytes
        if free is not None:
            if free <= 0:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self.path))
            data = data[:free]
            self._disk.free_bytes = free - len(data)
        written = self._file.write(data)
        self.size += written
        return written

    def truncate(self, size: int) -> None:
        if self._disk.free_bytes is not None:
            self._disk.free_bytes += self.size - size
        self._file.truncate(size)
        self.size = size

    def sync(self) -> None:
        self._file.sync()

    def moved(self) -> bool:
        return self._file.moved()

    def close(self) -> None:
        self._file.close()


def make_writer(ring: TelemetryRing, directory: Path, **options: Any) -> TelemetryWriter:
    options.setdefault("fsync_interval_s", None)
    return TelemetryWriter(ring, directory, run_id="test", **options)


def test_flushed_rows_are_on_disk_before_close_and_close_adds_the_end_block(
        tmp_path: Path) -> None:
    ring = TelemetryRing(SCHEMA, 100)
    writer = make_writer(ring, tmp_path)
    produce(ring, 30)
    assert writer.flush() == 30
    path = writer.current_path
    assert path is not None
    mid = read_telemetry(path)
    assert len(mid) == 30 and not mid.closed
    produce(ring, 5)
    writer.close()
    data = read_telemetry(path)
    assert len(data) == 35 and data.closed and data.notes == []
    assert writer.stats()["rows_written"] == 35


def test_a_full_disk_is_reported_the_ring_keeps_going_and_the_writer_recovers(
        tmp_path: Path) -> None:
    disk = Disk()
    events = Events()
    ring = TelemetryRing(SCHEMA, 1000)
    writer = make_writer(ring, tmp_path, opener=disk.open, on_report=events)
    produce(ring, 100)
    writer.step()
    disk.free_bytes = 100  # the next block gets 100 bytes in, then ENOSPC
    produce(ring, 50)
    assert writer.step() == 0
    produce(ring, 40)
    assert writer.step() == 0
    stats = writer.stats()
    assert stats["failing"] and stats["last_error_errno"] == errno.ENOSPC
    assert "ENOSPC" in stats["last_error"]
    assert stats["rows_dropped_io"] == 90 and stats["rows_recorded"] == 190
    failures = events.named("telemetry_write_failed")
    assert len(failures) == 1 and failures[0]["errno"] == errno.ENOSPC  # one report per streak
    path = writer.current_path
    assert path is not None
    during = read_telemetry(path)  # the torn block was cut back: still clean
    assert len(during) == 100 and during.notes[-1].startswith("no end block")
    disk.free_bytes = None
    produce(ring, 30)
    assert writer.step() == 30
    assert events.named("telemetry_recovered") == [
        {"path": str(path), "errors": 2, "rows_lost": 90}]
    writer.close()
    data = read_telemetry(path)
    np.testing.assert_array_equal(data.row_index, [*range(100), *range(190, 220)])
    assert data.dropped_rows == 90 and data.closed
    assert not writer.stats()["failing"]


def test_a_disk_full_at_file_creation_leaves_no_stub_and_is_retried(tmp_path: Path) -> None:
    disk = Disk()
    disk.free_bytes = 10
    events = Events()
    ring = TelemetryRing(SCHEMA, 100)
    writer = make_writer(ring, tmp_path, opener=disk.open, on_report=events)
    produce(ring, 10)
    writer.step()
    assert list(tmp_path.iterdir()) == []
    assert writer.stats()["rows_dropped_io"] == 10
    disk.free_bytes = None
    produce(ring, 10)
    writer.close()
    data = read_telemetry_files(telemetry_files(tmp_path))
    np.testing.assert_array_equal(data.row_index, np.arange(10, 20))
    assert data.dropped_rows == 10


def test_an_opener_refused_permission_is_reported_and_retried(tmp_path: Path) -> None:
    refuse = [True]

    def opener(path: Path) -> TelemetryFile:
        if refuse[0]:
            raise PermissionError(errno.EACCES, "Permission denied", str(path))
        return OsFile(path)

    events = Events()
    ring = TelemetryRing(SCHEMA, 100)
    writer = make_writer(ring, tmp_path, opener=opener, on_report=events, flush_interval_s=3600)
    writer.start()
    produce(ring, 3)
    writer.step()
    assert [f["errno"] for f in events.named("telemetry_write_failed")] == [errno.EACCES]
    refuse[0] = False
    produce(ring, 4)
    writer.close()
    assert len(events.named("telemetry_recovered")) == 1
    assert len(read_telemetry_files(telemetry_files(tmp_path))) == 4


def test_a_removed_file_is_noticed_and_a_new_one_opened(tmp_path: Path) -> None:
    events = Events()
    ring = TelemetryRing(SCHEMA, 100)
    writer = make_writer(ring, tmp_path, on_report=events)
    produce(ring, 10)
    writer.step()
    first = writer.current_path
    assert first is not None
    first.unlink()
    produce(ring, 10)
    writer.step()
    assert events.named("telemetry_file_removed") == [{"path": str(first), "detail": (
        "the file was removed or renamed; its rows are gone with it; writing to a new file")}]
    assert writer.current_path != first
    writer.close()
    data = read_telemetry_files(telemetry_files(tmp_path))
    np.testing.assert_array_equal(data.row_index, np.arange(10, 20))
    assert writer.stats()["files_lost"] == 1


def test_a_file_renamed_away_keeps_its_rows_and_a_new_file_takes_over(tmp_path: Path) -> None:
    ring = TelemetryRing(SCHEMA, 100)
    writer = make_writer(ring, tmp_path)
    produce(ring, 10)
    writer.step()
    first = writer.current_path
    assert first is not None
    moved = tmp_path / "old.tlm.1"
    first.rename(moved)  # logrotate's move, before its SIGHUP
    produce(ring, 7)
    writer.step()
    writer.close()
    assert len(read_telemetry(moved)) == 10
    assert writer.stats()["rows_written"] == 17
    data = read_telemetry_files(telemetry_files(tmp_path))
    np.testing.assert_array_equal(data.row_index, np.arange(10, 17))


def test_the_directory_removed_mid_run_is_recreated_and_writing_goes_on(tmp_path: Path) -> None:
    events = Events()
    directory = tmp_path / "telemetry"
    ring = TelemetryRing(SCHEMA, 100)
    writer = make_writer(ring, directory, on_report=events)
    produce(ring, 10)
    writer.step()
    shutil.rmtree(directory)
    produce(ring, 10)
    writer.step()
    assert events.named("telemetry_file_removed")
    assert events.named("telemetry_directory_recreated") == [{"directory": str(directory)}]
    writer.close()
    data = read_telemetry_files(telemetry_files(directory))
    np.testing.assert_array_equal(data.row_index, np.arange(10, 20))


def test_a_vanished_parent_directory_is_an_error_until_it_is_back(tmp_path: Path) -> None:
    events = Events()
    directory = tmp_path / "mnt" / "telemetry"
    ring = TelemetryRing(SCHEMA, 100)
    writer = make_writer(ring, directory, on_report=events)
    produce(ring, 10)
    writer.step()
    shutil.rmtree(tmp_path / "mnt")  # an unmounted volume: do not write into the mount point
    produce(ring, 10)
    assert writer.step() == 0
    assert writer.stats()["last_error_errno"] == errno.ENOENT
    assert not (tmp_path / "mnt").exists()
    directory.mkdir(parents=True)
    produce(ring, 5)
    assert writer.step() == 5
    assert writer.stats()["rows_dropped_io"] == 10
    writer.close()


def test_rotation_caps_file_size_and_count(tmp_path: Path) -> None:
    ring = TelemetryRing(SCHEMA, 2000)
    events = Events()
    writer = make_writer(ring, tmp_path, max_file_bytes=4096, max_files=3, on_report=events)
    for _ in range(12):
        produce(ring, 150)
        writer.step()
    writer.close()
    files = telemetry_files(tmp_path)
    assert len(files) == 3
    assert all(f.stat().st_size <= 4096 for f in files)
    stats = writer.stats()
    assert stats["rotations"] >= 10 and stats["files_deleted"] == stats["files_opened"] - 3
    data = read_telemetry_files(files)
    assert data.closed and data.dropped_rows == 0
    assert data.row_index[-1] == 12 * 150 - 1
    np.testing.assert_array_equal(np.diff(data.row_index), 1)  # the newest rows, no gap
    assert len(events.named("telemetry_file_deleted")) == stats["files_deleted"]


def test_the_file_count_cap_includes_earlier_runs(tmp_path: Path) -> None:
    for run in ("a", "b", "c"):
        ring = TelemetryRing(SCHEMA, 10)
        writer = TelemetryWriter(ring, tmp_path, run_id=run, max_files=2)
        produce(ring, 3)
        writer.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "telemetry-b-00000.tlm", "telemetry-c-00000.tlm"]


def test_reopen_closes_the_file_and_continues_in_a_new_one_without_a_gap(tmp_path: Path) -> None:
    ring = TelemetryRing(SCHEMA, 100)
    writer = make_writer(ring, tmp_path)
    produce(ring, 10)
    writer.step()
    first = writer.current_path
    produce(ring, 5)
    writer.request_reopen()
    writer.step()
    assert writer.current_path != first
    assert first is not None and read_telemetry(first).closed
    produce(ring, 5)
    writer.close()
    data = read_telemetry_files(telemetry_files(tmp_path))
    np.testing.assert_array_equal(data.row_index, np.arange(20))


def test_a_sighup_handler_may_request_the_reopen(tmp_path: Path) -> None:
    ring = TelemetryRing(SCHEMA, 100)
    writer = make_writer(ring, tmp_path)
    produce(ring, 3)
    writer.step()
    first = writer.current_path

    def on_hup(signum: int, frame: FrameType | None) -> None:
        writer.request_reopen()

    previous = signal.signal(signal.SIGHUP, on_hup)
    try:
        signal.raise_signal(signal.SIGHUP)
    finally:
        signal.signal(signal.SIGHUP, previous)
    writer.step()
    assert writer.current_path != first
    writer.close()


def test_close_writes_every_pending_row_even_if_the_thread_never_flushed(tmp_path: Path) -> None:
    ring = TelemetryRing(SCHEMA, 1000)
    writer = make_writer(ring, tmp_path, flush_interval_s=3600.0)
    writer.start()
    produce(ring, 500)
    writer.close()
    data = read_telemetry_files(telemetry_files(tmp_path))
    assert len(data) == 500 and data.closed
    assert writer.closed and writer.step() == 0


def test_the_thread_drains_the_ring_on_its_own(tmp_path: Path) -> None:
    written = threading.Event()

    class Watched(OsFile):
        def write(self, data: bytes) -> int:
            count = super().write(data)
            if data[:4] == b"TBLK":
                written.set()
            return count

    ring = TelemetryRing(SCHEMA, 1000)
    writer = make_writer(ring, tmp_path, flush_interval_s=0.005, opener=Watched)
    writer.start()
    produce(ring, 20)
    assert written.wait(10.0)
    assert writer.stats()["rows_written"] >= 1
    writer.close()


def test_a_bug_in_the_writer_thread_is_reported_and_the_thread_survives(tmp_path: Path) -> None:
    reported = threading.Event()
    calls = [0]

    def opener(path: Path) -> TelemetryFile:
        calls[0] += 1
        if calls[0] == 2:
            raise RuntimeError("boom")
        return OsFile(path)

    def on_report(event: str, fields: dict[str, Any]) -> None:
        if event == "telemetry_writer_error":
            reported.set()

    ring = TelemetryRing(SCHEMA, 100)
    writer = make_writer(ring, tmp_path, flush_interval_s=0.005, opener=opener,
                         on_report=on_report)
    writer.start()  # opens file 1
    writer.request_reopen()  # the thread's next step opens file 2: the opener raises
    assert reported.wait(10.0)
    assert writer.stats()["writer_bugs"] >= 1
    produce(ring, 5)
    writer.close()
    assert len(read_telemetry_files(telemetry_files(tmp_path))) == 5


def test_a_failing_report_callback_is_counted_not_fatal(tmp_path: Path) -> None:
    def on_report(event: str, fields: dict[str, Any]) -> None:
        raise ValueError("logger broken")

    ring = TelemetryRing(SCHEMA, 100)
    writer = make_writer(ring, tmp_path, on_report=on_report)
    produce(ring, 5)
    assert writer.step() == 5
    assert writer.stats()["callback_errors"] == 1  # the file-opened report
    writer.close()


def test_writer_settings_are_checked_naming_the_key(tmp_path: Path) -> None:
    ring = TelemetryRing(SCHEMA, 10)
    with pytest.raises(ConfigError, match=r"telemetry.run_id"):
        TelemetryWriter(ring, tmp_path, run_id="../etc")
    with pytest.raises(ConfigError, match=r"telemetry.max_file_bytes"):
        TelemetryWriter(ring, tmp_path, run_id="r", max_file_bytes=100)
    with pytest.raises(ConfigError, match=r"telemetry.max_files"):
        TelemetryWriter(ring, tmp_path, run_id="r", max_files=0)
    with pytest.raises(ConfigError, match=r"telemetry.flush_interval_s"):
        TelemetryWriter(ring, tmp_path, run_id="r", flush_interval_s=0.0)


def test_an_existing_file_name_is_skipped_not_overwritten(tmp_path: Path) -> None:
    taken = tmp_path / "telemetry-test-00000.tlm"
    taken.write_bytes(b"someone else's")
    ring = TelemetryRing(SCHEMA, 10)
    writer = make_writer(ring, tmp_path)
    produce(ring, 2)
    writer.close()
    assert taken.read_bytes() == b"someone else's"
    assert len(read_telemetry(tmp_path / "telemetry-test-00001.tlm")) == 2


def test_the_report_callback_may_call_back_into_the_writer(tmp_path: Path) -> None:
    ring = TelemetryRing(SCHEMA, 100)
    seen: list[int] = []

    def on_report(event: str, fields: dict[str, Any]) -> None:
        if event == "telemetry_file_opened":
            seen.append(writer.stats()["files_opened"])
            writer.flush(sync=False)  # the lock is free: no deadlock, no re-entry

    writer = make_writer(ring, tmp_path, on_report=on_report)
    produce(ring, 4)
    writer.step()
    produce(ring, 3)
    writer.reopen()
    writer.close()
    assert seen == [1, 2]
    assert len(read_telemetry_files(telemetry_files(tmp_path))) == 7
