"""Configuration errors name the dotted key: ``config_from_mapping`` and ``asmcd.config.check``.

The valid base is the SIL stack's own configuration, with the encoder on a port that
does not exist on this machine (``check`` notes it rather than failing: a file can be
checked away from the rig) and the valve on python-can's virtual bus.
"""

from __future__ import annotations

import itertools
from typing import Any

import pytest

from asmcd.config import check, config_from_mapping
from asmcd.errors import ConfigError
from tests.sil.conftest import BASE_AXIS

_channels = itertools.count()


def base_tables() -> dict[str, Any]:
    return {
        "loop": {"period_s": 0.01},
        "encoder": {"driver": "heidenhain-nd", "port": "/dev/asmcd-sil-no-such-port"},
        "valve": {"driver": "cia408", "interface": "virtual",
                  "channel": f"asmcd-sil-config-{next(_channels)}", "node_id": 32},
        "controller": {"kind": "pid"},
        "axis": dict(BASE_AXIS),
    }


def with_value(table: str, key: str, value: Any) -> dict[str, Any]:
    tables = base_tables()
    if value is _MISSING:
        del tables[table][key]
    else:
        tables[table][key] = value
    return tables


_MISSING = object()


def test_the_base_configuration_is_valid_and_check_notes_the_absent_port() -> None:
    notes = check(config_from_mapping(base_tables()))
    assert any(n.startswith("encoder: settings valid, but the device cannot be opened")
               for n in notes)
    assert any(n.startswith("controller: pid") for n in notes)


@pytest.mark.parametrize(("table", "key", "value", "named"), [
    ("axis", "max_position_m", 0.005, "axis.max_position_m"),
    ("axis", "following_error_m", _MISSING, "axis.following_error_m"),
    ("axis", "max_speed_m_per_s", -0.1, "axis.max_speed_m_per_s"),
    ("axis", "encoder_max_bad_cycles", 0, "axis.encoder_max_bad_cycles"),
    ("axis", "min_position_m", "zero", "axis.min_position_m"),
    ("axis", "max_postion_m", 0.5, "axis.max_postion_m"),
    ("loop", "period_s", 0.0, "loop.period_s"),
    ("loop", "period_s", _MISSING, "loop.period_s"),
    ("loop", "overrun_fault_streak", 0, "loop.overrun_fault_streak"),
    ("loop", "perod_s", 0.01, "loop.perod_s"),
    ("controller", "kind", "lqr", "controller.kind"),
])
def test_bad_daemon_values_name_their_key(table: str, key: str, value: Any,
                                          named: str) -> None:
    with pytest.raises(ConfigError) as caught:
        config_from_mapping(with_value(table, key, value))
    assert caught.value.key == named
    assert str(caught.value).startswith(named + ":")


@pytest.mark.parametrize(("table", "key", "value", "named"), [
    ("encoder", "baud", "fast", "encoder.baud"),
    ("encoder", "sign", 2, "encoder.sign"),
    ("encoder", "frame", "9X9", "encoder.frame"),
    ("encoder", "stale_limit_s", 0.001, "encoder.stale_limit_s"),
    ("encoder", "bauds", 38400, "encoder.bauds"),
    ("encoder", "port", _MISSING, "encoder.port"),
    ("encoder", "driver", "renishaw", "encoder.driver"),
    ("valve", "node_id", 200, "valve.node_id"),
    ("valve", "heartbeat_timeout_s", 0.05, "valve.heartbeat_timeout_s"),
    ("valve", "rpdo_timeout_s", -1.0, "valve.rpdo_timeout_s"),
    ("valve", "stop_nmt", "off", "valve.stop_nmt"),
    ("valve", "nodeid", 32, "valve.nodeid"),
    ("valve", "driver", "moog", "valve.driver"),
    ("controller", "p_gain", -1.0, "controller.p_gain"),
])
def test_bad_driver_and_controller_values_name_their_key_in_check(
        table: str, key: str, value: Any, named: str) -> None:
    config = config_from_mapping(with_value(table, key, value))  # drivers' keys pass here
    with pytest.raises(ConfigError) as caught:
        check(config)
    assert caught.value.key == named
    assert str(caught.value).startswith(named + ":")


def test_a_loop_period_faster_than_the_encoder_link_names_the_loop_period() -> None:
    tables = base_tables()
    tables["loop"]["period_s"] = 0.004  # one exchange takes 5.16 ms at 38400 baud 7E2
    with pytest.raises(ConfigError) as caught:
        check(config_from_mapping(tables))
    assert caught.value.key == "loop.period_s"
    assert "encoder.baud" in caught.value.reason
