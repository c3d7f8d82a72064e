"""The rig's control socket, the HIL tests' window into the rig (runs without SocketCAN)."""

from __future__ import annotations

import json
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from asmcd.sim.params import load_rig_params
from asmcd.sim.plant import make_plant
from asmcd.sim.rig import RealtimeRig, RigControlServer


@pytest.fixture
def control(tmp_path: Path) -> Iterator[tuple[RealtimeRig, Path]]:
    plant = make_plant("hydraulic", load_rig_params(), seed=1, backend="python")
    plant.reset(0.2)
    rig = RealtimeRig(plant, can_interface="virtual", can_channel=f"rig-{tmp_path.name}",
                      node_id=32, encoder_pty=str(tmp_path / "pty"))
    server = RigControlServer(tmp_path / "rig.sock", rig)
    server.start()
    yield rig, server.path
    server.close()
    rig.close()


def ask(path: Path, line: bytes) -> dict[str, Any]:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(10.0)
        sock.connect(str(path))
        sock.sendall(line + b"\n")
        buffer = b""
        while not buffer.endswith(b"\n"):
            chunk = sock.recv(65536)
            assert chunk, "connection closed without an answer"
            buffer += chunk
    answer: dict[str, Any] = json.loads(buffer)
    return answer


def test_status_shows_the_plant_and_both_emulators(control: tuple[RealtimeRig, Path]) -> None:
    rig, path = control
    answer = ask(path, b'{"cmd": "status"}')
    assert answer["ok"] is True
    status = answer["result"]
    assert status["position_m"] == pytest.approx(0.2)
    assert status["valve_state"] == rig.valve.state.value
    assert status["encoder_faults"]["garbage"] is False
    assert status["rpdo_count"] == 0 and status["valve_transitions"] == []


def test_encoder_faults_are_switched_and_cleared(control: tuple[RealtimeRig, Path]) -> None:
    rig, path = control
    answer = ask(path, b'{"cmd": "encoder_faults", "garbage": true, "jump_m": 0.001}')
    assert answer["ok"] and answer["result"]["garbage"] is True
    assert rig.encoder.faults.garbage and rig.encoder.faults.jump_m == 0.001
    answer = ask(path, b'{"cmd": "encoder_faults", "clear": true}')
    assert answer["ok"] and not rig.encoder.faults.garbage and rig.encoder.faults.jump_m == 0.0


@pytest.mark.parametrize(("line", "error"), [
    (b'{"cmd": "encoder_faults", "sparks": true}', "unknown encoder fault 'sparks'"),
    (b'{"cmd": "encoder_faults", "garbage": 1}', "garbage: bad value 1"),
    (b'{"cmd": "encoder_faults", "jump_m": NaN}', "jump_m: bad value nan"),
    (b'{"cmd": "explode"}', "unknown command 'explode'"),
    (b"[1, 2]", "must be a JSON object"),
    (b"{not json", "not JSON"),
])
def test_a_bad_request_is_answered_with_the_reason_and_changes_nothing(
        control: tuple[RealtimeRig, Path], line: bytes, error: str) -> None:
    rig, path = control
    answer = ask(path, line)
    assert answer["ok"] is False and error in answer["error"]
    assert not rig.encoder.faults.garbage and rig.encoder.faults.jump_m == 0.0
