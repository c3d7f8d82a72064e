"""The lock-step experiment runner: one scenario, in virtual time, as fast as the CPU goes.

Per cycle ``k`` at ``t_k = k T`` (``T`` the controller period)::

    measured   = io.measure()                      encoder reading of the plant
    x, v       = estimator.update(measured, t_k)
    x_d, v_d, a_d = reference.sample(t_k)
    u_k        = controller.update(x_d, v_d, a_d, x, v)
    io.actuate(u_k (or u_(k-1) with computation_delay), T)   held for one period

The command computed at ``k`` is applied at ``k`` (the controller's computation
takes no time), or with ``computation_delay`` from ``k + 1``: one period late, as
on a rig whose loop sends the command at the *next* deadline; the first cycle then
applies 0 (valve at null). The run has ``n = ceil(duration / T)`` cycles; the error
for the metrics is the TRUE plant position minus ``x_d``, sampled at every ``t_k``
and once more at ``t_n`` (see :mod:`asmcd.sim.metrics`).

The seam for other I/O paths is :class:`CycleIo`: :class:`DirectIo` joins plant and
controller directly (``io = "direct"``); a drivers path (valve and encoder
emulators over their protocols, a virtual clock) supplies its own ``measure`` and
``actuate`` and leaves the rest of the runner as it is.

Hot path: the loop body is plain calls and float arithmetic; per-cycle values go
into preallocated ``array('d')`` buffers by index (no allocation, no formatting,
no I/O); metrics and telemetry are built with numpy after the loop. Wall time is
``time.perf_counter`` around the loop only (plant, controller and scenario are
built before the clock starts).
"""

from __future__ import annotations

import math
import time
from array import array
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from asmcd.control import Controller, make_controller, preset_names, resolve_preset
from asmcd.errors import ConfigError
from asmcd.estimate import VelocityEstimator
from asmcd.sim.metrics import (
    FloatArray,
    SegmentMetrics,
    TrackingMetrics,
    segment_metrics,
    tracking_metrics,
)
from asmcd.sim.params import RigParams, prefixed
from asmcd.sim.plant import Plant, make_plant
from asmcd.sim.scenario import (
    RigOverrides,
    Scenario,
    check_within_stroke,
    rig_params,
)
from asmcd.trajectory import Reference


class CycleIo(Protocol):
    """How one cycle reaches the plant: read the encoder, apply a command for a period."""

    name: str

    def measure(self) -> float:
        """The position reading the controller gets this cycle (m)."""
        ...

    def actuate(self, u: float, duration_s: float) -> None:
        """Apply command ``u`` and let ``duration_s`` (one period) of virtual time pass."""
        ...


class DirectIo:
    """Plant and controller joined directly, no device protocols.

    ``measure`` and ``actuate`` are the plant's own bound methods: no extra call
    layer on the hot path.
    """

    name = "direct"

    def __init__(self, plant: Plant) -> None:
        self.measure: Callable[[], float] = plant.measured_position_m
        self.actuate: Callable[[float, float], None] = plant.advance


@dataclass
class SimRig:
    """Everything a run is built from; :func:`build_rig` makes it from a scenario."""

    scenario: Scenario
    params: RigParams
    plant: Plant
    controller: Controller
    estimator: VelocityEstimator
    reference: Reference
    preset: str

    @property
    def period_s(self) -> float:
        return self.scenario.controller.period_s


@dataclass
class RunResult:
    """What a run measured. ``telemetry`` is filled only when asked for."""

    scenario: str
    controller: str
    preset: str
    plant: str
    period_s: float
    computation_delay: bool
    io: str
    cycles: int
    sim_time_s: float
    wall_time_s: float
    overall: TrackingMetrics
    moves: list[SegmentMetrics]
    params_final: dict[str, float]
    telemetry: dict[str, FloatArray] = field(default_factory=dict)

    @property
    def real_time_factor(self) -> float:
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0.0 else math.inf

    def summary(self) -> dict[str, Any]:
        """The JSON-ready summary (``asmcd sim --json``)."""
        return {
            "scenario": self.scenario,
            "controller": self.controller,
            "preset": self.preset,
            "plant": self.plant,
            "period_s": self.period_s,
            "computation_delay": self.computation_delay,
            "io": self.io,
            "cycles": self.cycles,
            "sim_time_s": self.sim_time_s,
            "wall_time_s": self.wall_time_s,
            "real_time_factor": self.real_time_factor,
            **self.overall.as_dict(),
            "params_final": self.params_final,
            "moves": [m.as_dict() for m in self.moves],
        }


def build_rig(scenario: Scenario) -> SimRig:
    """Plant, controller, estimator and reference for ``scenario`` (all reset to its start)."""
    params = rig_params(scenario.plant.overrides)
    check_within_stroke(scenario, params.cylinder.stroke_m)
    ctrl = scenario.controller
    preset = resolve_preset(ctrl.kind, ctrl.period_s, ctrl.preset)
    controller = make_controller(ctrl.kind, ctrl.period_s, preset.name, ctrl.overrides)
    try:
        plant = make_plant(scenario.plant.model, params, scenario.seed,
                           **scenario.plant.options)
    except ConfigError as err:
        raise prefixed("plant", err) from err
    estimator = VelocityEstimator(ctrl.period_s, params.encoder.resolution_m)
    return SimRig(scenario, params, plant, controller, estimator, scenario.trajectory(),
                  preset.name)


def run_scenario(scenario: Scenario, *, telemetry: bool = False,
                 io: CycleIo | None = None) -> RunResult:
    """Build the rig and run ``scenario`` to the end of its reference."""
    return run_rig(build_rig(scenario), telemetry=telemetry, io=io)


def run_rig(rig: SimRig, *, telemetry: bool = False, io: CycleIo | None = None) -> RunResult:
    """Run a built rig lock-step (see the module docstring); ``io`` defaults to direct."""
    scenario = rig.scenario
    period_s = rig.period_s
    plant = rig.plant
    controller = rig.controller
    estimator = rig.estimator
    reference = rig.reference
    cycle_io: CycleIo = DirectIo(plant) if io is None else io
    n = max(1, math.ceil(reference.duration_s / period_s - 1e-9))
    delay = scenario.plant.computation_delay

    plant.reset(scenario.start_position_m)
    controller.reset()
    estimator.reset(plant.measured_position_m())

    zeros = bytes(8 * n)
    x_true, v_true, x_meas, x_est, v_est, x_d, v_d, a_d, u_out, u_applied = (
        array("d", zeros) for _ in range(10))
    saturated = array("b", bytes(n))
    estimate_names = tuple(controller.params()) if telemetry else ()
    estimates = tuple(array("d", zeros) for _ in estimate_names)

    measure = cycle_io.measure
    actuate = cycle_io.actuate
    est_update = estimator.update
    ref_sample = reference.sample
    ctrl_update = controller.update
    ctrl_params = controller.params
    pending_u = 0.0

    started = time.perf_counter()
    for k in range(n):
        t_s = k * period_s
        measured = measure()
        x, v = est_update(measured, t_s)
        xd, vd, ad = ref_sample(t_s)
        u = ctrl_update(xd, vd, ad, x, v)
        x_true[k] = plant.position_m
        v_true[k] = plant.velocity_m_per_s
        x_meas[k] = measured
        x_est[k] = x
        v_est[k] = v
        x_d[k] = xd
        v_d[k] = vd
        a_d[k] = ad
        u_out[k] = u
        saturated[k] = controller.saturated
        if estimates:
            for buffer, value in zip(estimates, ctrl_params().values(), strict=False):
                buffer[k] = value
        if delay:
            applied = pending_u
            pending_u = u
        else:
            applied = u
        u_applied[k] = applied
        actuate(applied, period_s)
    end_x_true = plant.position_m
    wall_time_s = time.perf_counter() - started

    end_x_d = reference.sample(n * period_s)[0]
    error = np.empty(n + 1)
    error[:n] = np.frombuffer(x_true, dtype=np.float64) - np.frombuffer(x_d, dtype=np.float64)
    error[n] = end_x_true - end_x_d
    command = np.frombuffer(u_out, dtype=np.float64)
    sat = np.frombuffer(saturated, dtype=np.int8).astype(bool)

    result = RunResult(
        scenario=scenario.name,
        controller=scenario.controller.kind,
        preset=rig.preset,
        plant=scenario.plant.model,
        period_s=period_s,
        computation_delay=delay,
        io=cycle_io.name,
        cycles=n,
        sim_time_s=n * period_s,
        wall_time_s=wall_time_s,
        overall=tracking_metrics(error, command, sat),
        moves=segment_metrics(error, command, sat, period_s, reference.segment_end_times_s,
                              reference.segment_targets_m),
        params_final=dict(controller.params()),
    )
    if telemetry:
        def arr(buffer: array[float]) -> FloatArray:
            return np.frombuffer(buffer, dtype=np.float64).copy()

        result.telemetry = {
            "t_s": np.arange(n, dtype=np.float64) * period_s,
            "x_d_m": arr(x_d), "v_d_m_per_s": arr(v_d), "a_d_m_per_s2": arr(a_d),
            "x_true_m": arr(x_true), "v_true_m_per_s": arr(v_true),
            "x_meas_m": arr(x_meas), "x_est_m": arr(x_est), "v_est_m_per_s": arr(v_est),
            "e_m": error[:n].copy(), "u": command.copy(), "u_applied": arr(u_applied),
            "saturated": sat.astype(np.float64),
            **{f"p_{name}": arr(buf) for name, buf in zip(estimate_names, estimates, strict=True)},
            "t_end_s": np.array([n * period_s]), "x_true_end_m": np.array([end_x_true]),
            "x_d_end_m": np.array([end_x_d]),
        }
    return result


def write_telemetry(result: RunResult, path: str | Path) -> None:
    """Write the per-cycle arrays of ``result`` (run with ``telemetry=True``) as ``.npz``."""
    if not result.telemetry:
        raise ConfigError("telemetry", "the run recorded no telemetry (run with telemetry=True)")
    try:
        with open(path, "wb") as handle:
            np.savez(handle, **result.telemetry)  # type: ignore[arg-type]
    except OSError as err:
        raise ConfigError("telemetry", f"cannot write {path}: {err.strerror or err}") from err


# ---------------------------------------------------------------------------
# ASMC against PID, nominal and on a changed plant
# ---------------------------------------------------------------------------

CHANGED_PLANT = ("moving mass x3, Coulomb and breakaway friction x2, "
                 "valve overlap 0.005, null bias 0.002")
"""What :func:`changed_plant_overrides` changes, for reports."""


def changed_plant_overrides(scenario: Scenario) -> dict[str, dict[str, Any]]:
    """Overrides that turn ``scenario``'s rig into the changed plant of :data:`CHANGED_PLANT`.

    Mass and friction are scaled from the scenario's own rig (its overrides included);
    the valve null values are set.
    """
    params = rig_params(scenario.plant.overrides)
    f = params.friction
    return {
        "cylinder": {"moving_mass_kg": 3.0 * params.cylinder.moving_mass_kg},
        "friction": {"coulomb_pos_n": 2.0 * f.coulomb_pos_n,
                     "coulomb_neg_n": 2.0 * f.coulomb_neg_n,
                     "breakaway_pos_n": 2.0 * f.breakaway_pos_n,
                     "breakaway_neg_n": 2.0 * f.breakaway_neg_n},
        "valve": {"overlap_fraction": 0.005, "null_bias_fraction": 0.002},
    }


@dataclass(frozen=True)
class Comparison:
    """ASMC and PID on one scenario and plant; ratios are PID / ASMC (> 1: ASMC better)."""

    scenario: str
    plant: str
    asmc: RunResult
    pid: RunResult

    def ratios(self) -> dict[str, float]:
        def ratio(name: str) -> float:
            a = float(getattr(self.asmc.overall, name))
            p = float(getattr(self.pid.overall, name))
            return p / a if a > 0.0 else math.inf

        return {name: ratio(name) for name in
                ("max_abs_error_m", "rms_error_m", "final_abs_error_m")}

    def summary(self) -> dict[str, Any]:
        return {"scenario": self.scenario, "plant": self.plant,
                "asmc": self.asmc.summary(), "pid": self.pid.summary(),
                "pid_over_asmc": self.ratios()}


def with_controller(scenario: Scenario, kind: str) -> Scenario:
    """``scenario`` run by controller ``kind``; a preset of the same name is kept if it has one.

    (``paper-300mm`` names the ASMC preset ``paper``; the PID has none of that name
    and runs its tuned preset nearest the period.)
    """
    preset = scenario.controller.preset
    keep = preset is not None and preset in preset_names(kind)
    return scenario.with_changes(controller_kind=kind, preset=preset if keep else None)


def compare(scenario: Scenario, *, changed_plant: bool = False,
            rig_overrides: RigOverrides | None = None) -> Comparison:
    """Run ``scenario`` with ASMC and with PID, on its own plant or the changed one.

    Both run their tuned preset nearest the period (tuned against tuned): a scenario
    naming the ``paper`` preset is compared as the tuned ASMC; ``asmcd sim`` on the
    scenario itself reports the paper preset's figures.
    """
    base = scenario.with_changes(rig_overrides=rig_overrides)
    if changed_plant:
        base = base.with_changes(rig_overrides=changed_plant_overrides(base))
    label = "changed" if changed_plant else "nominal"
    asmc = with_controller(base, "asmc")
    tuned = resolve_preset("asmc", base.controller.period_s, None).name
    asmc = asmc.with_changes(preset=tuned)
    return Comparison(scenario.name, label, run_scenario(asmc),
                      run_scenario(with_controller(base, "pid")))

