"""The shipped systemd units verify cleanly and the service is hardened (exposure <= 2.0)."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from asmcd.config import check, load_config

SYSTEMD = Path(__file__).resolve().parents[2] / "systemd"
ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze not installed")


def _installed_copy(tmp_path: Path, unit: str) -> Path:
    """The unit with ExecStart pointing at this environment's asmcd (verify checks it exists)."""
    text = (SYSTEMD / unit).read_text()
    asmcd = Path(sys.executable).with_name("asmcd")
    if not asmcd.exists():
        pytest.skip("the asmcd console script is not installed in this environment")
    copy = tmp_path / unit
    copy.write_text(text.replace("/opt/asmcd/bin/asmcd", str(asmcd)))
    return copy


@needs_analyze
@pytest.mark.parametrize("unit", ["asmcd.service", "asmcd-vcan.service"])
def test_units_verify_cleanly(tmp_path: Path, unit: str) -> None:
    path = _installed_copy(tmp_path, unit) if unit == "asmcd.service" else SYSTEMD / unit
    result = subprocess.run([str(ANALYZE), "verify", str(path)], capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stderr.strip() == ""


@needs_analyze
def test_service_exposure_is_at_most_2() -> None:
    result = subprocess.run([str(ANALYZE), "security", "--offline=true",
                             str(SYSTEMD / "asmcd.service")],
                            capture_output=True, text=True, timeout=60)
    match = re.search(r"Overall exposure level for asmcd\.service: (\d+\.\d+)", result.stdout)
    assert match, result.stdout + result.stderr
    assert float(match.group(1)) <= 2.0


def test_service_is_notify_type_with_watchdog_and_restart() -> None:
    text = (SYSTEMD / "asmcd.service").read_text()
    for line in ("Type=notify", "Restart=on-failure", "User=asmcd", "RuntimeDirectory=asmcd",
                 "StateDirectory=asmcd", "LogsDirectory=asmcd", "ConfigurationDirectory=asmcd",
                 "LimitRTPRIO=", "LimitMEMLOCK=infinity"):
        assert line in text
    assert re.search(r"^WatchdogSec=\d", text, re.M)


def test_example_configuration_is_valid() -> None:
    config = load_config(SYSTEMD / "asmcd.toml")
    notes = check(config)
    assert config.loop.period_s == 0.01
    assert config.socket.path == Path("/run/asmcd/asmcd.sock")
    assert any(note.startswith("controller:") for note in notes)
