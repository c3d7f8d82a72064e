"""Rig parameters: exact keys, layering, validation that names the dotted key."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from asmcd.errors import ConfigError
from asmcd.sim.params import (
    SECTIONS,
    RigParams,
    apply_overrides,
    load_rig_params,
    prefixed,
    rig_params_from_mapping,
)


def _shipped() -> dict[str, Any]:
    text = resources.files("asmcd.sim").joinpath("rig-reference.toml").read_text("utf-8")
    return tomllib.loads(text)


def test_dataclass_keys_are_exactly_the_shipped_toml_keys() -> None:
    shipped = _shipped()
    params = load_rig_params()
    assert set(shipped) == set(SECTIONS)
    for section in SECTIONS:
        assert set(params.to_dict()[section]) == set(shipped[section]), section


def test_defaults_carry_the_shipped_values() -> None:
    shipped = _shipped()
    as_dict = load_rig_params().to_dict()
    for section, table in shipped.items():
        for key, value in table.items():
            assert as_dict[section][key] == value, f"{section}.{key}"


def test_derived_areas_follow_bore_and_rod() -> None:
    cyl = load_rig_params().cylinder
    assert cyl.area_a_m2 == pytest.approx(1.963e-3, rel=1e-3)
    assert cyl.area_b_m2 == pytest.approx(1.348e-3, rel=1e-3)


def test_file_overrides_defaults_and_dict_overrides_file(tmp_path: Path) -> None:
    path = tmp_path / "rig.toml"
    path.write_text("[valve]\noverlap_fraction = 0.005\nnull_bias_fraction = 0.001\n"
                    "[cylinder]\nmoving_mass_kg = 250\n")
    params = load_rig_params({"valve": {"null_bias_fraction": 0.002}}, path=path)
    assert params.valve.overlap_fraction == 0.005
    assert params.valve.null_bias_fraction == 0.002
    assert params.cylinder.moving_mass_kg == 250.0
    assert isinstance(params.cylinder.moving_mass_kg, float)
    assert params.cylinder.bore_m == 0.050  # untouched default


@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        ({"valves": {"overlap_fraction": 0.1}}, "valves"),
        ({"valve": {"overlap": 0.1}}, "valve.overlap"),
        ({"valve": 3}, "valve"),
        ({"valve": {"overlap_fraction": 1.0}}, "valve.overlap_fraction"),
        ({"valve": {"overlap_fraction": -0.001}}, "valve.overlap_fraction"),
        ({"valve": {"null_bias_fraction": "0.1"}}, "valve.null_bias_fraction"),
        ({"valve": {"damping_ratio": True}}, "valve.damping_ratio"),
        ({"cylinder": {"rod_m": 0.05}}, "cylinder.rod_m"),
        ({"cylinder": {"moving_mass_kg": -100.0}}, "cylinder.moving_mass_kg"),
        ({"cylinder": {"moving_mass_kg": 0}}, "cylinder.moving_mass_kg"),
        ({"cylinder": {"stroke_m": math.inf}}, "cylinder.stroke_m"),
        ({"cylinder": {"dead_volume_a_m3": 0.0}}, "cylinder.dead_volume_a_m3"),
        ({"fluid": {"bulk_modulus_pa": math.nan}}, "fluid.bulk_modulus_pa"),
        ({"fluid": {"tank_pressure_pa": 11.0e6}}, "fluid.tank_pressure_pa"),
        ({"friction": {"breakaway_neg_n": 150.0}}, "friction.breakaway_neg_n"),
        ({"friction": {"coulomb_velocity_m_per_s": 0.0}}, "friction.coulomb_velocity_m_per_s"),
        ({"encoder": {"noise_counts": 1.5}}, "encoder.noise_counts"),
        ({"encoder": {"noise_counts": -1}}, "encoder.noise_counts"),
        ({"encoder": {"resolution_m": 0.0}}, "encoder.resolution_m"),
    ],
)
def test_bad_value_is_rejected_naming_the_dotted_key(overrides: dict[str, Any], key: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_rig_params(overrides)
    assert info.value.key == key
    assert str(info.value).startswith(key)


def test_unknown_key_suggests_the_close_one() -> None:
    with pytest.raises(ConfigError, match="did you mean 'overlap_fraction'"):
        load_rig_params({"valve": {"overlap_fractoin": 0.1}})


def test_replace_scales_a_value_and_still_validates() -> None:
    params = load_rig_params()
    heavy = dataclasses.replace(params, cylinder=dataclasses.replace(
        params.cylinder, moving_mass_kg=params.cylinder.moving_mass_kg * 3))
    assert heavy.cylinder.moving_mass_kg == 300.0
    assert params.cylinder.moving_mass_kg == 100.0
    with pytest.raises(ConfigError) as info:
        dataclasses.replace(params.cylinder, moving_mass_kg=-1.0)
    assert info.value.key == "cylinder.moving_mass_kg"


def test_params_are_frozen() -> None:
    params = load_rig_params()
    with pytest.raises(dataclasses.FrozenInstanceError):
        params.valve.overlap_fraction = 0.1  # type: ignore[misc]


def test_missing_file_and_bad_toml_are_config_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_rig_params(path=tmp_path / "absent.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[valve\noverlap_fraction = 0.1\n")
    with pytest.raises(ConfigError, match="not valid TOML") as info:
        load_rig_params(path=bad)
    assert isinstance(info.value.__cause__, tomllib.TOMLDecodeError)


def test_prefixed_puts_the_key_under_the_caller_section() -> None:
    with pytest.raises(ConfigError) as info:
        load_rig_params({"valve": {"overlap_fraction": 2.0}})
    err = prefixed("plant", info.value)
    assert err.key == "plant.valve.overlap_fraction"
    assert err.reason == info.value.reason


def test_apply_overrides_changes_only_the_given_keys() -> None:
    base = load_rig_params({"cylinder": {"moving_mass_kg": 150.0}})
    changed = apply_overrides(base, {"friction": {"coulomb_pos_n": 400.0,
                                                  "breakaway_pos_n": 600.0}})
    assert changed.cylinder.moving_mass_kg == 150.0
    assert changed.friction.coulomb_pos_n == 400.0
    assert changed.friction.coulomb_neg_n == base.friction.coulomb_neg_n
    with pytest.raises(ConfigError) as info:
        apply_overrides(base, {"friction": {"breakaway_pos_n": 100.0}})
    assert info.value.key == "friction.breakaway_pos_n"


def test_to_dict_round_trips() -> None:
    params = load_rig_params({"valve": {"overlap_fraction": 0.004}})
    assert rig_params_from_mapping(params.to_dict()) == params


def test_incomplete_mapping_names_the_missing_key() -> None:
    data = load_rig_params().to_dict()
    del data["fluid"]["density_kg_per_m3"]
    with pytest.raises(ConfigError) as info:
        rig_params_from_mapping(data)
    assert info.value.key == "fluid.density_kg_per_m3"


@given(mass=st.floats(min_value=1e-3, max_value=1e6))
def test_any_positive_finite_mass_is_accepted(mass: float) -> None:
    assert load_rig_params({"cylinder": {"moving_mass_kg": mass}}).cylinder.moving_mass_kg == mass


@given(rod=st.floats(min_value=0.05, max_value=10.0))
def test_rod_not_thinner_than_bore_is_rejected(rod: float) -> None:
    with pytest.raises(ConfigError) as info:
        load_rig_params({"cylinder": {"rod_m": rod}})
    assert info.value.key == "cylinder.rod_m"


def test_rig_params_rejects_a_wrong_section_type() -> None:
    params = load_rig_params()
    with pytest.raises(ConfigError) as info:
        RigParams(params.fluid, params.fluid, params.valve,  # type: ignore[arg-type]
                  params.friction, params.encoder)
    assert info.value.key == "cylinder"
