"""``asmcd sim`` end to end on the real plant and controllers, with short scenarios."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from asmcd.cli import main

SHORT = """\
name = "short"
seed = 7
start_position_m = 0.10
[controller]
kind = "asmc"
period_s = 0.001
[plant]
model = "hydraulic"
[[moves]]
to_m = 0.11
duration_s = 1.0
dwell_s = 0.2
[[moves]]
to_m = 0.105
duration_s = 0.3
"""

REQUIRED_KEYS = {
    "scenario", "controller", "preset", "plant", "period_s", "cycles", "sim_time_s",
    "wall_time_s", "real_time_factor", "max_abs_error_m", "rms_error_m", "final_abs_error_m",
    "max_abs_command", "saturated_fraction", "params_final", "moves", "computation_delay", "io",
}
TIMING_KEYS = ("wall_time_s", "real_time_factor")


@pytest.fixture
def short(tmp_path: Path) -> Path:
    path = tmp_path / "short.toml"
    path.write_text(SHORT)
    return path


def _json(capsys: pytest.CaptureFixture[str], *argv: str) -> dict[str, Any]:
    assert main(["sim", *argv, "--json"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1, "exactly one JSON object, on one line"
    data: dict[str, Any] = json.loads(out)
    return data


def _without_timing(data: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in data.items() if k not in TIMING_KEYS}


def test_json_has_the_documented_keys(short: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = _json(capsys, "--scenario", str(short))
    assert set(data) >= REQUIRED_KEYS
    assert (data["scenario"], data["controller"], data["plant"], data["io"]) == (
        "short", "asmc", "hydraulic", "direct")
    assert data["preset"] == "tuned-1ms"          # nearest the 1 ms period
    assert data["cycles"] == 1500 and data["sim_time_s"] == pytest.approx(1.5)
    assert data["computation_delay"] is False
    assert {"m_hat", "d_hat", "fc_pos_hat", "fc_neg_hat"} <= set(data["params_final"])
    assert [m["to_m"] for m in data["moves"]] == [0.11, 0.105]
    for move in data["moves"]:
        assert {"to_m", "max_abs_error_m", "rms_error_m", "final_abs_error_m"} <= set(move)
    assert data["max_abs_error_m"] == max(m["max_abs_error_m"] for m in data["moves"])
    assert data["final_abs_error_m"] == data["moves"][-1]["final_abs_error_m"]


def test_same_seed_gives_identical_results(short: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    first = _json(capsys, "--scenario", str(short))
    second = _json(capsys, "--scenario", str(short))
    assert _without_timing(first) == _without_timing(second)


def test_computation_delay_changes_the_result(short: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    plain = _json(capsys, "--scenario", str(short), "--controller", "pid")
    delayed = _json(capsys, "--scenario", str(short), "--controller", "pid", "--delay")
    assert delayed["computation_delay"] is True
    assert delayed["rms_error_m"] != plain["rms_error_m"]
    assert delayed["max_abs_error_m"] != plain["max_abs_error_m"]


def test_controller_period_and_plant_options_override_the_scenario(
        short: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    base = _json(capsys, "--scenario", str(short), "--controller", "pid")
    assert (base["controller"], base["params_final"]) == ("pid", {})
    slow = _json(capsys, "--scenario", str(short), "--controller", "pid", "--period", "0.01")
    assert slow["cycles"] == 150 and slow["period_s"] == 0.01
    heavy = tmp_path / "heavy.toml"
    heavy.write_text("[cylinder]\nmoving_mass_kg = 1000.0\n")
    changed = _json(capsys, "--scenario", str(short), "--controller", "pid",
                    "--plant", str(heavy))
    assert changed["rms_error_m"] != base["rms_error_m"]


def test_plant_options_reach_the_plant(short: Path, tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    loaded = tmp_path / "loaded.toml"
    loaded.write_text(SHORT.replace('model = "hydraulic"', 'model = "hydraulic"\n'
                                                           'load_force_n = 5000.0'))
    base = _json(capsys, "--scenario", str(short), "--controller", "pid")
    heavy = _json(capsys, "--scenario", str(loaded), "--controller", "pid")
    assert heavy["rms_error_m"] != base["rms_error_m"]


def test_preset_option_selects_the_gain_set(short: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    data = _json(capsys, "--scenario", str(short), "--preset", "tuned-100ms")
    assert data["preset"] == "tuned-100ms"


def test_telemetry_file_holds_the_per_cycle_arrays(short: Path, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "run.npz"
    data = _json(capsys, "--scenario", str(short), "--telemetry", str(path), "--delay")
    with np.load(path) as npz:
        for name in ("t_s", "x_d_m", "v_d_m_per_s", "x_true_m", "x_meas_m", "v_est_m_per_s",
                     "e_m", "u", "u_applied", "p_m_hat", "p_d_hat"):
            assert npz[name].shape == (data["cycles"],), name
        np.testing.assert_array_equal(npz["e_m"], npz["x_true_m"] - npz["x_d_m"])
        np.testing.assert_array_equal(npz["u_applied"][1:], npz["u"][:-1])
        assert np.abs(npz["e_m"]).max() <= data["max_abs_error_m"]


def test_human_output_is_a_table_in_micrometres(short: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "--scenario", str(short), "--controller", "pid"]) == 0
    out = capsys.readouterr().out
    assert "short: pid (preset tuned-1ms), hydraulic plant, period 1 ms" in out
    assert "max|e| um" in out
    rows = [line.split() for line in out.splitlines() if line.split()[:1] in (["0"], ["1"])]
    assert [row[1] for row in rows] == ["110.0", "105.0"]


def test_compare_runs_both_controllers_nominal_and_on_the_changed_plant(
        short: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = _json(capsys, "--compare", "--scenario", str(short))
    assert "mass x3" in data["changed_plant"]
    assert [(r["scenario"], r["plant"]) for r in data["rows"]] == [
        ("short", "nominal"), ("short", "changed")]
    for row in data["rows"]:
        assert (row["asmc"]["controller"], row["pid"]["controller"]) == ("asmc", "pid")
        ratio = row["pid"]["rms_error_m"] / row["asmc"]["rms_error_m"]
        assert row["pid_over_asmc"]["rms_error_m"] == pytest.approx(ratio)
    assert data["rows"][0]["pid"]["rms_error_m"] != data["rows"][1]["pid"]["rms_error_m"]


@pytest.mark.parametrize(("argv", "words"), [
    (["--scenario", "no-such-scenario"], "unknown scenario 'no-such-scenario'"),
    (["--scenario", "missing.toml"], "file not found"),
    (["--scenario", "{short}", "--preset", "fastest"], "controller.preset"),
    (["--scenario", "{short}", "--plant", "{bad_plant}"], "cylinder.mass_kg"),
    (["--scenario", "{bad_scenario}"], "moves[0].average_speed_m_per_s: must be > 0"),
    (["--scenario", "{bad_option}"], "plant.flux"),
    (["--compare", "--controller", "pid"], "--controller"),
    ([], "--scenario"),
])
def test_errors_are_one_line_on_stderr_with_exit_code_2(
        argv: list[str], words: str, short: Path, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    bad_plant = tmp_path / "bad-plant.toml"
    bad_plant.write_text("[cylinder]\nmass_kg = 3.0\n")
    bad_scenario = tmp_path / "bad.toml"
    bad_scenario.write_text(SHORT.replace("duration_s = 1.0", "average_speed_m_per_s = 0.0"))
    bad_option = tmp_path / "bad-option.toml"
    bad_option.write_text(SHORT.replace('model = "hydraulic"', 'model = "hydraulic"\nflux = 1'))
    names = {"short": str(short), "bad_plant": str(bad_plant), "bad_scenario": str(bad_scenario),
             "bad_option": str(bad_option)}
    assert main(["sim", *(a.format(**names) for a in argv)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.count("\n") == 1 and "Traceback" not in captured.err
    assert words in captured.err
    assert captured.err.startswith("asmcd sim: error: ")


def test_list_names_every_builtin(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "--list"]) == 0
    names = [line.split()[0] for line in capsys.readouterr().out.splitlines()]
    assert "paper-300mm" in names and "deadband-300mm" in names and len(names) == 9


def test_a_builtin_scenario_runs_by_name(capsys: pytest.CaptureFixture[str]) -> None:
    data = _json(capsys, "--scenario", "paper-100mm", "--controller", "pid")
    assert (data["scenario"], data["period_s"], data["cycles"]) == ("paper-100mm", 0.1, 650)
    assert data["preset"] == "tuned-100ms"   # the PID has no "paper" preset
    assert [m["to_m"] for m in data["moves"]] == [0.15]
