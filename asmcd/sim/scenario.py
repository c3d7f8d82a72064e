"""Scenarios: what one simulated experiment runs, read strictly from TOML.

A scenario names the controller (kind, period, preset, gain overrides), the plant
(model, computation delay, model options, rig-parameter overrides by section) and
the reference: either ``[[moves]]`` (a :class:`~asmcd.trajectory.Program` from
``start_position_m``) or one ``[reference]`` table (``kind = "sine"``). Every value
is checked when the file is read; an unknown key or a bad value is a
:class:`~asmcd.errors.ConfigError` naming the dotted key
(``moves[2].average_speed_m_per_s: must be > 0``), array indices counting from 0.
Rig overrides are checked by building the rig parameters
(``plant.valve.overlap_fraction``), the controller section by building the
controller once (``controller.k_d``), the reference must stay inside the stroke.
Plant model options (``[plant] load_force_n = ...``) are checked by ``make_plant``
when the rig is built.

Built-in scenarios ship as package data in ``asmcd/scenarios/NAME.toml``;
:func:`load_scenario` takes a built-in name or a path.
"""

from __future__ import annotations

import dataclasses
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from asmcd.control import KINDS as CONTROLLER_KINDS
from asmcd.control import make_controller
from asmcd.errors import ConfigError
from asmcd.sim.params import RigParams, load_rig_params, prefixed
from asmcd.sim.plant import PLANT_MODELS
from asmcd.tables import Table, load_toml
from asmcd.trajectory import Move, Program, Reference, SineReference, read_move

REFERENCE_KINDS = ("sine",)

RigOverrides = Mapping[str, Mapping[str, Any]]


@dataclass(frozen=True)
class ControllerSpec:
    """``[controller]``: ``preset=None`` means the tuned preset nearest ``period_s``."""

    kind: str = "asmc"
    period_s: float = 0.001
    preset: str | None = None
    overrides: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class PlantSpec:
    """``[plant]``: ``overrides`` has the rig-reference shape (section -> key -> value).

    ``options`` are the other plain keys of ``[plant]``, passed to ``make_plant``
    (``load_force_n``, ``max_step_s``, ``backend``, ``ideal``...), which checks them
    when the rig is built.
    """

    model: str = "hydraulic"
    computation_delay: bool = False
    overrides: RigOverrides = field(default_factory=dict)
    options: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class SineSpec:
    """``[reference]`` with ``kind = "sine"``; see :class:`~asmcd.trajectory.SineReference`."""

    center_m: float
    amplitude_m: float
    frequency_hz: float
    duration_s: float
    ramp_s: float | None = None


@dataclass(frozen=True)
class Scenario:
    """One experiment. Exactly one of ``moves`` (non-empty) and ``reference`` is set."""

    name: str
    seed: int
    start_position_m: float
    controller: ControllerSpec
    plant: PlantSpec
    moves: tuple[Move, ...] = ()
    reference: SineSpec | None = None
    description: str = ""
    source: str = ""

    def trajectory(self) -> Reference:
        """The reference the controller tracks, starting at ``t = 0``."""
        if self.reference is not None:
            r = self.reference
            return SineReference(r.center_m, r.amplitude_m, r.frequency_hz, r.duration_s,
                                 r.ramp_s)
        return Program(self.start_position_m, self.moves)

    def with_changes(
        self,
        *,
        controller_kind: str | None = None,
        preset: str | None = None,
        period_s: float | None = None,
        computation_delay: bool | None = None,
        rig_overrides: RigOverrides | None = None,
    ) -> Scenario:
        """The scenario with command-line changes applied (``None`` keeps a setting).

        Switching the controller kind drops the gain overrides and the preset (they
        belong to the other kind): the new kind runs ``preset``, or its tuned preset
        nearest the period. ``rig_overrides`` are laid over the scenario's own, key
        by key. Values are checked when the rig is built.
        """
        ctrl = self.controller
        if controller_kind is not None and controller_kind != ctrl.kind:
            if controller_kind not in CONTROLLER_KINDS:
                raise ConfigError("controller.kind", f"must be one of {list(CONTROLLER_KINDS)}, "
                                                     f"got {controller_kind!r}")
            ctrl = ControllerSpec(controller_kind, ctrl.period_s, None, {})
        if period_s is not None:
            ctrl = dataclasses.replace(ctrl, period_s=period_s)
        if preset is not None:
            ctrl = dataclasses.replace(ctrl, preset=preset)
        plant = self.plant
        if computation_delay is not None:
            plant = dataclasses.replace(plant, computation_delay=computation_delay)
        if rig_overrides:
            plant = dataclasses.replace(
                plant, overrides=merge_rig_overrides(plant.overrides, rig_overrides))
        return dataclasses.replace(self, controller=ctrl, plant=plant)


def merge_rig_overrides(base: RigOverrides, layer: RigOverrides) -> dict[str, dict[str, Any]]:
    """``base`` with ``layer``'s keys laid over it, section by section."""
    merged = {section: dict(keys) for section, keys in base.items()}
    for section, keys in layer.items():
        merged.setdefault(section, {}).update(keys)
    return merged


def rig_params(overrides: RigOverrides, prefix: str = "plant") -> RigParams:
    """The reference rig with ``overrides``; errors named under ``prefix``."""
    try:
        return load_rig_params(overrides)
    except ConfigError as err:
        raise prefixed(prefix, err) from err


def check_within_stroke(scenario: Scenario, stroke_m: float) -> None:
    """Reject a reference that leaves the cylinder's stroke ``[0, stroke_m]``."""
    def check(key: str, position_m: float) -> None:
        if not 0.0 <= position_m <= stroke_m:
            raise ConfigError(key, f"{position_m:g} m is outside the stroke [0, {stroke_m:g}] m")

    check("start_position_m", scenario.start_position_m)
    for i, move in enumerate(scenario.moves):
        check(f"moves[{i}].to_m", move.to_m)
    if scenario.reference is not None:
        r = scenario.reference
        for extreme_m in (r.center_m - r.amplitude_m, r.center_m + r.amplitude_m):
            check("reference.amplitude_m", extreme_m)


def _controller(table: Table) -> ControllerSpec:
    kind = table.text("kind", "asmc", choices=CONTROLLER_KINDS)
    period_s = table.positive("period_s")
    preset = table.optional_text("preset")
    spec = ControllerSpec(kind, period_s, preset, table.rest())
    table.finish()
    make_controller(kind, period_s, preset, spec.overrides)  # names any bad gain or preset
    return spec


def _plant(table: Table) -> PlantSpec:
    model = table.text("model", "hydraulic", choices=PLANT_MODELS)
    delay = table.flag("computation_delay", False)
    rest = table.rest()
    overrides = {k: v for k, v in rest.items() if isinstance(v, Mapping)}
    options = {k: v for k, v in rest.items() if not isinstance(v, Mapping)}
    table.finish()
    return PlantSpec(model, delay, overrides, options)


def _reference(table: Table) -> SineSpec:
    table.text("kind", choices=REFERENCE_KINDS)
    spec = SineSpec(
        center_m=table.number("center_m"),
        amplitude_m=table.number("amplitude_m"),
        frequency_hz=table.number("frequency_hz"),
        duration_s=table.number("duration_s"),
        ramp_s=table.number("ramp_s") if "ramp_s" in table else None,
    )
    table.finish()
    return spec


def parse_scenario(data: Mapping[str, Any], *, default_name: str = "scenario",
                   source: str = "") -> Scenario:
    """Validate a parsed TOML document into a :class:`Scenario`."""
    top = Table(data)
    name = top.text("name", default_name)
    description = top.text("description", "")
    seed = top.integer("seed", 0, min=0)
    controller = _controller(top.table("controller", required=True))
    plant = _plant(top.table("plant"))
    params = rig_params(plant.overrides)
    has_moves, has_reference = "moves" in top, "reference" in top
    if has_moves == has_reference:
        raise ConfigError("moves", "give either [[moves]] or a [reference] table"
                          + (", not both" if has_moves else ""))
    moves: tuple[Move, ...] = ()
    reference: SineSpec | None = None
    if has_moves:
        moves = tuple(read_move(t) for t in top.tables("moves"))
        if not moves:
            raise ConfigError("moves", "at least one move is needed")
        start_m = top.number("start_position_m")
    else:
        reference = _reference(top.table("reference"))
        start_m = top.number("start_position_m", reference.center_m)
    top.finish()
    scenario = Scenario(name=name, seed=seed, start_position_m=start_m, controller=controller,
                        plant=plant, moves=moves, reference=reference,
                        description=description, source=source)
    try:
        scenario.trajectory()  # reference-level checks: the ramp fits, speeds give finite times
    except ConfigError as err:
        if reference is None:
            raise  # a Program names moves[i] itself
        raise prefixed("reference", err) from err
    check_within_stroke(scenario, params.cylinder.stroke_m)
    return scenario


def builtin_names() -> list[str]:
    """Names of the scenarios shipped in ``asmcd/scenarios``, sorted."""
    folder = resources.files("asmcd").joinpath("scenarios")
    return sorted(p.name.removesuffix(".toml") for p in folder.iterdir()
                  if p.name.endswith(".toml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A built-in scenario by name, or a scenario file by path."""
    text = str(name_or_path)
    if text in builtin_names():
        resource = resources.files("asmcd").joinpath("scenarios", f"{text}.toml")
        try:
            data = tomllib.loads(resource.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as err:
            raise ConfigError("scenario", f"built-in {text}: invalid TOML: {err}") from err
        return _parsed(data, text, f"built-in:{text}")
    path = Path(text)
    if path.suffix != ".toml" and not path.exists():
        raise ConfigError("scenario", f"unknown scenario {text!r}; built-in: "
                                      f"{', '.join(builtin_names())} (or a path to a .toml file)")
    return _parsed(load_toml(path, "scenario"), path.stem, str(path))


def _parsed(data: Mapping[str, Any], default_name: str, source: str) -> Scenario:
    try:
        return parse_scenario(data, default_name=default_name, source=source)
    except ConfigError as err:
        raise ConfigError(err.key, f"{err.reason} (in {source})") from err


def load_rig_overrides(path: str | Path) -> dict[str, dict[str, Any]]:
    """A ``--plant`` file: any subset of the rig-reference keys, checked like a scenario's."""
    data = load_toml(path, "plant")
    try:
        load_rig_params(data)
    except ConfigError as err:
        raise ConfigError(err.key, f"{err.reason} (in {path})") from err
    return {str(section): dict(keys) for section, keys in data.items()}
