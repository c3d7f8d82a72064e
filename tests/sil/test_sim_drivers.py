"""`asmcd sim --io drivers`: a scenario through the daemon stack and the device emulators."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from asmcd.cli import main

SCENARIO = """
name = "short-drivers"
seed = 2
start_position_m = 0.05
[controller]
kind = "pid"
period_s = 0.01
[plant]
model = "hydraulic"
[[moves]]
to_m = 0.06
duration_s = 2.0
dwell_s = 0.5
"""


def test_drivers_path_reports_the_same_keys_as_the_direct_path(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "short.toml"
    path.write_text(SCENARIO)
    assert main(["sim", "--scenario", str(path), "--json"]) == 0
    direct = json.loads(capsys.readouterr().out)
    assert main(["sim", "--scenario", str(path), "--io", "drivers", "--json"]) == 0
    drivers = json.loads(capsys.readouterr().out)
    assert drivers["io"] == "drivers" and direct["io"] == "direct"
    assert set(direct) <= set(drivers)
    assert len(drivers["moves"]) == 1
    # the drivers path adds the link's latency and INT16/readout quantisation, not a
    # different behaviour: both track the 10 mm move to well under a millimetre
    assert drivers["max_abs_error_m"] < 5e-4 and direct["max_abs_error_m"] < 5e-4


@pytest.mark.parametrize(("argv", "words"), [
    (["--scenario", "sine-20mm", "--io", "drivers"], "sine"),
    (["--scenario", "paper-100mm", "--io", "drivers", "--delay"], "--delay"),
    (["--scenario", "paper-100mm-1khz", "--io", "drivers"], "faster than the encoder link"),
])
def test_drivers_path_refuses_what_it_cannot_run(
        argv: list[str], words: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", *argv]) == 2
    assert words in capsys.readouterr().err
