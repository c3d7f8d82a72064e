"""Rig parameters: typed, validated, frozen, one dataclass per TOML section.

The keys are exactly those of ``rig-reference.toml`` (shipped next to this module
as the default). :func:`load_rig_params` layers, in this order: the shipped
defaults, an optional TOML file, an optional mapping of overrides with the same
sections (any subset of keys). Every value is checked when a section is built —
also through :func:`dataclasses.replace`, so a scenario that scales a value
(``replace(p, cylinder=replace(p.cylinder, moving_mass_kg=300.0))``) cannot build
an impossible rig. A bad value raises :class:`~asmcd.errors.ConfigError` naming the
dotted key (``valve.overlap_fraction``); callers may prefix it
(``plant.valve.overlap_fraction``), see :func:`prefixed`.

SI units throughout; pressures are absolute.
"""

from __future__ import annotations

import copy
import difflib
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any, ClassVar

from asmcd.errors import ConfigError

__all__ = [
    "SECTIONS",
    "CylinderParams",
    "EncoderParams",
    "FluidParams",
    "FrictionParams",
    "RigParams",
    "ValveParams",
    "apply_overrides",
    "load_rig_params",
    "prefixed",
    "rig_params_from_mapping",
]

_DEFAULT_RESOURCE = "rig-reference.toml"


def _bound(
    *,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
) -> Any:
    """A dataclass field carrying its admissible range (checked in ``__post_init__``)."""
    return field(metadata={"gt": gt, "ge": ge, "lt": lt, "le": le})


class _Section:
    """Shared checks: exact types, finiteness, per-field bounds, then relations."""

    SECTION: ClassVar[str] = ""

    def __post_init__(self) -> None:
        for f in fields(self):  # type: ignore[arg-type]
            key = f"{self.SECTION}.{f.name}"
            value = getattr(self, f.name)
            if f.type in ("int", int):
                if isinstance(value, bool) or not isinstance(value, int):
                    raise ConfigError(key, f"must be an integer, got {value!r}")
                number: float = value
            else:
                if isinstance(value, bool) or not isinstance(value, int | float):
                    raise ConfigError(key, f"must be a number, got {value!r}")
                number = float(value)
                if not math.isfinite(number):
                    raise ConfigError(key, f"must be finite, got {value!r}")
                object.__setattr__(self, f.name, number)
            md = f.metadata
            if md.get("gt") is not None and not number > md["gt"]:
                raise ConfigError(key, f"must be > {md['gt']:g}, got {number:g}")
            if md.get("ge") is not None and not number >= md["ge"]:
                raise ConfigError(key, f"must be >= {md['ge']:g}, got {number:g}")
            if md.get("lt") is not None and not number < md["lt"]:
                raise ConfigError(key, f"must be < {md['lt']:g}, got {number:g}")
            if md.get("le") is not None and not number <= md["le"]:
                raise ConfigError(key, f"must be <= {md['le']:g}, got {number:g}")
        self._check_relations()

    def _check_relations(self) -> None:
        """Constraints between keys of one section (overridden where there are any)."""

    def to_dict(self) -> dict[str, float | int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}  # type: ignore[arg-type]


@dataclass(frozen=True, slots=True)
class CylinderParams(_Section):
    """Single-rod cylinder; x = 0 is the rod fully retracted (cap end), x = stroke_m extended."""

    SECTION: ClassVar[str] = "cylinder"
    bore_m: float = _bound(gt=0.0)
    rod_m: float = _bound(ge=0.0)
    stroke_m: float = _bound(gt=0.0)
    dead_volume_a_m3: float = _bound(gt=0.0)
    dead_volume_b_m3: float = _bound(gt=0.0)
    moving_mass_kg: float = _bound(gt=0.0)
    leakage_m3_per_s_pa: float = _bound(ge=0.0)
    end_stop_stiffness_n_per_m: float = _bound(gt=0.0)
    end_stop_damping_n_s_per_m: float = _bound(ge=0.0)

    def _check_relations(self) -> None:
        if self.rod_m >= self.bore_m:
            raise ConfigError(f"{self.SECTION}.rod_m",
                              f"must be < cylinder.bore_m ({self.bore_m:g} m), got {self.rod_m:g}")

    @property
    def area_a_m2(self) -> float:
        """Piston (cap-side, chamber A) area."""
        return math.pi / 4.0 * self.bore_m**2

    @property
    def area_b_m2(self) -> float:
        """Annulus (rod-side, chamber B) area."""
        return math.pi / 4.0 * (self.bore_m**2 - self.rod_m**2)


@dataclass(frozen=True, slots=True)
class FluidParams(_Section):
    """Supply, return and oil; pressures absolute."""

    SECTION: ClassVar[str] = "fluid"
    supply_pressure_pa: float = _bound(gt=0.0)
    tank_pressure_pa: float = _bound(ge=0.0)
    bulk_modulus_pa: float = _bound(gt=0.0)
    density_kg_per_m3: float = _bound(gt=0.0)
    laminar_below_pa: float = _bound(gt=0.0)

    def _check_relations(self) -> None:
        if self.tank_pressure_pa >= self.supply_pressure_pa:
            raise ConfigError(
                f"{self.SECTION}.tank_pressure_pa",
                f"must be < fluid.supply_pressure_pa ({self.supply_pressure_pa:g} Pa), "
                f"got {self.tank_pressure_pa:g}")


@dataclass(frozen=True, slots=True)
class ValveParams(_Section):
    """Critically centred 4/3 servo valve; spool normalised to +-1 of full stroke."""

    SECTION: ClassVar[str] = "valve"
    rated_flow_m3_per_s: float = _bound(gt=0.0)
    rated_pressure_drop_pa: float = _bound(gt=0.0)
    natural_frequency_hz: float = _bound(gt=0.0)
    damping_ratio: float = _bound(gt=0.0)
    overlap_fraction: float = _bound(ge=0.0, lt=1.0)
    null_bias_fraction: float = _bound(gt=-1.0, lt=1.0)
    discharge_coefficient: float = _bound(gt=0.0, le=1.0)


@dataclass(frozen=True, slots=True)
class FrictionParams(_Section):
    """Stribeck friction per direction; forces are non-negative magnitudes."""

    SECTION: ClassVar[str] = "friction"
    coulomb_pos_n: float = _bound(ge=0.0)
    coulomb_neg_n: float = _bound(ge=0.0)
    breakaway_pos_n: float = _bound(ge=0.0)
    breakaway_neg_n: float = _bound(ge=0.0)
    stribeck_velocity_m_per_s: float = _bound(gt=0.0)
    coulomb_velocity_m_per_s: float = _bound(gt=0.0)
    viscous_n_s_per_m: float = _bound(ge=0.0)

    def _check_relations(self) -> None:
        for side in ("pos", "neg"):
            breakaway = getattr(self, f"breakaway_{side}_n")
            coulomb = getattr(self, f"coulomb_{side}_n")
            if breakaway < coulomb:
                raise ConfigError(
                    f"{self.SECTION}.breakaway_{side}_n",
                    f"must be >= friction.coulomb_{side}_n ({coulomb:g} N), got {breakaway:g}")


@dataclass(frozen=True, slots=True)
class EncoderParams(_Section):
    """Linear encoder as the readout delivers it."""

    SECTION: ClassVar[str] = "encoder"
    resolution_m: float = _bound(gt=0.0)
    noise_counts: int = _bound(ge=0)


_SECTION_TYPES: dict[str, type[_Section]] = {
    "cylinder": CylinderParams,
    "fluid": FluidParams,
    "valve": ValveParams,
    "friction": FrictionParams,
    "encoder": EncoderParams,
}
SECTIONS: tuple[str, ...] = tuple(_SECTION_TYPES)


@dataclass(frozen=True, slots=True)
class RigParams:
    """The whole rig: one validated section per TOML table."""

    cylinder: CylinderParams
    fluid: FluidParams
    valve: ValveParams
    friction: FrictionParams
    encoder: EncoderParams

    def __post_init__(self) -> None:
        for name, section_type in _SECTION_TYPES.items():
            if not isinstance(getattr(self, name), section_type):
                raise ConfigError(name, f"must be a {section_type.__name__}")

    def to_dict(self) -> dict[str, dict[str, float | int]]:
        """Plain nested dict (TOML/JSON-ready), the inverse of :func:`rig_params_from_mapping`."""
        return {name: getattr(self, name).to_dict() for name in SECTIONS}


def prefixed(prefix: str, err: ConfigError) -> ConfigError:
    """The same error with its key under ``prefix`` (``valve.x`` -> ``plant.valve.x``)."""
    key = f"{prefix}.{err.key}" if err.key else prefix
    return ConfigError(key, err.reason)


def _unknown(what: str, word: str, options: list[str]) -> str:
    close = difflib.get_close_matches(word, options, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return f"unknown {what}{hint}; expected one of {', '.join(options)}"


def _merge(base: dict[str, dict[str, Any]], layer: Mapping[str, Any]) -> None:
    """Overlay ``layer`` (sections -> keys -> values) onto ``base``, rejecting unknown names."""
    for section, table in layer.items():
        if section not in _SECTION_TYPES:
            raise ConfigError(str(section), _unknown("section", str(section), list(SECTIONS)))
        if not isinstance(table, Mapping):
            raise ConfigError(section, f"must be a table of keys, got {table!r}")
        known = [f.name for f in fields(_SECTION_TYPES[section])]  # type: ignore[arg-type]
        for key, value in table.items():
            if key not in known:
                raise ConfigError(f"{section}.{key}", _unknown("key", str(key), known))
            base.setdefault(section, {})[key] = value


def rig_params_from_mapping(data: Mapping[str, Any]) -> RigParams:
    """Build from a complete nested mapping (every section, every key)."""
    sections: dict[str, _Section] = {}
    checked: dict[str, dict[str, Any]] = {}
    _merge(checked, data)
    for name, section_type in _SECTION_TYPES.items():
        table = checked.get(name, {})
        missing = [f.name for f in fields(section_type) if f.name not in table]  # type: ignore[arg-type]
        if missing:
            raise ConfigError(f"{name}.{missing[0]}", "missing")
        sections[name] = section_type(**table)
    return RigParams(**sections)  # type: ignore[arg-type]


@cache
def _default_table() -> dict[str, dict[str, Any]]:
    text = resources.files("asmcd.sim").joinpath(_DEFAULT_RESOURCE).read_text(encoding="utf-8")
    return tomllib.loads(text)


def _read_toml(path: str | Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except OSError as err:
        raise ConfigError(str(path), f"cannot read rig parameters: {err.strerror or err}") from err
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(str(path), f"not valid TOML: {err}") from err


def load_rig_params(
    overrides: Mapping[str, Any] | None = None,
    path: str | Path | None = None,
) -> RigParams:
    """Shipped defaults, then the TOML file at ``path``, then ``overrides``.

    ``overrides`` has the file's shape: ``{"valve": {"overlap_fraction": 0.005}}``.
    Unknown section or key, wrong type, non-finite or impossible value ->
    :class:`ConfigError` naming the dotted key.
    """
    data = copy.deepcopy(_default_table())
    if path is not None:
        _merge(data, _read_toml(path))
    if overrides:
        _merge(data, overrides)
    return rig_params_from_mapping(data)


def apply_overrides(params: RigParams, overrides: Mapping[str, Any]) -> RigParams:
    """``params`` with some keys replaced (same shape and checks as in :func:`load_rig_params`)."""
    data: dict[str, dict[str, Any]] = dict(params.to_dict())
    _merge(data, overrides)
    return rig_params_from_mapping(data)
