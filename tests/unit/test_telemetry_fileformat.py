"""The telemetry file format and its reader: round trip, crash tolerance, damage, recipe."""

from __future__ import annotations

import json
import re
import struct
from pathlib import Path

import numpy as np
import pytest

from asmcd.errors import AsmcdError
from asmcd.telemetry import (
    Column,
    TelemetryFormatError,
    TelemetryRing,
    TelemetrySchema,
    TelemetryTruncatedError,
    TelemetryWriter,
    read_header,
    read_telemetry,
    read_telemetry_files,
    telemetry_files,
)
from asmcd.telemetry import fileformat as ff

SCHEMA = TelemetrySchema([Column("t_s", "s", "time"), Column("x_m", "m", "position"),
                          Column("flags", "bits", "flags")])
BLOCK_ROWS = (4, 5, 6)


def value(i: int) -> list[float]:
    return [i * 0.001, 0.5 + 1e-6 * i, float(i % 4)]


def write_file(directory: Path, blocks: tuple[int, ...] = BLOCK_ROWS, *, close: bool = True,
               run_id: str = "run") -> tuple[Path, np.ndarray]:
    """A file with one block per entry of ``blocks`` (rows each); the rows written."""
    ring = TelemetryRing(SCHEMA, 64)
    writer = TelemetryWriter(ring, directory, run_id=run_id, fsync_interval_s=None)
    written: list[list[float]] = []
    for count in blocks:
        for _ in range(count):
            written.append(value(ring.head))
            ring.append(written[-1])
        writer.step()
    path = writer.current_path
    assert path is not None
    if close:
        writer.close()
    return path, np.array(written)


def layout(path: Path, blocks: tuple[int, ...]) -> tuple[int, list[tuple[int, int]]]:
    """Header end and (block start, block end) byte offsets of the file's data blocks."""
    raw = path.read_bytes()
    header_end = 16 + struct.unpack_from("<I", raw, 12)[0]
    spans = []
    pos = header_end
    for rows in blocks:
        end = pos + ff.BLOCK_HEADER_BYTES + rows * SCHEMA.row_bytes
        spans.append((pos, end))
        pos = end
    return header_end, spans


def test_a_closed_file_reads_back_every_row_exactly_without_notes(tmp_path: Path) -> None:
    path, written = write_file(tmp_path)
    data = read_telemetry(path)
    np.testing.assert_array_equal(data.rows, written)
    np.testing.assert_array_equal(data.row_index, np.arange(len(written)))
    assert data.notes == [] and data.closed and data.blocks == len(BLOCK_ROWS)
    assert data.names == SCHEMA.names
    assert data.header["run_id"] == "run" and data.header["file_index"] == 0
    assert [c["unit"] for c in data.header["columns"]] == ["s", "m", "bits"]
    np.testing.assert_array_equal(data.column("x_m"), written[:, 1])


def test_to_columns_gives_one_1d_array_per_column_and_the_row_numbers(tmp_path: Path) -> None:
    path, written = write_file(tmp_path)
    columns = read_telemetry(path).to_columns()
    assert list(columns) == ["row", "t_s", "x_m", "flags"]
    np.testing.assert_array_equal(columns["flags"], written[:, 2])
    assert columns["row"].dtype == np.int64 and columns["t_s"].ndim == 1
    assert all(column.flags.c_contiguous for column in columns.values())


def test_the_header_and_blocks_are_8_byte_aligned(tmp_path: Path) -> None:
    path, _ = write_file(tmp_path)
    header_end, spans = layout(path, BLOCK_ROWS)
    assert header_end % 8 == 0 and all(start % 8 == 0 for start, _ in spans)


def test_a_file_cut_at_any_byte_reads_up_to_its_last_whole_block(tmp_path: Path) -> None:
    path, written = write_file(tmp_path)
    raw = path.read_bytes()
    header_end, spans = layout(path, BLOCK_ROWS)
    cut_path = tmp_path / "cut.tlm"
    # every byte from just before the first block on; a sample inside the header
    sizes = [*range(0, header_end - 16, 37), *range(header_end - 16, len(raw))]
    for size in sizes:
        cut_path.write_bytes(raw[:size])
        if size < header_end:
            with pytest.raises(TelemetryTruncatedError):
                read_telemetry(cut_path)
            continue
        data = read_telemetry(cut_path)
        whole = sum(1 for _, end in spans if end <= size)
        rows = sum(BLOCK_ROWS[:whole])
        np.testing.assert_array_equal(data.rows, written[:rows], err_msg=f"cut at {size}")
        assert not data.closed
        assert len(data.notes) == 1, (size, data.notes)
        note = data.notes[0]
        at_boundary = size == header_end or any(end == size for _, end in spans)
        if at_boundary:
            assert "no end block" in note
        elif whole < len(spans) and size - spans[whole][0] < ff.BLOCK_HEADER_BYTES:
            assert f"block {whole} at byte {spans[whole][0]}" in note
            assert "inside the block header" in note
        elif whole < len(spans):
            assert "ends mid-block" in note and f"{BLOCK_ROWS[whole]} rows skipped" in note
        else:  # inside the end block
            assert "inside the block header" in note


def test_a_flipped_payload_byte_stops_reading_at_that_block_with_a_crc_note(
        tmp_path: Path) -> None:
    path, written = write_file(tmp_path)
    _, spans = layout(path, BLOCK_ROWS)
    raw = bytearray(path.read_bytes())
    raw[spans[1][0] + ff.BLOCK_HEADER_BYTES + 7] ^= 0x10
    path.write_bytes(bytes(raw))
    data = read_telemetry(path)
    np.testing.assert_array_equal(data.rows, written[:BLOCK_ROWS[0]])
    assert len(data.notes) == 1
    assert re.match(rf"block 1 at byte {spans[1][0]}: payload CRC mismatch, 5 rows skipped",
                    data.notes[0])
    assert not data.closed


def test_without_crc_checks_a_flipped_payload_byte_goes_unnoticed(tmp_path: Path) -> None:
    path, written = write_file(tmp_path)
    _, spans = layout(path, BLOCK_ROWS)
    raw = bytearray(path.read_bytes())
    raw[spans[1][0] + ff.BLOCK_HEADER_BYTES + 7] ^= 0x10
    path.write_bytes(bytes(raw))
    data = read_telemetry(path, verify_crc=False)
    assert len(data) == len(written) and data.notes == []


def test_a_damaged_block_header_stops_reading_there(tmp_path: Path) -> None:
    path, written = write_file(tmp_path)
    _, spans = layout(path, BLOCK_ROWS)
    raw = bytearray(path.read_bytes())
    raw[spans[2][0] + 24] ^= 0x01  # the row count
    path.write_bytes(bytes(raw))
    data = read_telemetry(path)
    np.testing.assert_array_equal(data.rows, written[:sum(BLOCK_ROWS[:2])])
    assert "block 2" in data.notes[0] and "damaged block header" in data.notes[0]


def test_a_file_that_is_not_telemetry_is_refused_naming_the_magic(tmp_path: Path) -> None:
    path = tmp_path / "notes.tlm"
    path.write_bytes(b"# some text file, long enough to hold a prefix\n")
    with pytest.raises(TelemetryFormatError, match="not an asmcd telemetry file: bad magic") as err:
        read_telemetry(path)
    assert isinstance(err.value, AsmcdError)
    assert not isinstance(err.value, TelemetryTruncatedError)


def test_a_short_file_that_is_not_telemetry_is_refused_too(tmp_path: Path) -> None:
    path = tmp_path / "short.tlm"
    path.write_bytes(b"PK\x03")
    with pytest.raises(TelemetryFormatError, match="bad magic"):
        read_telemetry(path)


def test_a_newer_format_version_is_refused_naming_the_version(tmp_path: Path) -> None:
    path, _ = write_file(tmp_path)
    raw = bytearray(path.read_bytes())
    raw[8:12] = struct.pack("<I", 7)
    path.write_bytes(bytes(raw))
    with pytest.raises(TelemetryFormatError, match="version 7"):
        read_telemetry(path)


def test_a_header_that_is_not_json_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "bad.tlm"
    path.write_bytes(ff.FILE_PREFIX.pack(ff.FILE_MAGIC, 1, 8) + b"{oops   ")
    with pytest.raises(TelemetryFormatError, match="unreadable header"):
        read_telemetry(path)


def test_a_missing_file_is_a_telemetry_error_naming_the_path(tmp_path: Path) -> None:
    with pytest.raises(TelemetryFormatError, match=r"nope.tlm"):
        read_telemetry(tmp_path / "nope.tlm")


def test_the_docstring_recipe_reads_the_same_rows_with_numpy_alone(tmp_path: Path) -> None:
    path, written = write_file(tmp_path)
    doc = ff.__doc__ or ""
    recipe = doc.split("checks CRCs)::\n\n", 1)[1].split("\n\n")[0]
    code = "\n".join(line[4:] for line in recipe.splitlines())
    namespace: dict[str, object] = {"path": str(path)}
    exec(code, namespace)
    np.testing.assert_array_equal(namespace["data"], written)
    assert [c["name"] for c in namespace["header"]["columns"]] == list(SCHEMA.names)  # type: ignore[index]


def test_rotated_files_read_in_order_as_one_array(tmp_path: Path) -> None:
    ring = TelemetryRing(SCHEMA, 64)
    writer = TelemetryWriter(ring, tmp_path, run_id="rot", fsync_interval_s=None)
    for _ in range(3):
        for _ in range(10):
            ring.append(value(ring.head))
        writer.step()
        writer.reopen()
    writer.close()
    files = telemetry_files(tmp_path)
    assert [read_header(f)["file_index"] for f in files] == [0, 1, 2, 3]
    data = read_telemetry_files(files)
    np.testing.assert_array_equal(data.row_index, np.arange(30))
    np.testing.assert_array_equal(data.rows, [value(i) for i in range(30)])
    assert data.closed and data.notes == []


def test_gaps_are_counted_and_noted_once(tmp_path: Path) -> None:
    ring = TelemetryRing(SCHEMA, 8)
    writer = TelemetryWriter(ring, tmp_path, run_id="gap", fsync_interval_s=None)
    for _ in range(5):
        ring.append(value(ring.head))
    writer.step()
    for _ in range(20):  # 12 more than the ring holds
        ring.append(value(ring.head))
    writer.step()
    writer.close()
    data = read_telemetry_files(telemetry_files(tmp_path))
    assert data.dropped_rows == 12
    np.testing.assert_array_equal(data.row_index, [*range(5), *range(17, 25)])
    assert [n for n in data.notes if "12 rows were dropped" in n and "1 gap" in n]


def test_a_file_cut_inside_its_header_is_skipped_with_a_note_among_several(
        tmp_path: Path) -> None:
    path, written = write_file(tmp_path)
    stub = tmp_path / "telemetry-crash-00000.tlm"
    stub.write_bytes(path.read_bytes()[:20])
    data = read_telemetry_files([path, stub])
    assert len(data) == len(written)
    assert any("skipped" in n and "inside its header" in n for n in data.notes)


def test_files_with_different_columns_are_not_concatenated(tmp_path: Path) -> None:
    path, _ = write_file(tmp_path / "a")
    other = TelemetrySchema([Column("t_s", "s", "")])
    ring = TelemetryRing(other, 4)
    writer = TelemetryWriter(ring, tmp_path / "b", run_id="b")
    ring.append([1.0])
    writer.close()
    with pytest.raises(TelemetryFormatError, match="columns differ"):
        read_telemetry_files([path, *telemetry_files(tmp_path / "b")])


def test_a_new_run_in_the_sequence_is_noted(tmp_path: Path) -> None:
    first, _ = write_file(tmp_path, run_id="one")
    second, _ = write_file(tmp_path, run_id="two")
    data = read_telemetry_files([first, second])
    assert any("run 'two' follows run 'one'" in n for n in data.notes)
    assert len(data) == 2 * sum(BLOCK_ROWS)


def test_telemetry_files_filters_by_run_and_orders_by_opening(tmp_path: Path) -> None:
    first, _ = write_file(tmp_path, run_id="b-first")
    second, _ = write_file(tmp_path, run_id="a-second")
    assert telemetry_files(tmp_path) == [first, second]
    assert telemetry_files(tmp_path, run_id="a-second") == [second]


def test_the_header_documents_layout_and_codes(tmp_path: Path) -> None:
    path, _ = write_file(tmp_path)
    header = read_header(path)
    assert header["format"] == "asmcd-telemetry" and header["dtype"] == "<f8"
    assert header["block"]["header_bytes"] == ff.BLOCK_HEADER_BYTES
    assert header["block"]["struct"] == ff.BLOCK_HEADER.format
    assert header["row_bytes"] == SCHEMA.row_bytes
    assert header["codes"]["flags"]["output_safe"] == 1
    json.dumps(header)


def test_a_million_rows_read_back_through_whole_block_views(tmp_path: Path) -> None:
    rows = 1_000_000
    ring = TelemetryRing(SCHEMA, 250_000)
    writer = TelemetryWriter(ring, tmp_path, run_id="big", fsync_interval_s=None,
                             max_file_bytes=1 << 30)
    chunk = np.empty((250_000, SCHEMA.width))
    for start in range(0, rows, 250_000):
        index = np.arange(start, start + 250_000)
        chunk[:, 0] = index * 0.001
        chunk[:, 1] = index
        chunk[:, 2] = index % 4
        # a bulk producer: 250 000 rows in their slots (row % slots), then published
        ring.array[index % ring.slots] = chunk
        ring.head = start + 250_000
        writer.step()
    writer.close()
    data = read_telemetry(writer.directory / "telemetry-big-00000.tlm")
    assert len(data) == rows and data.blocks == 4
    np.testing.assert_array_equal(data.column("x_m"), np.arange(rows))
    np.testing.assert_array_equal(data.row_index, np.arange(rows))
