"""Controller settings: typed configurations, their validation, and the named presets.

Two configurations, both frozen dataclasses whose field names are the override keys
of a scenario's ``[controller]`` table (``gamma_m``, ``p_gain``, ...):

* :class:`AsmcConfig` -- the adaptive sliding-mode controller of eq. 5-9;
* :class:`PidConfig` -- the PID + feed-forward baseline (LinuxCNC ``pid`` semantics).

Units inside are SI, and ``u`` is the normalised spool command in [-1, 1]
(CiA 408: 16384 = 100 % of the spool stroke). On a valve-controlled cylinder ``u``
is a flow command, not a force, so the "mass", "damping" and "Coulomb" estimates of
eq. 5 are *effective* parameters: ``d^`` is about 1 / velocity gain (s/m), ``m^``
about the valve and oil-column lag divided by the velocity gain (s^2/m), and
``F^c+`` / ``F^c-`` absorb the valve null bias and overlap (fractions of stroke).

The paper's own numbers (``paper`` preset) carry no units; :data:`PAPER_UNIT_READINGS`
names the possible readings and :func:`paper_gains` converts them exactly (the
derivation is in its docstring). The lead's reading, ``mm-percent``, is the default.

Preset choice without a name (:func:`nearest_tuned_preset`): the ``tuned-*`` preset
whose nominal period is nearest the requested period on a log scale; an exact tie
(10 ms lies as far from 1 ms as from 100 ms) goes to the *slower* preset, whose gains
are the more conservative ones.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from asmcd.errors import ConfigError

KEY_PREFIX = "controller"
"""Dotted prefix of every key named in a ConfigError raised here."""

ETA_SOURCES = ("desired", "reference", "measured")
"""Which velocity decides the friction switch eta (see :class:`AsmcConfig`)."""


def _key(name: str) -> str:
    return f"{KEY_PREFIX}.{name}"


# ---------------------------------------------------------------------------
# The nominal rig, reduced to the few numbers the tuning rules use
# ---------------------------------------------------------------------------

def velocity_gains_m_per_s(rated_flow_m3_per_s: float, rated_pressure_drop_pa: float,
                           supply_pressure_pa: float, tank_pressure_pa: float,
                           area_a_m2: float, area_b_m2: float) -> tuple[float, float]:
    """Rod speed at full spool opening, unloaded, extending and retracting (m/s per unit u).

    Critically centred 4/3 valve, rated-flow orifice law ``Q = K x sqrt(dp)`` with
    ``K = Q_rated / sqrt(dp_rated)`` per land. Extending: ``Q_A = A_A v`` enters
    through P->A, ``Q_B = A_B v`` leaves through B->T, and with no load
    ``p_A A_A = p_B A_B``. Writing ``w = v / (K x)`` gives ``p_A = p_S - A_A^2 w^2``,
    ``p_B = p_T + A_B^2 w^2``, hence ``w^2 = (p_S A_A - p_T A_B) / (A_A^3 + A_B^3)``
    and ``Kv+ = K w``. Retracting swaps the roles: ``w^2 = (p_S A_B - p_T A_A) /
    (A_A^3 + A_B^3)``. For the reference rig: 0.248 m/s and 0.204 m/s.
    """
    k = rated_flow_m3_per_s / math.sqrt(rated_pressure_drop_pa)
    cubes = area_a_m2 ** 3 + area_b_m2 ** 3
    w_extend = math.sqrt((supply_pressure_pa * area_a_m2 - tank_pressure_pa * area_b_m2) / cubes)
    w_retract = math.sqrt((supply_pressure_pa * area_b_m2 - tank_pressure_pa * area_a_m2) / cubes)
    return k * w_extend, k * w_retract


def hydraulic_natural_frequency_rad_s(bulk_modulus_pa: float, moving_mass_kg: float,
                                      area_a_m2: float, area_b_m2: float,
                                      volume_a_m3: float, volume_b_m3: float) -> float:
    """Oil-column mode of the cylinder: ``sqrt(beta / m (A_A^2 / V_A + A_B^2 / V_B))``."""
    stiffness = bulk_modulus_pa * (area_a_m2 ** 2 / volume_a_m3 + area_b_m2 ** 2 / volume_b_m3)
    return math.sqrt(stiffness / moving_mass_kg)


@dataclass(frozen=True, slots=True)
class RigNumbers:
    """The few numbers of a rig that the PID rule and the initial estimates use."""

    velocity_gain_extend_m_per_s: float
    velocity_gain_retract_m_per_s: float
    valve_natural_frequency_rad_s: float
    valve_damping_ratio: float
    hydraulic_natural_frequency_rad_s: float

    @property
    def mean_inverse_velocity_gain_s_per_m(self) -> float:
        """``(1/Kv+ + 1/Kv-) / 2``: the velocity feed-forward that splits the mismatch."""
        return 0.5 * (1.0 / self.velocity_gain_extend_m_per_s
                      + 1.0 / self.velocity_gain_retract_m_per_s)

    @property
    def valve_lag_s(self) -> float:
        """Low-frequency lag of the second-order spool, ``2 zeta / omega_n``."""
        return 2.0 * self.valve_damping_ratio / self.valve_natural_frequency_rad_s


def rig_numbers(params: Any) -> RigNumbers:
    """:class:`RigNumbers` of a rig description with the sections of rig-reference.toml.

    ``params`` is anything with ``cylinder``, ``fluid`` and ``valve`` attributes holding
    the keys of rig-reference.toml (``asmcd.sim.params.RigParams``); the hydraulic
    mode is taken at mid-stroke.
    """
    cyl, fluid, valve = params.cylinder, params.fluid, params.valve
    area_a = math.pi / 4.0 * cyl.bore_m ** 2
    area_b = area_a - math.pi / 4.0 * cyl.rod_m ** 2
    kv_extend, kv_retract = velocity_gains_m_per_s(
        valve.rated_flow_m3_per_s, valve.rated_pressure_drop_pa, fluid.supply_pressure_pa,
        fluid.tank_pressure_pa, area_a, area_b)
    half = 0.5 * cyl.stroke_m
    omega_h = hydraulic_natural_frequency_rad_s(
        fluid.bulk_modulus_pa, cyl.moving_mass_kg, area_a, area_b,
        cyl.dead_volume_a_m3 + area_a * half, cyl.dead_volume_b_m3 + area_b * half)
    return RigNumbers(kv_extend, kv_retract, 2.0 * math.pi * valve.natural_frequency_hz,
                      valve.damping_ratio, omega_h)


def _reference_rig() -> RigNumbers:
    """The numbers of /work/shared/reference/rig-reference.toml (tested equal to the file)."""
    bore_m, rod_m, stroke_m = 0.050, 0.028, 0.600
    area_a = math.pi / 4.0 * bore_m ** 2
    area_b = area_a - math.pi / 4.0 * rod_m ** 2
    kv_extend, kv_retract = velocity_gains_m_per_s(3.333e-4, 3.5e6, 10.0e6, 0.2e6,
                                                   area_a, area_b)
    omega_h = hydraulic_natural_frequency_rad_s(
        1.0e9, 100.0, area_a, area_b,
        1.0e-4 + area_a * stroke_m / 2, 1.0e-4 + area_b * stroke_m / 2)
    return RigNumbers(kv_extend, kv_retract, 2.0 * math.pi * 60.0, 0.7, omega_h)


NOMINAL_RIG = _reference_rig()
"""The reference rig: Kv+ 0.248 m/s, Kv- 0.204 m/s, spool 377 rad/s, oil column 303 rad/s."""


# ---------------------------------------------------------------------------
# Configurations
# ---------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class AsmcConfig:
    """Gains and options of the adaptive sliding-mode controller (eq. 5-9).

    Parameter vector ``p^ = [m^, d^, F^c+, F^c-]`` with regressor
    ``Y = [x_r'', x_r', eta, -(1 - eta)]``; optional extensions append entries
    (see ``velocity_asymmetry`` and ``rest_offset``).

    Options and their defaults:

    * ``eta_source`` -- which velocity decides the friction switch ``eta`` (eta = 1
      when moving positive, 0 when moving negative, 1/2 at exactly zero):
      ``"desired"`` (default) the sign of ``x_d'``: known in advance, free of
      encoder noise, so the friction feed-forward switches when the reference
      reverses and not when quantisation noise flips the measured sign;
      ``"reference"`` the sign of ``x_r' = x_d' - lambda e`` (also corrects at rest);
      ``"measured"`` the sign of the measured velocity (the paper's eq. 3, exact on
      the ideal plant).
    * ``eta_boundary_m_per_s`` -- boundary layer ``Phi`` of the switch:
      ``eta = (1 + sat(w / Phi)) / 2``; 0 is the hard switch.
    * ``adapt_dead_zone_m_per_s`` -- no adaptation while ``|s|`` is inside it; outside,
      the adaptation uses ``s - sat`` (continuous, Slotine-Li's boundary-layer form).
    * ``freeze_on_saturation`` (default True) -- no adaptation in a cycle whose output
      was clipped (the loop is open there; adapting would wind the estimates up).
    * ``desired_compensation`` (default False) -- build the regressor from
      ``x_d''`` and ``x_d'`` instead of ``x_r''`` and ``x_r'`` (Sadegh-Horowitz):
      no measured noise in the feed-forward or the adaptation.
    * Projection: after each adaptation step every estimate is clipped to its
      ``[*_min, *_max]`` box (exact projection for a diagonal Gamma); the defaults keep
      ``m^ >= 0``, ``d^ >= 0``, ``F^c+/- >= 0``.
    * ``velocity_asymmetry`` -- extension: an extra estimate ``d^a`` with regressor
      ``sigma x_r'`` (``sigma = 2 eta - 1``), so the velocity gain seen moving
      positive is ``d^ + d^a`` and moving negative ``d^ - d^a``. A single-rod cylinder
      on a symmetric valve is faster extending than retracting (0.248 vs 0.204 m/s).
    * ``rest_offset`` -- extension: an extra estimate ``u^0`` with regressor
      ``1 - |sigma|``: the command that holds the rod at rest (leakage creep, null
      bias inside an overlapped null), active and adapting only while the reference
      is at rest or inside the boundary layer, so it does not disturb F^c+/- in motion.
    * ``output_limit`` -- ``|u|`` is clipped to it (1.0 = full spool stroke).

    Initial estimates (``*_hat_init``) come from the preset: the paper does not state
    them; the presets start from rough nominal values of the reference rig (see each
    preset's description).
    """

    k_d: float
    lambda_per_s: float
    gamma_m: float
    gamma_d: float
    gamma_fc_pos: float
    gamma_fc_neg: float
    m_hat_init: float = 0.0
    d_hat_init: float = 0.0
    fc_pos_hat_init: float = 0.0
    fc_neg_hat_init: float = 0.0
    m_hat_min: float = 0.0
    m_hat_max: float = math.inf
    d_hat_min: float = 0.0
    d_hat_max: float = math.inf
    fc_hat_min: float = 0.0
    fc_hat_max: float = math.inf
    adapt_dead_zone_m_per_s: float = 0.0
    eta_source: str = "desired"
    eta_boundary_m_per_s: float = 0.0
    freeze_on_saturation: bool = True
    desired_compensation: bool = False
    output_limit: float = 1.0
    velocity_asymmetry: bool = False
    gamma_d_asym: float = 0.0
    d_asym_hat_init: float = 0.0
    d_asym_hat_limit: float = math.inf
    rest_offset: bool = False
    gamma_offset: float = 0.0
    offset_hat_init: float = 0.0
    offset_hat_limit: float = 1.0

    def validate(self) -> AsmcConfig:
        """Raise ConfigError naming the first invalid key; return self."""
        _check_types(self)
        for name in ("k_d", "gamma_m", "gamma_d", "gamma_fc_pos", "gamma_fc_neg",
                     "adapt_dead_zone_m_per_s", "eta_boundary_m_per_s", "gamma_d_asym",
                     "gamma_offset"):
            _require(self, name, _finite_at_least(0.0))
        _require(self, "lambda_per_s", _finite_positive)
        _require(self, "output_limit", _positive)
        _require(self, "d_asym_hat_limit", _positive_or_zero)
        _require(self, "offset_hat_limit", _positive_or_zero)
        if self.eta_source not in ETA_SOURCES:
            raise ConfigError(_key("eta_source"),
                              f"must be one of {list(ETA_SOURCES)}, got {self.eta_source!r}")
        for prefix, low, high in (("m_hat", "m_hat_min", "m_hat_max"),
                                  ("d_hat", "d_hat_min", "d_hat_max"),
                                  ("fc_pos_hat", "fc_hat_min", "fc_hat_max"),
                                  ("fc_neg_hat", "fc_hat_min", "fc_hat_max")):
            _check_box(self, f"{prefix}_init", low, high)
        _check_symmetric(self, "d_asym_hat_init", "d_asym_hat_limit")
        _check_symmetric(self, "offset_hat_init", "offset_hat_limit")
        return self


@dataclass(frozen=True, slots=True)
class PidConfig:
    """Gains of the PID + feed-forward baseline, LinuxCNC ``pid`` semantics.

    ``u = bias + ff1 x_d' + ff2 x_d'' - (p_gain e_db + i_gain int(e_db) + d_gain e')``
    with the project's error ``e = x - x_d`` (LinuxCNC's ``error = command -
    feedback`` is ``-e``, so the gains keep LinuxCNC's signs and meaning);
    ``e_db`` is ``e`` with the ``deadband_m`` removed (zero inside it, shifted by it
    outside). ``max_error_i`` bounds ``|int(e_db)|`` (0 = no bound). Anti-windup as
    LinuxCNC's ``maxoutput``: the integrator stops while the last output was clipped
    and the error would push it further into the limit.
    """

    p_gain: float
    i_gain: float = 0.0
    d_gain: float = 0.0
    ff1: float = 0.0
    ff2: float = 0.0
    bias: float = 0.0
    deadband_m: float = 0.0
    max_error_i: float = 0.0
    output_limit: float = 1.0

    def validate(self) -> PidConfig:
        """Raise ConfigError naming the first invalid key; return self."""
        _check_types(self)
        for name in ("p_gain", "i_gain", "d_gain", "ff1", "ff2", "deadband_m", "max_error_i"):
            _require(self, name, _finite_at_least(0.0))
        _require(self, "bias", _finite)
        _require(self, "output_limit", _positive)
        return self


# ---------------------------------------------------------------------------
# Validation helpers
# ---------------------------------------------------------------------------

def _finite(value: float) -> str | None:
    return None if math.isfinite(value) else "must be finite"


def _finite_positive(value: float) -> str | None:
    return None if math.isfinite(value) and value > 0.0 else "must be finite and > 0"


def _positive(value: float) -> str | None:
    return None if value > 0.0 else "must be > 0"


def _positive_or_zero(value: float) -> str | None:
    return None if value >= 0.0 else "must be >= 0"


def _finite_at_least(low: float) -> Any:
    def check(value: float) -> str | None:
        return None if math.isfinite(value) and value >= low else f"must be finite and >= {low:g}"
    return check


def _require(config: Any, name: str, check: Any) -> None:
    value = getattr(config, name)
    problem = check(value)
    if problem is not None:
        raise ConfigError(_key(name), f"{problem}, got {value!r}")


def _check_types(config: Any) -> None:
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        if field.type == "bool":
            if not isinstance(value, bool):
                raise ConfigError(_key(field.name), f"must be true or false, got {value!r}")
        elif field.type == "str":
            if not isinstance(value, str):
                raise ConfigError(_key(field.name), f"must be a string, got {value!r}")
        elif isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(_key(field.name), f"must be a number, got {value!r}")
        elif math.isnan(value):
            raise ConfigError(_key(field.name), "must not be NaN")


def _check_box(config: Any, init: str, low: str, high: str) -> None:
    lo, hi, value = getattr(config, low), getattr(config, high), getattr(config, init)
    if not lo <= hi:
        raise ConfigError(_key(low), f"must be <= {high} ({hi!r}), got {lo!r}")
    if not (math.isfinite(value) and lo <= value <= hi):
        raise ConfigError(_key(init), f"must lie in [{low}, {high}] = [{lo!r}, {hi!r}], "
                                      f"got {value!r}")


def _check_symmetric(config: Any, init: str, limit: str) -> None:
    value, bound = getattr(config, init), getattr(config, limit)
    if not (math.isfinite(value) and abs(value) <= bound):
        raise ConfigError(_key(init), f"must be finite with |{init}| <= {limit} ({bound!r}), "
                                      f"got {value!r}")


DIAGONAL_KEYS: dict[str, tuple[str, ...]] = {
    "gamma": ("gamma_m", "gamma_d", "gamma_fc_pos", "gamma_fc_neg"),
}
"""Override keys that take a list: ``gamma = [g1, g2, g3, g4]`` is Gamma = diag(g1..g4)."""


def _expand_diagonals(config: Any, overrides: Mapping[str, Any]) -> dict[str, Any]:
    expanded: dict[str, Any] = {}
    names = {field.name for field in dataclasses.fields(config)}
    for name, value in overrides.items():
        targets = DIAGONAL_KEYS.get(name)
        if targets is None or not set(targets) <= names:
            expanded[name] = value
            continue
        if isinstance(value, str) or not isinstance(value, Sequence) or \
                len(value) != len(targets):
            raise ConfigError(_key(name), f"must be a list of {len(targets)} numbers "
                                          f"({', '.join(targets)}), got {value!r}")
        for index, (target, item) in enumerate(zip(targets, value, strict=True)):
            if target in overrides:
                raise ConfigError(_key(target), f"given twice: also as {name}[{index}]")
            if isinstance(item, bool) or not isinstance(item, int | float):
                raise ConfigError(f"{_key(name)}[{index}]", f"must be a number, got {item!r}")
            expanded[target] = float(item)
    return expanded


def apply_overrides(config: Any, overrides: Mapping[str, Any] | None) -> Any:
    """``config`` with ``overrides`` applied and validated; unknown keys are errors.

    Integers are accepted for float fields; booleans only for bool fields; the keys
    of :data:`DIAGONAL_KEYS` take a list.
    """
    if not overrides:
        return config.validate()
    names = {field.name: field for field in dataclasses.fields(config)}
    changes: dict[str, Any] = {}
    for name, value in _expand_diagonals(config, overrides).items():
        if name not in names:
            if name in ("kind", "preset", "period_s"):
                raise ConfigError(_key(name), "is an argument of make_controller, not a gain "
                                              "override")
            raise ConfigError(_key(name), f"unknown key for {type(config).__name__}; known: "
                                          f"{sorted(names)}")
        if names[name].type == "float" and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        changes[name] = value
    return dataclasses.replace(config, **changes).validate()


# ---------------------------------------------------------------------------
# The paper's gains, in a named unit reading
# ---------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class PaperUnitReading:
    """How the paper's unit-less gains are read.

    ``length_per_m``: the paper's length unit per metre (1000 for mm).
    ``command_per_unit_u``: the paper's command unit per unit normalised spool
    command (100 for percent of full stroke, 10 for volts on a +-10 V input).
    """

    name: str
    length_per_m: float
    command_per_unit_u: float
    description: str


PAPER_UNIT_READINGS: dict[str, PaperUnitReading] = {
    reading.name: reading for reading in (
        PaperUnitReading("mm-percent", 1000.0, 100.0,
                         "positions in mm, velocities in mm/s, u in % of full spool stroke "
                         "(the lead's reading: position-loop bandwidth K_D lambda Kv ~ 6.6 "
                         "rad/s, plausible at 100 ms sampling)"),
        PaperUnitReading("si", 1.0, 1.0,
                         "metres, m/s and u normalised to [-1, 1] (bandwidth ~0.66 rad/s: "
                         "far too slow for the reported < 100 um)"),
        PaperUnitReading("mm-volt", 1000.0, 10.0,
                         "mm, mm/s and u in volts on a +-10 V valve input (bandwidth ~66 "
                         "rad/s: unstable at 100 ms sampling)"),
    )
}

PAPER_GAINS = {"k_d": 3.78, "lambda_per_s": 0.871, "gamma_m": 0.034, "gamma_d": 0.0068,
               "gamma_fc_pos": 0.0032, "gamma_fc_neg": 0.0038}
"""Table I and the text of the paper, as printed (units not stated)."""


def paper_gains(reading: str = "mm-percent") -> dict[str, float]:
    """The paper's gains converted exactly to SI / normalised-u units.

    Let ``c_x`` be the paper's length unit per metre and ``c_u`` its command unit per
    unit of normalised ``u``. A paper quantity relates to the internal one by
    ``u_p = c_u u``, ``x_p = c_x x`` (and so for every velocity, acceleration and the
    sliding variable ``s``, which has the unit of a velocity); ``lambda`` (1/s) is
    unchanged.

    * ``K_D`` maps ``s`` to ``u``: ``c_u u = K_D,p c_x s``, so ``K_D = K_D,p c_x / c_u``.
    * A parameter ``p_i`` multiplies its regressor entry ``Y_i`` to give a command:
      ``p_i,p = p_i c_u / c_Yi``, with ``c_Yi = c_x`` for ``x_r''`` and ``x_r'`` (an
      acceleration and a velocity) and ``c_Yi = 1`` for ``eta`` and ``-(1 - eta)``.
    * The adaptation ``p_i,p' = -gamma_i,p Y_i,p s_p = -gamma_i,p c_Yi c_x Y_i s``;
      multiplying by ``c_Yi / c_u`` gives ``p_i' = -gamma_i,p (c_Yi^2 c_x / c_u) Y_i s``,
      so ``gamma_i = gamma_i,p c_Yi^2 c_x / c_u``.

    For ``mm-percent`` (``c_x = 1000``, ``c_u = 100``): ``K_D = 37.8 s/m``,
    ``gamma_m = 0.034 * 1e7 = 3.4e5``, ``gamma_d = 6.8e4``, ``gamma_fc+ = 0.032``,
    ``gamma_fc- = 0.038``.
    """
    try:
        unit = PAPER_UNIT_READINGS[reading]
    except KeyError:
        raise ConfigError(_key("paper_units"), f"unknown unit reading {reading!r}; known: "
                                               f"{sorted(PAPER_UNIT_READINGS)}") from None
    c_x, c_u = unit.length_per_m, unit.command_per_unit_u
    motion_scale = c_x * c_x * c_x / c_u
    switch_scale = c_x / c_u
    return {
        "k_d": PAPER_GAINS["k_d"] * c_x / c_u,
        "lambda_per_s": PAPER_GAINS["lambda_per_s"],
        "gamma_m": PAPER_GAINS["gamma_m"] * motion_scale,
        "gamma_d": PAPER_GAINS["gamma_d"] * motion_scale,
        "gamma_fc_pos": PAPER_GAINS["gamma_fc_pos"] * switch_scale,
        "gamma_fc_neg": PAPER_GAINS["gamma_fc_neg"] * switch_scale,
    }


# ---------------------------------------------------------------------------
# The PID rule
# ---------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class PidRule:
    """The named numbers of the PID tuning rule (see :func:`pid_gains`)."""

    hydraulic_ratio: float = 10.0
    """Position-loop bandwidth at most omega_h / this (stays below the oil-column mode)."""
    sampling_ratio: float = 0.5
    """... and at most this / period (discrete pole ~0.5 on the velocity plant)."""
    integral_ratio: float = 4.0
    """Integral corner = loop bandwidth / this."""
    derivative_ratio: float = 0.0
    """Derivative gain = this * P / omega_h (0: none; the plant is a velocity source)."""
    output_limit: float = 1.0


def pid_gains(period_s: float, rig: RigNumbers = NOMINAL_RIG,
              rule: PidRule = PidRule()) -> dict[str, float]:
    """PID + FF gains for a valve-controlled cylinder, from the rig's numbers and a rule.

    The plant is nearly a velocity source ``x' = Kv u`` behind the spool lag, so:
    ``ff1 = (1/Kv+ + 1/Kv-) / 2`` (velocity feed-forward), ``ff2 = ff1 (2 zeta /
    omega_v + T/2)`` (the spool lag and the half-period delay of the zero-order hold),
    ``omega_c = min(omega_h / hydraulic_ratio, sampling_ratio / period_s)``,
    ``p_gain = omega_c * ff1`` (closed loop pole at ``omega_c`` for the velocity plant),
    ``i_gain = p_gain * omega_c / integral_ratio``, ``d_gain = derivative_ratio * p_gain /
    omega_h``. The defaults are the textbook choices (a decade below the oil-column
    mode, the PI corner a factor 4 below the crossover), not fitted to the plant.
    """
    ff1 = rig.mean_inverse_velocity_gain_s_per_m
    omega_c = min(rig.hydraulic_natural_frequency_rad_s / rule.hydraulic_ratio,
                  rule.sampling_ratio / period_s)
    p_gain = omega_c * ff1
    return {
        "p_gain": p_gain,
        "i_gain": p_gain * omega_c / rule.integral_ratio,
        "d_gain": rule.derivative_ratio * p_gain / rig.hydraulic_natural_frequency_rad_s,
        "ff1": ff1,
        "ff2": ff1 * (rig.valve_lag_s + 0.5 * period_s),
        "output_limit": rule.output_limit,
    }


# ---------------------------------------------------------------------------
# Presets
# ---------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class Preset:
    """A named set of values for a configuration, with the period it was tuned for."""

    name: str
    nominal_period_s: float
    values: Mapping[str, Any]
    description: str


@dataclass(frozen=True, slots=True)
class AsmcTuning:
    """The named numbers behind a tuned ASMC preset (see :func:`asmc_tuned_values`).

    Rates are given as equivalent integral gains: with ``s ~ lambda e`` an estimate
    moving at ``-gamma Y s`` integrates the position error at ``gamma lambda Y``, so
    ``gamma = rate / lambda`` keeps the integral action when ``lambda`` changes.
    """

    bandwidth_rad_s: float
    """Position-loop bandwidth ``K_D lambda / d^``; the position gain is ``K_D lambda``."""
    k_d: float
    """Velocity gain K_D (u per m/s). Small: the measured velocity carries the lightly
    damped oil-column mode, and ``K_D Kv`` near 1 destabilises the loop."""
    friction_rate: float
    """``gamma_fc lambda`` (u per m s): integral action of F^c+/- while moving."""
    velocity_rate: float
    """``gamma_d lambda`` (= ``gamma_d_asym lambda``), u s per m^2 s."""
    offset_rate: float = 0.0
    """``gamma_offset lambda``; > 0 switches the rest-offset extension on."""
    dead_zone_m: float = 0.0
    """Adaptation dead zone as a position error: ``|s| <= dead_zone_m lambda``."""
    eta_boundary_m_per_s: float = 2.0e-4
    fc_hat_min: float = 0.0
    """Lower bound of F^c+/-: on a valve F^c absorbs the null bias, of either sign."""


def asmc_tuned_values(period_s: float, tuning: AsmcTuning,
                      rig: RigNumbers = NOMINAL_RIG) -> dict[str, Any]:
    """ASMC configuration values for a rig and a period from the named numbers of a tuning.

    Structure, with what switching each part off did to tuned-1ms (max error, um, on
    fast-100mm / sine-20mm / sine-20mm changed plant / paper-100mm-1khz / the same on
    the changed plant; all on: 16.7 / 93.8 / 211 / 3.7 / 26.0; benchmarks/tune_control.py
    for the method):

    * desired-compensation regressor -- off, ``d^ x_r' = d^ (x_d' - lambda e)`` adds
      ``d^ lambda`` (~15 000 per m) to the position gain: every run diverges;
    * the velocity-asymmetry extension (Kv+ != Kv-) -- off: 49 / 118 / 270 / 4.1 / 25.7;
    * the adaptation dead zone -- off: 23 / 95 / 209 / 8.7 / 29.9 (hunting at rest);
    * eta from the sign of x_d' with a boundary layer (off: 27.7 on the last, others
      equal); the saturation freeze never acts on these runs (no saturation);
    * initial estimates from the rig: ``d^ = (1/Kv+ + 1/Kv-)/2``,
      ``d^a = (1/Kv+ - 1/Kv-)/2``, ``m^ = d^ (2 zeta/omega_v + T/2)`` (spool lag and the
      half-period delay of the zero-order hold), F^c = 0; ``m^`` is not adapted
      (``gamma_m lambda = 1.7e4`` moved the figures by 4 % at most, both ways).
    """
    d_nominal = rig.mean_inverse_velocity_gain_s_per_m
    lam = tuning.bandwidth_rad_s * d_nominal / tuning.k_d
    values: dict[str, Any] = {
        "k_d": tuning.k_d,
        "lambda_per_s": lam,
        "gamma_m": 0.0,
        "gamma_d": tuning.velocity_rate / lam,
        "gamma_fc_pos": tuning.friction_rate / lam,
        "gamma_fc_neg": tuning.friction_rate / lam,
        "m_hat_init": d_nominal * (rig.valve_lag_s + 0.5 * period_s),
        "d_hat_init": d_nominal,
        "adapt_dead_zone_m_per_s": tuning.dead_zone_m * lam,
        "fc_hat_min": tuning.fc_hat_min,
        "eta_source": "desired",
        "eta_boundary_m_per_s": tuning.eta_boundary_m_per_s,
        "desired_compensation": True,
        "velocity_asymmetry": True,
        "gamma_d_asym": tuning.velocity_rate / lam,
        "d_asym_hat_init": 0.5 * (1.0 / rig.velocity_gain_extend_m_per_s
                                  - 1.0 / rig.velocity_gain_retract_m_per_s),
    }
    if tuning.offset_rate > 0.0:
        values.update(rest_offset=True, gamma_offset=tuning.offset_rate / lam)
    return values


TUNING_1MS = AsmcTuning(
    bandwidth_rad_s=NOMINAL_RIG.hydraulic_natural_frequency_rad_s / 8.0, k_d=0.05,
    friction_rate=3000.0, velocity_rate=3.0e5, dead_zone_m=4.0e-6, fc_hat_min=-0.01)
"""1 kHz: loop bandwidth omega_h / 8 (the PID rule's omega_h / 10 left the ASMC at the
PID's level on the changed plant's slow moves, where the leakage creep at start
dominates; omega_h / 7 made the changed plant's sine oscillate); the dead zone (4 um,
under one count) stops the hunting that the integral action of F^c would start
against breakaway friction at rest; F^c may go to -0.01 because on a valve it
absorbs a null bias of either sign."""

TUNING_100MS = AsmcTuning(
    bandwidth_rad_s=5.5, k_d=0.1, friction_rate=20.0, velocity_rate=1.0e4,
    offset_rate=20.0, dead_zone_m=4.0e-6)
"""10 Hz: bandwidth 0.55 / T (discrete pole of the velocity plant 0.4..0.6 over
Kv = 0.2..0.29 m/s), chosen to stay stable with one period of computation delay
(0.78 / T tracked 15 % better without delay but diverged with it; the PID rule's
0.5 / T holds); the rest offset learns the spool offset that stops leakage creep,
which the slow loop otherwise only finds through a position error."""


def _asmc_presets() -> dict[str, Preset]:
    d_nominal = NOMINAL_RIG.mean_inverse_velocity_gain_s_per_m
    paper = Preset(
        "paper", 0.1,
        {**paper_gains("mm-percent"), "d_hat_init": d_nominal},
        "the paper's K_D, lambda and Gamma (Table I) in the mm-percent reading; initial "
        "d^ = nominal 1/Kv of the reference rig, the other estimates 0; no robustness "
        "options but the default projection and saturation freeze")
    tuned_100ms = Preset("tuned-100ms", 0.1, asmc_tuned_values(0.1, TUNING_100MS),
                         "asmc_tuned_values(0.1 s, TUNING_100MS) for the reference rig")
    tuned_1ms = Preset("tuned-1ms", 0.001, asmc_tuned_values(0.001, TUNING_1MS),
                       "asmc_tuned_values(1 ms, TUNING_1MS) for the reference rig")
    return {p.name: p for p in (paper, tuned_100ms, tuned_1ms)}


def _pid_presets() -> dict[str, Preset]:
    return {
        "tuned-100ms": Preset("tuned-100ms", 0.1, pid_gains(0.1),
                              "pid_gains(0.1 s) for the reference rig"),
        "tuned-1ms": Preset("tuned-1ms", 0.001, pid_gains(0.001),
                            "pid_gains(1 ms) for the reference rig"),
    }


PRESETS: dict[str, dict[str, Preset]] = {"asmc": _asmc_presets(), "pid": _pid_presets()}
"""Presets per controller kind."""


def kind_presets(kind: str) -> dict[str, Preset]:
    """The presets of ``kind``; an unknown kind is a ConfigError on ``controller.kind``."""
    try:
        return PRESETS[kind]
    except KeyError:
        raise ConfigError(_key("kind"), f"unknown controller kind {kind!r}; known: "
                                        f"{sorted(PRESETS)}") from None


def nearest_tuned_preset(kind: str, period_s: float) -> str:
    """The ``tuned-*`` preset of ``kind`` nearest ``period_s`` in log-distance.

    Ties (within 1e-9 in log) go to the slower preset (the more conservative gains).
    """
    best_name = ""
    best_distance = math.inf
    best_period = 0.0
    for preset in kind_presets(kind).values():
        if not preset.name.startswith("tuned-"):
            continue
        distance = abs(math.log(period_s / preset.nominal_period_s))
        if (distance < best_distance - 1e-9
                or (abs(distance - best_distance) <= 1e-9
                    and preset.nominal_period_s > best_period)):
            best_name, best_distance, best_period = preset.name, distance, preset.nominal_period_s
    return best_name
