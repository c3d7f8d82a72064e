"""CSV export: named columns, units alongside, an exact round trip."""

from __future__ import annotations

import csv
import gzip
import math
from pathlib import Path

import numpy as np
import pytest

from asmcd.cli import main
from asmcd.inspect import InspectError
from asmcd.inspect.export import export_csv
from asmcd.telemetry import TelemetryData, read_telemetry_files
from tests.unit.test_inspect_support import RunBuilder


def _data(tmp_path: Path, rows: int = 40) -> TelemetryData:
    run = RunBuilder()
    run.hold(rows)
    run.rows[3][run.col["x_meas_m"]] = math.nan
    run.rows[4][run.col["sample_age_s"]] = math.inf
    files = run.write_telemetry(tmp_path / "telemetry")
    return read_telemetry_files(files)


def _read(path: Path) -> tuple[list[str], list[list[float]]]:
    with open(path, newline="") as handle:
        rows = list(csv.reader(handle))
    return rows[0], [[float(v) if v else math.nan for v in r] for r in rows[1:]]


def test_csv_round_trip_gives_back_every_value_bit_for_bit(tmp_path: Path) -> None:
    data = _data(tmp_path)
    result = export_csv(data, tmp_path / "run.csv")
    names, values = _read(result.path)
    assert names == ["row", *data.names]
    back = np.array(values)
    assert back.shape == (len(data), len(names))
    assert np.array_equal(back[:, 0], data.row_index)
    assert np.array_equal(back[:, 1:], data.rows, equal_nan=True)
    assert math.isnan(back[3, names.index("x_meas_m")])
    assert math.isinf(back[4, names.index("sample_age_s")])


def test_the_columns_sidecar_names_units_and_spells_out_codes(tmp_path: Path) -> None:
    data = _data(tmp_path)
    result = export_csv(data, tmp_path / "run.csv")
    with open(result.columns_path, newline="") as handle:
        table = {r["name"]: r for r in csv.DictReader(handle)}
    assert table["t_s"]["unit"] == "s" and table["x_d_m"]["unit"] == "m"
    assert table["v_m_per_s"]["unit"] == "m/s"
    assert "3 moving" in table["state"]["description"]
    assert "4 encoder_ok" in table["flags"]["description"]


def test_selected_columns_every_nth_row_and_a_units_row(tmp_path: Path) -> None:
    data = _data(tmp_path)
    result = export_csv(data, tmp_path / "part.csv", columns=["t_s", "e_m"],
                        rows=slice(10, 30), every=5, units_row=True)
    with open(result.path, newline="") as handle:
        rows = list(csv.reader(handle))
    assert rows[0] == ["t_s", "e_m"] and rows[1] == ["s", "m"]
    assert [float(r[0]) for r in rows[2:]] == [float(v) for v in data.column("t_s")[10:30:5]]
    assert result.rows == 4


def test_a_gz_name_writes_a_compressed_csv(tmp_path: Path) -> None:
    data = _data(tmp_path)
    result = export_csv(data, tmp_path / "run.csv.gz", columns=["tick"])
    with gzip.open(result.path, "rt") as handle:
        lines = handle.read().splitlines()
    assert lines[0] == "tick" and len(lines) == len(data) + 1
    assert result.columns_path.name == "run.csv.columns.csv"


def test_an_unknown_column_is_an_error_naming_the_known_ones(tmp_path: Path) -> None:
    data = _data(tmp_path)
    with pytest.raises(InspectError, match=r"no telemetry column 'speed'.*t_s, tick"):
        export_csv(data, tmp_path / "x.csv", columns=["t_s", "speed"])


def test_asmcd_export_writes_one_move_of_a_run(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    run = RunBuilder()
    run.hold(5)
    done = run.program([0.07], 25)
    run.hold(10, move_index=0)
    run.write_telemetry(tmp_path / "telemetry")
    run.write_log(tmp_path / "asmcd.log")
    out = tmp_path / "move.csv"
    assert main(["export", str(tmp_path), "--csv", str(out), "--move", "0",
                 "--columns", "t_s,e_m"]) == 0
    names, values = _read(out)
    assert names == ["t_s", "e_m"] and len(values) == done[0]["cycles"]
    assert max(abs(v[1]) for v in values) == done[0]["max_abs_error_m"]
    assert "rows x 2 columns" in capsys.readouterr().out
