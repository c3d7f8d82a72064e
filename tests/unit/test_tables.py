"""Strict TOML table reading: every error names the dotted key."""

from __future__ import annotations

from pathlib import Path

import pytest

from asmcd.errors import ConfigError
from asmcd.tables import Table, load_toml


def test_values_are_returned_with_defaults() -> None:
    table = Table({"period_s": 0.01, "name": "x", "on": True, "n": 3}, "loop")
    assert table.positive("period_s") == 0.01
    assert table.text("name") == "x"
    assert table.flag("on") is True
    assert table.integer("n", min=1) == 3
    assert table.number("absent", 2.5) == 2.5
    table.finish()


@pytest.mark.parametrize(("data", "call", "key", "words"), [
    ({"period_s": -1}, lambda t: t.positive("period_s"), "loop.period_s", "> 0"),
    ({"period_s": "fast"}, lambda t: t.positive("period_s"), "loop.period_s", "number"),
    ({"period_s": True}, lambda t: t.number("period_s"), "loop.period_s", "number"),
    ({"period_s": float("inf")}, lambda t: t.number("period_s"), "loop.period_s", "finite"),
    ({}, lambda t: t.number("period_s"), "loop.period_s", "required"),
    ({"n": 1.5}, lambda t: t.integer("n"), "loop.n", "integer"),
    ({"n": 0}, lambda t: t.integer("n", min=1), "loop.n", ">= 1"),
    ({"mode": "x"}, lambda t: t.text("mode", choices=("a", "b")), "loop.mode", "one of"),
    ({"on": 1}, lambda t: t.flag("on"), "loop.on", "true or false"),
    ({"cpus": [1, "2"]}, lambda t: t.integers("cpus"), "loop.cpus", "list of integers"),
    ({"sub": 3}, lambda t: t.table("sub"), "loop.sub", "table"),
])
def test_bad_values_name_the_key(data: dict[str, object], call, key: str, words: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ConfigError) as info:
        call(Table(data, "loop"))
    assert info.value.key == key
    assert words in str(info.value)


def test_unknown_keys_are_rejected_by_name() -> None:
    table = Table({"period_s": 0.01, "perod_s": 0.02}, "loop")
    table.positive("period_s")
    with pytest.raises(ConfigError) as info:
        table.finish()
    assert info.value.key == "loop.perod_s"


def test_arrays_of_tables_carry_their_index() -> None:
    table = Table({"moves": [{"to_m": 0.1}, {"to_m": "far"}]})
    moves = list(table.tables("moves"))
    assert moves[0].number("to_m") == 0.1
    with pytest.raises(ConfigError) as info:
        moves[1].number("to_m")
    assert info.value.key == "moves[1].to_m"


def test_load_toml_errors_name_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[loop\nperiod_s = 1\n")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_toml(bad)
    with pytest.raises(ConfigError, match="not found"):
        load_toml(tmp_path / "missing.toml")
