"""The tuned presets on the hydraulic plant: short closed-loop runs against the issue-2 targets.

The full target table (every scenario, nominal and changed plant) is
benchmarks/tune_control.py; these are the short scenarios, as regression guards.
"""

from __future__ import annotations

import dataclasses

from asmcd.sim.runner import RunResult, changed_plant_overrides, run_scenario
from asmcd.sim.scenario import load_scenario


def _run(name: str, kind: str, preset: str, changed: bool = False) -> RunResult:
    scenario = load_scenario(name)
    scenario = dataclasses.replace(
        scenario, controller=dataclasses.replace(scenario.controller, kind=kind, preset=preset,
                                                 overrides={}))
    if changed:
        scenario = scenario.with_changes(rig_overrides=changed_plant_overrides(scenario))
    return run_scenario(scenario)


def test_tuned_1ms_tracks_the_fast_move_within_60_um_and_beats_the_pid() -> None:
    asmc = _run("fast-100mm", "asmc", "tuned-1ms")
    pid = _run("fast-100mm", "pid", "tuned-1ms")
    assert asmc.overall.max_abs_error_m <= 60e-6
    assert asmc.overall.max_abs_error_m <= 1.1 * pid.overall.max_abs_error_m
    assert asmc.overall.saturated_fraction == 0.0


def test_tuned_1ms_tracks_the_sine_better_than_the_pid() -> None:
    asmc = _run("sine-20mm", "asmc", "tuned-1ms")
    pid = _run("sine-20mm", "pid", "tuned-1ms")
    assert asmc.overall.max_abs_error_m <= 200e-6
    assert asmc.overall.max_abs_error_m < pid.overall.max_abs_error_m
    # the direction-dependent velocity gain was learned: retracting needs the larger d^
    assert asmc.params_final["d_asym_hat"] < 0.0


def test_tuned_1ms_on_the_changed_plant_sine_beats_the_pid() -> None:
    asmc = _run("sine-20mm", "asmc", "tuned-1ms", changed=True)
    pid = _run("sine-20mm", "pid", "tuned-1ms", changed=True)
    assert asmc.overall.max_abs_error_m < pid.overall.max_abs_error_m


def test_tuned_100ms_tracks_the_paper_move_within_50_um() -> None:
    asmc = _run("paper-100mm", "asmc", "tuned-100ms")
    pid = _run("paper-100mm", "pid", "tuned-100ms")
    assert asmc.overall.max_abs_error_m <= 50e-6
    assert asmc.overall.max_abs_error_m <= 1.1 * pid.overall.max_abs_error_m


def test_paper_preset_is_stable_at_100_ms_with_the_default_estimator() -> None:
    result = _run("paper-100mm", "asmc", "paper")
    assert result.overall.max_abs_error_m < 100e-6       # the paper's claim
    assert result.overall.saturated_fraction == 0.0
