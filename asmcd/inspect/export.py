"""Telemetry to CSV for spreadsheets and notebooks: named columns, units alongside.

``asmcd export PATH --csv FILE`` writes one header row of column names (the schema's
names carry their unit: ``t_s``, ``x_m``, ``e_m``, ``v_m_per_s``...) and one row per
cycle, so ``pandas.read_csv(FILE)`` or a spreadsheet reads it as it is. Numbers are
written in Python's shortest round-trip form (reading them back gives the same
float64 bit for bit); a NaN is an empty cell. ``FILE.columns.csv`` lists each
column's name, unit and description, with the codes of ``state``/``valve_state``
and the bits of ``flags`` from the telemetry header. ``--units-row`` puts the units
in a second header row instead (for a spreadsheet; pandas then needs
``skiprows=[1]``). A name ending in ``.gz`` is written gzip-compressed (pandas reads
it directly).

Cost: about 30 us per row of ~30 columns (float formatting); ``--every N`` and a
time window shorten long runs.
"""

from __future__ import annotations

import gzip
import io
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from asmcd.inspect.errors import InspectError
from asmcd.telemetry.fileformat import TelemetryData

_CHUNK_ROWS = 20_000


@dataclass(frozen=True, slots=True)
class ExportResult:
    path: Path
    columns_path: Path
    rows: int
    columns: tuple[str, ...]


def _codes_text(header: dict[str, Any], name: str) -> str:
    codes = (header.get("codes") or {}).get({"state": "state", "valve_state": "valve_state",
                                            "flags": "flags"}[name])
    if not isinstance(codes, dict):
        return ""
    if name == "flags":
        return "; bits: " + ", ".join(f"{v} {k}" for k, v in codes.items())
    return "; codes: " + ", ".join(f"{v} {k}" for k, v in codes.items())


def column_table(data: TelemetryData, names: Sequence[str]) -> list[tuple[str, str, str]]:
    """(name, unit, description) of each exported column, codes spelled out."""
    by_name = {c.name: c for c in data.schema.columns}
    rows = []
    for name in names:
        if name == "row":
            rows.append(("row", "1", "the producer's row number (a jump: rows dropped)"))
            continue
        column = by_name[name]
        extra = _codes_text(data.header, name) if name in ("state", "valve_state", "flags") \
            else ""
        rows.append((name, column.unit, column.description + extra))
    return rows


def _open_text(path: Path) -> IO[str]:
    try:
        if path.suffix == ".gz":
            return io.TextIOWrapper(gzip.open(path, "wb"), encoding="utf-8", newline="")
        return open(path, "w", encoding="utf-8", newline="")
    except OSError as err:
        raise InspectError(f"{path}: cannot write: {err.strerror or err}") from err


def _csv_field(text: str) -> str:
    return '"' + text.replace('"', '""') + '"' if any(c in text for c in ',"\n') else text


def export_csv(data: TelemetryData, path: str | Path, *, columns: Sequence[str] | None = None,
               rows: slice = slice(None), every: int = 1, units_row: bool = False,
               ) -> ExportResult:
    """Write ``rows`` (every ``every``-th) of ``columns`` (default: ``row`` and all) to CSV."""
    path = Path(path)
    names = list(columns) if columns else ["row", *data.names]
    unknown = [n for n in names if n != "row" and n not in data.names]
    if unknown:
        raise InspectError(f"--columns: no telemetry column {', '.join(map(repr, unknown))}; "
                           f"columns: {', '.join(data.names)}")
    if every < 1:
        raise InspectError(f"--every must be >= 1, got {every}")
    selected = range(len(data))[rows][::every]
    picks = np.arange(selected.start, selected.stop, selected.step, dtype=np.int64)
    table = column_table(data, names)
    out = _open_text(path)
    try:
        with out:
            out.write(",".join(names) + "\n")
            if units_row:
                out.write(",".join(unit for _, unit, _ in table) + "\n")
            for at in range(0, len(picks), _CHUNK_ROWS):
                index = picks[at:at + _CHUNK_ROWS]
                block = np.empty((len(index), len(names)), dtype=np.float64)
                for j, name in enumerate(names):
                    block[:, j] = data.row_index[index] if name == "row" \
                        else data.column(name)[index]
                text = "\n".join(",".join(map(repr, line)) for line in block.tolist())
                out.write(text.replace("nan", "") + "\n")
    except OSError as err:
        raise InspectError(f"{path}: write failed: {err.strerror or err}") from err
    columns_path = path.with_name(path.name.removesuffix(".gz") + ".columns.csv") \
        if path.suffix == ".gz" else path.with_name(path.name + ".columns.csv")
    try:
        with open(columns_path, "w", encoding="utf-8", newline="") as side:
            side.write("name,unit,description\n")
            for name, unit, description in table:
                side.write(f"{name},{_csv_field(unit)},{_csv_field(description)}\n")
    except OSError as err:
        raise InspectError(f"{columns_path}: cannot write: {err.strerror or err}") from err
    return ExportResult(path, columns_path, len(picks), tuple(names))
