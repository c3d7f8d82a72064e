"""Scenario files: strict parsing with errors that name the key, and the built-ins."""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from asmcd.errors import ConfigError
from asmcd.sim.scenario import (
    Scenario,
    builtin_names,
    load_rig_overrides,
    load_scenario,
    parse_scenario,
)
from asmcd.trajectory import Program, SineReference

BASE: dict[str, Any] = {
    "name": "t",
    "seed": 3,
    "start_position_m": 0.05,
    "controller": {"kind": "asmc", "period_s": 0.1, "preset": "paper"},
    "plant": {"model": "hydraulic", "computation_delay": False,
              "valve": {"overlap_fraction": 0.005}},
    "moves": [
        {"to_m": 0.15, "average_speed_m_per_s": 0.01, "profile": "cubic", "dwell_s": 1.0},
        {"to_m": 0.10, "duration_s": 2.0},
        {"to_m": 0.20, "duration_s": 2.0, "profile": "quintic"},
    ],
}

SINE: dict[str, Any] = {
    "controller": {"period_s": 0.001},
    "reference": {"kind": "sine", "center_m": 0.3, "amplitude_m": 0.02, "frequency_hz": 0.5,
                  "duration_s": 10.0, "ramp_s": 1.0},
}


def _with(path: str, value: Any, base: dict[str, Any] = BASE) -> dict[str, Any]:
    """``base`` with the dotted ``path`` (``moves[2].to_m``) set to ``value`` (or deleted)."""
    doc = copy.deepcopy(base)
    node: Any = doc
    parts = path.replace("[", ".").replace("]", "").split(".")
    for part in parts[:-1]:
        node = node[int(part)] if part.isdigit() else node.setdefault(part, {})
    last = parts[-1]
    if value is _DELETE:
        del node[last]
    else:
        node[last] = value
    return doc


_DELETE = object()


def test_valid_scenario_parses_into_its_parts() -> None:
    scenario = parse_scenario(BASE)
    assert scenario.name == "t" and scenario.seed == 3
    assert scenario.controller.kind == "asmc" and scenario.controller.preset == "paper"
    assert scenario.plant.overrides == {"valve": {"overlap_fraction": 0.005}}
    assert [m.to_m for m in scenario.moves] == [0.15, 0.10, 0.20]
    program = scenario.trajectory()
    assert isinstance(program, Program)
    assert program.duration_s == pytest.approx(10.0 + 1.0 + 2.0 + 2.0)


def test_defaults_fill_optional_keys() -> None:
    scenario = parse_scenario({"start_position_m": 0.1, "controller": {"period_s": 0.01},
                               "moves": [{"to_m": 0.2, "duration_s": 1.0}]},
                              default_name="from-file")
    assert scenario.name == "from-file" and scenario.seed == 0
    assert scenario.controller.kind == "asmc" and scenario.controller.preset is None
    assert scenario.plant.model == "hydraulic" and not scenario.plant.computation_delay
    assert scenario.moves[0].profile == "cubic" and scenario.moves[0].dwell_s == 0.0


def test_gain_overrides_pass_through_to_the_controller() -> None:
    scenario = parse_scenario(_with("controller.desired_compensation", True,
                                    _with("controller.k_d", 3)))
    assert scenario.controller.overrides == {"k_d": 3, "desired_compensation": True}


def test_plain_plant_keys_are_model_options_and_tables_are_rig_sections() -> None:
    scenario = parse_scenario(_with("plant.load_force_n", 500.0))
    assert scenario.plant.options == {"load_force_n": 500.0}
    assert scenario.plant.overrides == {"valve": {"overlap_fraction": 0.005}}


def test_sine_reference_starts_at_its_center_by_default() -> None:
    scenario = parse_scenario(SINE)
    assert scenario.start_position_m == 0.3
    reference = scenario.trajectory()
    assert isinstance(reference, SineReference)
    assert reference.sample(2.5)[0] == pytest.approx(0.3 + 0.02 * math.sin(math.pi * 2.5))


@pytest.mark.parametrize(("path", "value", "key"), [
    ("moves[2].average_speed_m_per_s", 0.0, "moves[2].average_speed_m_per_s"),
    ("moves[0].average_speed_m_per_s", -0.01, "moves[0].average_speed_m_per_s"),
    ("moves[0].average_speed_m_per_s", math.nan, "moves[0].average_speed_m_per_s"),
    ("moves[1].average_speed_m_per_s", 0.01, "moves[1].average_speed_m_per_s"),
    ("moves[1].duration_s", _DELETE, "moves[1]"),
    ("moves[1].duration_s", 0.0, "moves[1].duration_s"),
    ("moves[1].duration_s", "2 s", "moves[1].duration_s"),
    ("moves[1].to_m", _DELETE, "moves[1].to_m"),
    ("moves[1].to_m", 0.7, "moves[1].to_m"),
    ("moves[1].to_m", -0.01, "moves[1].to_m"),
    ("moves[1].profile", "trapezoid", "moves[1].profile"),
    ("moves[1].dwell_s", -1.0, "moves[1].dwell_s"),
    ("moves[1].speed", 0.01, "moves[1].speed"),
    ("moves", [], "moves"),
    ("moves", 3, "moves"),
    ("start_position_m", _DELETE, "start_position_m"),
    ("start_position_m", 0.9, "start_position_m"),
    ("start_position_m", True, "start_position_m"),
    ("seed", -1, "seed"),
    ("seed", 1.5, "seed"),
    ("name", 7, "name"),
    ("colour", "red", "colour"),
    ("controller", _DELETE, "controller"),
    ("controller.kind", "lqr", "controller.kind"),
    ("controller.period_s", _DELETE, "controller.period_s"),
    ("controller.period_s", 0.0, "controller.period_s"),
    ("controller.period_s", math.inf, "controller.period_s"),
    ("controller.preset", 1, "controller.preset"),
    ("controller.preset", "fastest", "controller.preset"),
    ("controller.k_d", "high", "controller.k_d"),
    ("controller.k_d", math.nan, "controller.k_d"),
    ("controller.k_d", -1.0, "controller.k_d"),
    ("controller.gain", 1.0, "controller.gain"),
    ("plant.model", "linear", "plant.model"),
    ("plant.computation_delay", 1, "plant.computation_delay"),
    ("plant.valve.overlap_fraction", -0.1, "plant.valve.overlap_fraction"),
    ("plant.valve.overlap", 0.005, "plant.valve.overlap"),
    ("plant.pump.flow", 1.0, "plant.pump"),
    ("plant.cylinder.moving_mass_kg", "heavy", "plant.cylinder.moving_mass_kg"),
    ("plant.cylinder.stroke_m", 0.12, "moves[0].to_m"),
    ("reference", SINE["reference"], "moves"),
])
def test_bad_scenario_value_names_the_key(path: str, value: Any, key: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_scenario(_with(path, value))
    assert info.value.key == key, str(info.value)


@pytest.mark.parametrize(("path", "value", "key"), [
    ("reference.kind", "square", "reference.kind"),
    ("reference.frequency_hz", 0.0, "reference.frequency_hz"),
    ("reference.ramp_s", 6.0, "reference.ramp_s"),
    ("reference.amplitude_m", 0.4, "reference.amplitude_m"),
    ("reference.phase_rad", 1.0, "reference.phase_rad"),
    ("reference.duration_s", _DELETE, "reference.duration_s"),
    ("reference", _DELETE, "moves"),
])
def test_bad_reference_value_names_the_key(path: str, value: Any, key: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_scenario(_with(path, value, SINE))
    assert info.value.key == key, str(info.value)


def test_error_message_reads_key_then_reason() -> None:
    with pytest.raises(ConfigError, match=r"^moves\[2\]\.average_speed_m_per_s: must be > 0"):
        parse_scenario(_with("moves[2].average_speed_m_per_s", 0.0,
                             _with("moves[2].duration_s", _DELETE)))


@pytest.mark.parametrize("name", builtin_names())
def test_every_builtin_scenario_parses(name: str) -> None:
    scenario = load_scenario(name)
    assert scenario.name == name
    assert scenario.trajectory().duration_s > 0.0


def test_builtins_are_the_documented_set() -> None:
    expected = {"paper-100mm", "paper-300mm", "paper-500mm", "paper-100mm-1khz",
                "paper-300mm-1khz", "paper-500mm-1khz", "sine-20mm", "fast-100mm",
                "deadband-300mm"}
    assert set(builtin_names()) == expected


@pytest.mark.parametrize(("mm", "suffix", "period_s", "preset"), [
    (100, "", 0.1, "paper"), (300, "", 0.1, "paper"), (500, "", 0.1, "paper"),
    (100, "-1khz", 0.001, "tuned-1ms"), (300, "-1khz", 0.001, "tuned-1ms"),
    (500, "-1khz", 0.001, "tuned-1ms"),
])
def test_paper_builtins_move_at_100_mm_per_min(mm: int, suffix: str, period_s: float,
                                               preset: str) -> None:
    scenario = load_scenario(f"paper-{mm}mm{suffix}")
    assert scenario.start_position_m == 0.05
    assert scenario.controller.period_s == period_s and scenario.controller.preset == preset
    assert scenario.plant.model == "hydraulic"
    (move,) = scenario.moves
    assert move.to_m == pytest.approx(0.05 + mm / 1000)
    assert move.average_speed_m_per_s == pytest.approx(0.1 / 60.0)
    assert move.profile == "cubic" and move.dwell_s == 5.0
    assert scenario.trajectory().duration_s == pytest.approx(mm * 0.6 + 5.0)


def test_deadband_builtin_is_paper_300mm_1khz_on_an_overlapped_biased_valve() -> None:
    deadband, paper = load_scenario("deadband-300mm"), load_scenario("paper-300mm-1khz")
    assert deadband.plant.overrides == {"valve": {"overlap_fraction": 0.005,
                                                  "null_bias_fraction": 0.002}}
    assert deadband.moves == paper.moves and deadband.controller == paper.controller


def test_sine_and_fast_builtins() -> None:
    sine = load_scenario("sine-20mm").trajectory()
    assert sine.duration_s == 10.0
    assert sine.sample(4.5)[0] == pytest.approx(0.3 + 0.02 * math.sin(math.pi * 4.5))
    fast = load_scenario("fast-100mm")
    assert fast.controller.period_s == 0.001
    assert fast.moves[0].duration_s == 2.0
    assert fast.moves[0].to_m - fast.start_position_m == pytest.approx(0.1)


def test_scenario_file_loads_by_path_and_names_file_in_errors(tmp_path: Path) -> None:
    good = tmp_path / "mine.toml"
    good.write_text('start_position_m = 0.1\n[controller]\nperiod_s = 0.01\n'
                    '[[moves]]\nto_m = 0.2\nduration_s = 1.0\n')
    scenario = load_scenario(good)
    assert scenario.name == "mine" and scenario.source == str(good)
    bad = tmp_path / "bad.toml"
    bad.write_text('start_position_m = 0.1\n[controller]\nperiod_s = 0.01\n'
                   '[[moves]]\nto_m = 0.2\nduration_s = -1.0\n')
    with pytest.raises(ConfigError) as info:
        load_scenario(bad)
    assert info.value.key == "moves[0].duration_s"
    assert str(bad) in str(info.value)


@pytest.mark.parametrize(("text", "words"), [
    ("[controller\n", "invalid TOML"),
    (None, "not found"),
])
def test_unreadable_scenario_file_is_a_config_error(tmp_path: Path, text: str | None,
                                                    words: str) -> None:
    path = tmp_path / "s.toml"
    if text is not None:
        path.write_text(text)
    with pytest.raises(ConfigError, match=words):
        load_scenario(path)


def test_unknown_scenario_name_lists_the_builtins() -> None:
    with pytest.raises(ConfigError, match="paper-300mm") as info:
        load_scenario("paper-301mm")
    assert info.value.key == "scenario"


def _scenario() -> Scenario:
    return parse_scenario(_with("controller.k_d", 2.0))


@pytest.mark.parametrize(("change", "check"), [
    (lambda s: s.with_changes(controller_kind="pid"),
     lambda s: (s.controller.kind, s.controller.preset, dict(s.controller.overrides))
     == ("pid", None, {})),
    (lambda s: s.with_changes(controller_kind="pid", preset="tuned-1ms"),
     lambda s: s.controller.preset == "tuned-1ms"),
    (lambda s: s.with_changes(preset="tuned-1ms", period_s=0.001),
     lambda s: (s.controller.preset, s.controller.period_s, s.controller.overrides["k_d"])
     == ("tuned-1ms", 0.001, 2.0)),
    (lambda s: s.with_changes(computation_delay=True), lambda s: s.plant.computation_delay),
    (lambda s: s.with_changes(rig_overrides={"valve": {"null_bias_fraction": 0.002},
                                             "cylinder": {"moving_mass_kg": 300.0}}),
     lambda s: s.plant.overrides == {"valve": {"overlap_fraction": 0.005,
                                               "null_bias_fraction": 0.002},
                                     "cylinder": {"moving_mass_kg": 300.0}}),
])
def test_command_line_changes_apply_on_top_of_the_scenario(
        change: Callable[[Scenario], Scenario], check: Callable[[Scenario], bool]) -> None:
    original = _scenario()
    assert check(change(original))
    assert original == _scenario()


def test_rig_override_file_is_checked_key_by_key(tmp_path: Path) -> None:
    good = tmp_path / "rig.toml"
    good.write_text("[cylinder]\nmoving_mass_kg = 300.0\n")
    assert load_rig_overrides(good) == {"cylinder": {"moving_mass_kg": 300.0}}
    bad = tmp_path / "bad.toml"
    bad.write_text("[cylinder]\nmoving_mass = 300.0\n")
    with pytest.raises(ConfigError) as info:
        load_rig_overrides(bad)
    assert info.value.key == "cylinder.moving_mass"
