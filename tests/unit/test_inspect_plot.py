"""The figure: axes and labels, a PNG that is not empty, gaps, the missing extra."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
import pytest

from asmcd.cli import main
from asmcd.inspect import InspectError, inspect_paths
from asmcd.inspect.plot import axis_labels, envelope, plot_run, save_figure
from asmcd.telemetry import read_telemetry_files
from tests.unit.test_inspect_support import FAULT, RunBuilder

matplotlib.use("Agg")


def _run(tmp_path: Path) -> Path:
    run = RunBuilder()
    run.hold(10)
    run.program([0.07, 0.05], 40)
    run.hold(10, move_index=1)
    run.program([0.06], 20, end="fault")
    run.hold(5, state=FAULT, move_index=0)
    run.write_telemetry(tmp_path / "telemetry")
    run.write_log(tmp_path / "asmcd.log")
    return tmp_path


def test_the_figure_has_position_error_valve_lateness_and_estimate_axes(tmp_path: Path) -> None:
    summary = inspect_paths([_run(tmp_path)])
    data = read_telemetry_files(sorted((tmp_path / "telemetry").glob("*.tlm")))
    fig = plot_run(data, t0_s=summary.t0_s, moves=summary.moves, faults=summary.faults)
    labels = axis_labels(fig)
    ylabels = [a["ylabel"] for a in labels]
    assert ylabels[:4] == ["position (mm)", "error e = x - x_d (µm)", "valve (% stroke)",
                           "cycles"]
    assert {"m_hat (s^2/m)", "d_hat (s/m)", "fc_pos_hat"} <= set(ylabels)
    assert labels[3]["xlabel"] == "loop lateness (µs)"
    assert labels[2]["xlabel"] == "time since t0 (s)"
    position = fig.axes[0]
    assert [line.get_label() for line in position.get_lines()][:2] == [
        "reference x_d", "measured x (position estimate)"]
    texts = [t.get_text() for ax in fig.axes[:2] for t in ax.texts]
    assert "#0" in texts and any(t.startswith("max ") and t.endswith("µm") for t in texts)
    assert "FAULT following_error" in texts
    path = save_figure(fig, tmp_path / "run.png")
    head = path.read_bytes()[:8]
    assert head == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 20_000


def test_asmcd_plot_of_one_move_draws_only_its_rows(tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    _run(tmp_path)
    out = tmp_path / "move.png"
    assert main(["plot", str(tmp_path), "-o", str(out), "--move", "1"]) == 0
    assert out.stat().st_size > 20_000
    assert "40 rows plotted" in capsys.readouterr().out


def test_a_window_outside_the_run_is_a_clear_error(tmp_path: Path) -> None:
    _run(tmp_path)
    code = main(["plot", str(tmp_path), "-o", str(tmp_path / "x.png"), "--start", "500"])
    assert code == 1


def test_without_matplotlib_plot_says_how_to_install_it(tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    data = read_telemetry_files(sorted((_run(tmp_path) / "telemetry").glob("*.tlm")))
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)
    with pytest.raises(InspectError, match=r"pip install 'asmcd\[plot\]'"):
        plot_run(data)


def test_the_envelope_keeps_every_peak_and_breaks_at_empty_bins() -> None:
    t = np.arange(100_000, dtype=np.float64) * 1e-3
    y: np.ndarray[Any, np.dtype[np.float64]] = np.sin(t)
    y[54_321] = 5.0
    keep = (t < 40.0) | (t > 60.0)
    t_env, y_env = envelope(t[keep], y[keep], points=1000)
    assert len(t_env) <= 2 * 1000 + 1
    assert np.nanmax(y_env) == np.max(y[keep]) and np.nanmin(y_env) == np.min(y[keep])
    assert np.isnan(y_env).sum() == 1  # one break: the 20 s without rows
    t_env, y_env = envelope(t, y, points=1000)
    assert np.nanmax(y_env) == 5.0 and not np.isnan(y_env).any()
