"""The telemetry file format (``*.tlm``), and a tolerant, vectorised reader.

A file is self-describing: a fixed prefix, a JSON header, then blocks of raw rows.
All integers little-endian; offsets from the start of the file::

    0   8  magic            b"ASMCDTLM"
    8   4  version          u32, 1
    12  4  header_bytes     u32, length of the JSON header that follows
    16  .. header           UTF-8 JSON, space-padded so blocks start 8-byte aligned
    then blocks, each:
    +0  4  magic            b"TBLK"
    +4  4  kind             u32: 0 data, 1 end of file (the writer closed it cleanly)
    +8  8  first_row        u64: the row number of the block's first row (from 0 per run)
    +16 8  dropped_before   u64: rows lost right before this block (ring overrun or a
                            failed write): first_row - end of the previous block
    +24 4  rows             u32: rows in the payload (0 for an end block)
    +28 4  payload_crc32    u32: zlib.crc32 of the payload
    +32 8  written_unix_ns  i64: wall-clock time the block was written
    +40 4  reserved         u32, 0
    +44 4  header_crc32     u32: zlib.crc32 of the 44 bytes before it
    +48 .. payload          rows x columns float64 (<f8), row-major

The header holds the column names, units and descriptions (``columns``), the codes
of ``state``/``valve_state`` and the bits of ``flags`` (``codes``), ``dtype``,
``row_bytes``, this layout (``block``), ``run_id``, ``file_index`` (rotation count
within the run), ``opened_utc``/``opened_unix_ns``/``opened_monotonic_ns`` (to map
the loop clock's ``t_s`` to wall time on a CLOCK_MONOTONIC run) and ``extra`` (the
daemon's configuration summary).

A block goes out in one write call (continued after a short write), and the writer
cuts the file back to the last whole block after a failed write, so after a crash a
file reads up to its last flushed block; a file without an end block was not closed
cleanly.

Reading it with numpy alone (trusting the file; :func:`read_telemetry` checks CRCs)::

    import json, numpy as np
    raw = np.fromfile(path, dtype=np.uint8)
    n_header = int(raw[12:16].view("<u4")[0])
    header = json.loads(raw[16:16 + n_header].tobytes())
    width, pos, blocks = len(header["columns"]), 16 + n_header, []
    while pos + 48 <= raw.size:
        rows = int(raw[pos + 24:pos + 28].view("<u4")[0]); pos += 48
        blocks.append(raw[pos:pos + 8 * rows * width].view("<f8").reshape(-1, width))
        pos += 8 * rows * width
    data = np.concatenate(blocks)  # pandas.DataFrame(data, columns=[c["name"] for c in
                                   # header["columns"]])
"""

from __future__ import annotations

import datetime as dt
import json
import mmap
import os
import struct
import zlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from asmcd.errors import AsmcdError
from asmcd.telemetry.schema import DTYPE, TelemetryError, TelemetrySchema

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

FILE_MAGIC = b"ASMCDTLM"
FORMAT_VERSION = 1
FORMAT_NAME = "asmcd-telemetry"
FILE_PREFIX = struct.Struct("<8sII")
BLOCK_MAGIC = b"TBLK"
BLOCK_HEADER = struct.Struct("<4sIQQIIqII")
BLOCK_HEADER_BYTES = BLOCK_HEADER.size
BLOCK_FIELDS = ("magic", "kind", "first_row", "dropped_before", "rows", "payload_crc32",
                "written_unix_ns", "reserved", "header_crc32")
KIND_DATA = 0
KIND_END = 1
FILE_SUFFIX = ".tlm"
FILE_STEM = "telemetry"

assert BLOCK_HEADER_BYTES == 48 and FILE_PREFIX.size == 16


class TelemetryFormatError(AsmcdError):
    """A file is not an asmcd telemetry file (or not one this version can read)."""


class TelemetryTruncatedError(TelemetryFormatError):
    """A telemetry file ends before its header does: it holds no rows."""


def file_name(run_id: str, file_index: int) -> str:
    """``telemetry-<run_id>-<index, 5 digits>.tlm``."""
    return f"{FILE_STEM}-{run_id}-{file_index:05d}{FILE_SUFFIX}"


def file_header(schema: TelemetrySchema, *, run_id: str, file_index: int, first_row: int,
                opened_unix_ns: int, opened_monotonic_ns: int,
                extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The JSON header of one file (see the module docstring)."""
    opened = dt.datetime.fromtimestamp(opened_unix_ns / 1e9, tz=dt.UTC)
    return {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "byte_order": "little",
        **schema.as_json(),
        "row_bytes": schema.row_bytes,
        "block": {
            "magic": BLOCK_MAGIC.decode(),
            "header_bytes": BLOCK_HEADER_BYTES,
            "struct": BLOCK_HEADER.format,
            "fields": list(BLOCK_FIELDS),
            "kinds": {"data": KIND_DATA, "end": KIND_END},
            "payload": f"rows x {schema.width} columns {DTYPE}, row-major, "
                       "zlib.crc32 in payload_crc32",
        },
        "run_id": run_id,
        "file_index": file_index,
        "first_row": first_row,
        "opened_utc": opened.isoformat(timespec="microseconds"),
        "opened_unix_ns": opened_unix_ns,
        "opened_monotonic_ns": opened_monotonic_ns,
        "extra": dict(extra or {}),
    }


def encode_file_header(header: Mapping[str, Any]) -> bytes:
    """Prefix + JSON header, padded with spaces to a multiple of 8 bytes."""
    text = json.dumps(header, default=str, separators=(",", ":")).encode()
    text += b" " * (-(FILE_PREFIX.size + len(text)) % 8)
    return FILE_PREFIX.pack(FILE_MAGIC, FORMAT_VERSION, len(text)) + text


def encode_block_header(kind: int, first_row: int, dropped_before: int, rows: int,
                        payload_crc32: int, written_unix_ns: int) -> bytes:
    head = BLOCK_HEADER.pack(BLOCK_MAGIC, kind, first_row, dropped_before, rows, payload_crc32,
                             written_unix_ns, 0, 0)
    return head[:-4] + struct.pack("<I", zlib.crc32(head[:-4]))


# --- reading -----------------------------------------------------------------------------

@dataclass(slots=True)
class TelemetryData:
    """Rows read from one or more telemetry files.

    ``rows`` is ``(n, width)`` float64 in column-major (Fortran) order, so every
    column (:meth:`column`, :meth:`to_columns`) is a contiguous 1-D view; ``row_index``
    is the producer's row number of each row (a jump is a gap of dropped rows);
    ``notes`` says where reading stopped and why, and what was missing (empty for a
    clean, closed file).
    """

    header: dict[str, Any]
    schema: TelemetrySchema
    rows: FloatArray
    row_index: IntArray
    notes: list[str] = field(default_factory=list)
    blocks: int = 0
    dropped_rows: int = 0
    closed: bool = False
    """Every file read ended with its end block (clean close, nothing cut off)."""
    paths: tuple[Path, ...] = ()

    def __len__(self) -> int:
        return len(self.rows)

    @property
    def names(self) -> tuple[str, ...]:
        return self.schema.names

    def column(self, name: str) -> FloatArray:
        """One column as a 1-D view (no copy)."""
        return self.rows[:, self.schema.index(name)]

    def to_columns(self) -> dict[str, npt.NDArray[Any]]:
        """``{name: 1-D view}`` for every column, plus ``row`` (the row numbers).

        ``pandas.DataFrame(data.to_columns())`` builds a frame from it.
        """
        columns: dict[str, npt.NDArray[Any]] = {"row": self.row_index}
        for i, name in enumerate(self.schema.names):
            columns[name] = self.rows[:, i]
        return columns


@dataclass(slots=True)
class _Scan:
    source: _Mapped
    path: Path
    header: dict[str, Any]
    schema: TelemetrySchema
    payloads: list[tuple[int, int, int]]
    """(byte offset, first row, rows) of each intact data block."""
    notes: list[str]
    closed: bool
    dropped: int


def _fail(path: Path, reason: str) -> TelemetryFormatError:
    return TelemetryFormatError(f"{path}: not an asmcd telemetry file: {reason}")


def _scan(source: _Mapped, verify_crc: bool) -> _Scan:
    path, mm, size = source.path, source.data, source.size
    prefix = FILE_PREFIX.size
    if size < prefix:
        if FILE_MAGIC.startswith(bytes(mm[:min(size, 8)])):
            raise TelemetryTruncatedError(
                f"{path}: file ends inside its prefix ({size} of {prefix} bytes): no rows")
        raise _fail(path, f"bad magic {bytes(mm[:8])!r}")
    magic, version, header_bytes = FILE_PREFIX.unpack_from(mm, 0)
    if magic != FILE_MAGIC:
        raise _fail(path, f"bad magic {magic!r}")
    if version != FORMAT_VERSION:
        raise TelemetryFormatError(f"{path}: telemetry format version {version} is not "
                                   f"supported (this reader: {FORMAT_VERSION})")
    pos = prefix + header_bytes
    if pos > size:
        raise TelemetryTruncatedError(f"{path}: file ends inside its header "
                                      f"({size - prefix} of {header_bytes} bytes): no rows")
    try:
        header = json.loads(bytes(mm[prefix:pos]))
        if not isinstance(header, dict) or header.get("format") != FORMAT_NAME:
            raise ValueError("not a telemetry header")
        schema = TelemetrySchema.from_json(header)
    except (ValueError, TelemetryError) as err:
        raise _fail(path, f"unreadable header ({err})") from err
    row_bytes = schema.row_bytes
    notes: list[str] = []
    payloads: list[tuple[int, int, int]] = []
    closed = False
    damaged = False
    dropped = 0
    gaps = 0
    first_gap = ""
    index = 0
    previous_end: int | None = None
    block_bytes = BLOCK_HEADER_BYTES
    crc = zlib.crc32
    view = memoryview(mm)
    try:
        while pos < size:
            where = f"block {index} at byte {pos}"
            damaged = True
            if size - pos < block_bytes:
                notes.append(f"{where}: file ends inside the block header "
                             f"({size - pos} of {block_bytes} bytes)")
                break
            (b_magic, kind, first_row, dropped_before, rows, payload_crc, _written, _reserved,
             header_crc) = BLOCK_HEADER.unpack_from(mm, pos)
            if b_magic != BLOCK_MAGIC or crc(view[pos:pos + block_bytes - 4]) != header_crc:
                notes.append(f"{where}: damaged block header (bad magic or CRC); "
                             f"{size - pos} bytes from here not read")
                break
            payload_bytes = rows * row_bytes
            start = pos + block_bytes
            if start + payload_bytes > size:
                notes.append(f"{where}: file ends mid-block ({size - start} of "
                             f"{payload_bytes} payload bytes), {rows} rows skipped")
                break
            if verify_crc and crc(view[start:start + payload_bytes]) != payload_crc:
                notes.append(f"{where}: payload CRC mismatch, {rows} rows skipped; "
                             f"{size - start - payload_bytes} bytes after it not read")
                break
            damaged = False
            if kind == KIND_END:
                closed = True
                if start < size:
                    notes.append(f"{where}: {size - start} bytes after the end block ignored")
                break
            if kind == KIND_DATA:
                if previous_end is not None and first_row != previous_end + dropped_before:
                    notes.append(f"{where}: row numbers jump from {previous_end} to "
                                 f"{first_row} but the block says {dropped_before} dropped")
                if dropped_before:
                    gaps += 1
                    dropped += dropped_before
                    if not first_gap:
                        first_gap = f"{where} (row {first_row})"
                payloads.append((start, first_row, rows))
                previous_end = first_row + rows
            else:
                notes.append(f"{where}: unknown block kind {kind}, {rows} rows skipped")
            pos = start + payload_bytes
            index += 1
    finally:
        view.release()
    if dropped:
        notes.append(f"{dropped} rows were dropped by the writer (ring overrun or failed "
                     f"writes) in {gaps} gap(s), the first before {first_gap}")
    if not closed and not damaged:
        notes.append(f"no end block after {index} block(s): the writer did not close this "
                     "file (crash, or still being written)")
    return _Scan(source, path, header, schema, payloads, notes, closed, dropped)


def _fill(out: FloatArray, index_out: IntArray, at: int, mm: mmap.mmap | bytes,
          payloads: Sequence[tuple[int, int, int]], width: int) -> int:
    for start, first_row, rows in payloads:
        if rows:
            block = np.frombuffer(mm, dtype=DTYPE, count=rows * width, offset=start)
            out[at:at + rows] = block.reshape(rows, width)
            del block
            index_out[at:at + rows] = np.arange(first_row, first_row + rows, dtype=np.int64)
        at += rows
    return at


class _Mapped:
    """A read-only mapping of a whole file (``bytes`` for an empty one)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            with open(path, "rb") as handle:
                self.size = os.fstat(handle.fileno()).st_size
                self.data: mmap.mmap | bytes = (
                    mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ) if self.size else b"")
        except OSError as err:
            raise TelemetryFormatError(f"{path}: cannot read: {err.strerror or err}") from err

    def close(self) -> None:
        if isinstance(self.data, mmap.mmap):
            self.data.close()


def read_telemetry(path: str | os.PathLike[str], *, verify_crc: bool = True) -> TelemetryData:
    """Read one file up to its first damaged or incomplete block (noted, never raised).

    Raises :class:`TelemetryFormatError` for a file that is not a telemetry file
    (``bad magic``), and :class:`TelemetryTruncatedError` for one cut inside its header.
    """
    return read_telemetry_files([path], verify_crc=verify_crc, skip_truncated=False)


def read_telemetry_files(paths: Iterable[str | os.PathLike[str]], *, verify_crc: bool = True,
                         skip_truncated: bool = True) -> TelemetryData:
    """Read rotated files in the given order into one array (see :func:`telemetry_files`).

    Every file must have the same columns. A file cut inside its header (a crash
    right after it was created) holds no rows: it is skipped with a note unless
    ``skip_truncated`` is False. Notes name the file they are about.
    """
    mapped: list[_Mapped] = []
    scans: list[_Scan] = []
    notes: list[str] = []
    try:
        for raw_path in paths:
            m = _Mapped(Path(raw_path))
            mapped.append(m)
            try:
                scan = _scan(m, verify_crc)
            except TelemetryTruncatedError as err:
                if not skip_truncated:
                    raise
                notes.append(f"skipped: {err}")
                continue
            if scans and scan.schema != scans[0].schema:
                raise TelemetryFormatError(
                    f"{m.path}: its columns differ from {scans[0].path}'s; read them apart")
            scans.append(scan)
        if not scans:
            raise TelemetryFormatError("no readable telemetry file among: "
                                       + ", ".join(str(m.path) for m in mapped))
        several = len(scans) > 1 or len(mapped) > 1
        previous: _Scan | None = None
        previous_end: int | None = None
        for scan in scans:
            name = scan.path.name
            if previous is not None and scan.header.get("run_id") != previous.header.get("run_id"):
                notes.append(f"{name}: run {scan.header.get('run_id')!r} follows run "
                             f"{previous.header.get('run_id')!r}: row numbers restart")
                previous_end = None
            if scan.payloads and previous_end is not None and scan.payloads[0][1] < previous_end:
                notes.append(f"{name}: starts at row {scan.payloads[0][1]}, before the end of "
                             f"the previous file (row {previous_end}): files out of order?")
            notes.extend(f"{name}: {note}" if several else note for note in scan.notes)
            if scan.payloads:
                _, first, rows = scan.payloads[-1]
                previous_end = first + rows
            previous = scan
        total = sum(rows for scan in scans for _, _, rows in scan.payloads)
        width = scans[0].schema.width
        # column-major: each column contiguous, as summaries, plots and pandas use them
        out: FloatArray = np.empty((total, width), dtype=DTYPE, order="F")
        index_out: IntArray = np.empty(total, dtype=np.int64)
        at = 0
        for scan in scans:
            at = _fill(out, index_out, at, scan.source.data, scan.payloads, width)
    finally:
        for m in mapped:
            m.close()
    return TelemetryData(
        header=scans[0].header, schema=scans[0].schema, rows=out, row_index=index_out,
        notes=notes, blocks=sum(len(s.payloads) for s in scans),
        dropped_rows=sum(s.dropped for s in scans), closed=all(s.closed for s in scans),
        paths=tuple(s.path for s in scans))


def read_header(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Only the JSON header of a file (cheap: reads the prefix and the header)."""
    path = Path(path)
    try:
        with open(path, "rb") as handle:
            prefix = handle.read(FILE_PREFIX.size)
            if len(prefix) < FILE_PREFIX.size:
                if FILE_MAGIC.startswith(prefix[:8]):
                    raise TelemetryTruncatedError(f"{path}: file ends inside its prefix")
                raise _fail(path, f"bad magic {prefix[:8]!r}")
            magic, version, header_bytes = FILE_PREFIX.unpack(prefix)
            if magic != FILE_MAGIC:
                raise _fail(path, f"bad magic {magic!r}")
            if version != FORMAT_VERSION:
                raise TelemetryFormatError(f"{path}: format version {version} not supported")
            text = handle.read(header_bytes)
    except OSError as err:
        raise TelemetryFormatError(f"{path}: cannot read: {err.strerror or err}") from err
    if len(text) < header_bytes:
        raise TelemetryTruncatedError(f"{path}: file ends inside its header")
    try:
        header = json.loads(text)
    except ValueError as err:
        raise _fail(path, f"unreadable header ({err})") from err
    if not isinstance(header, dict):
        raise _fail(path, "header is not a JSON object")
    return header


def telemetry_files(directory: str | os.PathLike[str], run_id: str | None = None) -> list[Path]:
    """The ``*.tlm`` files in ``directory`` (of ``run_id`` if given), oldest first.

    Ordered by the time each file was opened and its rotation index, both from its
    header; a file whose header cannot be read sorts by its modification time.
    """
    keyed: list[tuple[int, int, str, Path]] = []
    for path in Path(directory).glob(f"*{FILE_SUFFIX}"):
        try:
            header = read_header(path)
            opened_ns = int(header.get("opened_unix_ns", 0))
            index = int(header.get("file_index", 0))
            file_run = header.get("run_id")
        except (TelemetryFormatError, TypeError, ValueError):
            try:
                opened_ns = path.stat().st_mtime_ns
            except OSError:
                continue
            index, file_run = 0, None
        if run_id is not None and file_run != run_id:
            continue
        keyed.append((opened_ns, index, path.name, path))
    keyed.sort()
    return [path for *_, path in keyed]
