"""The lock-step runner's bookkeeping, on fakes whose every value is predictable."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import pytest

from asmcd.estimate import VelocityEstimator
from asmcd.sim.params import load_rig_params
from asmcd.sim.runner import SimRig, changed_plant_overrides, run_rig, with_controller
from asmcd.sim.scenario import load_scenario, parse_scenario

PERIOD_S = 0.01


class IntegratorPlant:
    """x' = u exactly; the encoder reads ``bias_m`` high (so true != measured)."""

    def __init__(self, bias_m: float = 1e-3) -> None:
        self.bias_m = bias_m
        self._x = 0.0
        self.applied: list[float] = []

    def reset(self, position_m: float) -> None:
        self._x = position_m
        self.applied.clear()

    def advance(self, u: float, duration_s: float) -> None:
        self.applied.append(u)
        self._x += u * duration_s

    @property
    def position_m(self) -> float:
        return self._x

    @property
    def velocity_m_per_s(self) -> float:
        return self.applied[-1] if self.applied else 0.0

    @property
    def spool_position(self) -> float:
        return float("nan")

    def measured_position_m(self) -> float:
        return self._x + self.bias_m

    def telemetry(self) -> dict[str, float]:
        return {}


class CountingController:
    """Outputs ``u_k = offset + k`` (cycle count), saturated on every third cycle."""

    def __init__(self, offset: float = 0.0) -> None:
        self.period_s = PERIOD_S
        self.saturated = False
        self.offset = offset
        self.calls = 0
        self.seen: list[tuple[float, float, float, float, float]] = []

    def update(self, x_d_m: float, v_d_m_per_s: float, a_d_m_per_s2: float,
               position_m: float, velocity_m_per_s: float) -> float:
        self.seen.append((x_d_m, v_d_m_per_s, a_d_m_per_s2, position_m, velocity_m_per_s))
        u = self.offset + self.calls
        self.saturated = self.calls % 3 == 2
        self.calls += 1
        return u

    def reset(self) -> None:
        self.calls = 0
        self.seen.clear()

    def components(self) -> dict[str, float]:
        return {}

    def params(self) -> dict[str, float]:
        return {"m_hat": 0.5 * self.calls}

    def set_params(self, values: Mapping[str, float]) -> None:
        raise NotImplementedError

    def reset_params(self) -> None:
        raise NotImplementedError


SCENARIO: dict[str, Any] = {
    "name": "fake",
    "start_position_m": 0.1,
    "controller": {"period_s": PERIOD_S},
    "moves": [{"to_m": 0.2, "duration_s": 0.5, "dwell_s": 0.25},
              {"to_m": 0.15, "duration_s": 0.25}],
}


def _rig(delay: bool = False, offset: float = 0.0) -> tuple[SimRig, IntegratorPlant,
                                                              CountingController]:
    doc = {**SCENARIO, "plant": {"computation_delay": delay}}
    scenario = parse_scenario(doc)
    plant = IntegratorPlant()
    controller = CountingController(offset)
    rig = SimRig(scenario, load_rig_params(), plant, controller,
                 VelocityEstimator(PERIOD_S, 5e-6), scenario.trajectory(), "fake")
    return rig, plant, controller


def test_run_has_one_cycle_per_period_of_the_reference() -> None:
    rig, plant, controller = _rig()
    result = run_rig(rig)
    assert result.cycles == 100 and result.sim_time_s == pytest.approx(1.0)
    assert controller.calls == 100 and len(plant.applied) == 100
    assert result.io == "direct" and result.preset == "fake"


def test_command_is_applied_in_its_own_cycle_without_delay() -> None:
    rig, plant, _ = _rig(delay=False)
    run_rig(rig)
    assert plant.applied == [float(k) for k in range(100)]


def test_computation_delay_applies_each_command_one_period_late() -> None:
    rig, plant, _ = _rig(delay=True)
    result = run_rig(rig)
    assert plant.applied == [0.0] + [float(k) for k in range(99)]
    assert result.computation_delay


def test_controller_sees_the_reference_at_cycle_time_and_the_estimated_measurement() -> None:
    rig, _, controller = _rig(offset=0.0)
    run_rig(rig)
    for k in (0, 13, 50, 99):
        x_d, v_d, a_d = rig.reference.sample(k * PERIOD_S)
        assert controller.seen[k][:3] == (x_d, v_d, a_d)
    # first estimate is the (biased) reading at the start, not the true position
    assert controller.seen[0][3] == pytest.approx(0.1 + 1e-3)


def test_errors_use_the_true_position_and_commands_are_reported_raw() -> None:
    rig, _, _ = _rig(offset=-0.2)   # commands -0.2, 0.8, 1.8, ...: a known path
    result = run_rig(rig, telemetry=True)
    tm = result.telemetry
    x_true = 0.1 + np.concatenate(([0.0], np.cumsum(-0.2 + np.arange(99)) * PERIOD_S))
    np.testing.assert_allclose(tm["x_true_m"], x_true, atol=1e-12)
    np.testing.assert_allclose(tm["x_meas_m"], x_true + 1e-3, atol=1e-12)
    np.testing.assert_array_equal(tm["e_m"], tm["x_true_m"] - tm["x_d_m"])
    end_error = abs(float(tm["x_true_end_m"][0]) - 0.15)
    assert result.overall.max_abs_error_m == pytest.approx(
        max(np.abs(tm["e_m"]).max(), end_error))
    assert result.overall.final_abs_error_m == pytest.approx(end_error)
    assert result.overall.max_abs_command == pytest.approx(99.0 - 0.2)
    assert result.overall.saturated_fraction == pytest.approx(33 / 100)
    assert result.params_final == {"m_hat": 50.0}
    np.testing.assert_allclose(tm["p_m_hat"], 0.5 * (np.arange(100) + 1))


def test_each_move_owns_its_dwell_and_its_final_error_is_where_the_dwell_ends() -> None:
    rig, _, _ = _rig()
    result = run_rig(rig, telemetry=True)
    e = result.telemetry["e_m"]
    first, second = result.moves
    assert (first.index, first.to_m, first.start_s, first.end_s) == (0, 0.2, 0.0, 0.75)
    assert (second.to_m, second.start_s, second.end_s) == (0.15, 0.75, 1.0)
    assert first.metrics.final_abs_error_m == pytest.approx(abs(e[75]))
    assert first.metrics.max_abs_error_m == pytest.approx(np.abs(e[:76]).max())
    assert first.metrics.rms_error_m == pytest.approx(np.sqrt(np.mean(e[:76] ** 2)))
    assert first.metrics.max_abs_command == pytest.approx(74.0)
    assert second.metrics.max_abs_command == pytest.approx(99.0)


def test_telemetry_arrays_are_per_cycle() -> None:
    rig, _, _ = _rig(delay=True)
    tm = run_rig(rig, telemetry=True).telemetry
    for name in ("t_s", "x_d_m", "v_d_m_per_s", "x_true_m", "x_meas_m", "v_est_m_per_s",
                 "e_m", "u", "u_applied", "saturated"):
        assert tm[name].shape == (100,), name
    np.testing.assert_array_equal(tm["u_applied"][1:], tm["u"][:-1])
    assert tm["t_s"][-1] == pytest.approx(0.99)


def test_changed_plant_scales_mass_and_friction_and_sets_the_valve_null() -> None:
    scenario = parse_scenario({**SCENARIO, "plant": {"cylinder": {"moving_mass_kg": 50.0}}})
    changed = changed_plant_overrides(scenario)
    base = load_rig_params().friction
    assert changed["cylinder"] == {"moving_mass_kg": 150.0}
    assert changed["friction"]["coulomb_pos_n"] == 2.0 * base.coulomb_pos_n
    assert changed["friction"]["breakaway_neg_n"] == 2.0 * base.breakaway_neg_n
    assert changed["valve"] == {"overlap_fraction": 0.005, "null_bias_fraction": 0.002}


def test_switching_controller_kind_keeps_a_preset_only_if_that_kind_has_it() -> None:
    paper = load_scenario("paper-300mm")                 # ASMC preset "paper"
    assert with_controller(paper, "pid").controller.preset is None
    tuned = load_scenario("paper-300mm-1khz")            # "tuned-1ms" exists for both
    assert with_controller(tuned, "pid").controller.preset == "tuned-1ms"
    assert with_controller(tuned, "asmc") == tuned
