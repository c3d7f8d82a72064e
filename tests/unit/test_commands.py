"""The command socket: protocol validation, limits and peer credentials."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from asmcd.commands import (
    CommandError,
    CommandServer,
    Request,
    parse_request,
    send_command,
)


class RecordingHandler:
    def __init__(self) -> None:
        self.requests: list[Request] = []

    def __call__(self, request: Request) -> dict[str, Any]:
        self.requests.append(request)
        return {"cmd": request.cmd, "moves": len(request.moves)}


@pytest.fixture
def server(tmp_path: Path) -> Iterator[tuple[CommandServer, RecordingHandler]]:
    handler = RecordingHandler()
    srv = CommandServer(tmp_path / "asmcd.sock", handler, max_request_bytes=1024,
                        max_requests_per_s=5.0)
    srv.start()
    yield srv, handler
    srv.close()


def raw_exchange(path: Path, payload: bytes) -> list[dict[str, Any]]:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(5.0)
        sock.connect(str(path))
        sock.sendall(payload)
        sock.shutdown(socket.SHUT_WR)
        data = b""
        while chunk := sock.recv(65536):
            data += chunk
    return [json.loads(line) for line in data.splitlines()]


def test_valid_requests_reach_the_handler(server: tuple[CommandServer, RecordingHandler]) -> None:
    srv, handler = server
    assert send_command(srv.path, {"cmd": "enable"}) == {"cmd": "enable", "moves": 0}
    result = send_command(srv.path, {"cmd": "move", "to_m": 0.3, "speed_m_per_s": 0.001})
    assert result["moves"] == 1
    move = handler.requests[-1].moves[0]
    assert move.to_m == 0.3 and move.average_speed_m_per_s == 0.001
    result = send_command(srv.path, {"cmd": "program", "moves": [
        {"to_m": 0.15, "duration_s": 60.0, "dwell_s": 5.0},
        {"to_m": 0.05, "speed_m_per_s": 0.0016667, "profile": "quintic"}]})
    assert result["moves"] == 2


@pytest.mark.parametrize(("payload", "words"), [
    (b"not json", "not valid JSON"),
    (b"[1, 2]", "JSON object"),
    (b'{"command": "enable"}', "'cmd'"),
    (b'{"cmd": "launch"}', "unknown command"),
    (b'{"cmd": "enable", "force": true}', "unknown key"),
    (b'{"cmd": "move", "to_m": 0.3}', "exactly one of"),
    (b'{"cmd": "move", "to_m": 0.3, "speed_m_per_s": 0.1, "duration_s": 2}', "exactly one of"),
    (b'{"cmd": "move", "to_m": "far", "duration_s": 2}', "finite number"),
    (b'{"cmd": "move", "to_m": 0.3, "duration_s": -2}', "> 0"),
    (b'{"cmd": "move", "to_m": 0.3, "duration_s": 2, "profile": "bang"}', "profile"),
    (b'{"cmd": "move", "to_m": NaN, "duration_s": 2}', "finite number"),
    (b'{"cmd": "program", "moves": []}', "non-empty"),
    (b'{"cmd": "program", "moves": [{"to_m": 0.1, "duration_s": 1, "x": 1}]}', "moves[0].x"),
    (b'\xff\xfe', "not UTF-8"),
])
def test_malformed_requests_get_a_clear_error_and_change_nothing(
        server: tuple[CommandServer, RecordingHandler], payload: bytes, words: str) -> None:
    srv, handler = server
    (response,) = raw_exchange(srv.path, payload + b"\n")
    assert response["ok"] is False
    assert words in response["error"]
    assert handler.requests == []


def test_oversized_request_is_refused(server: tuple[CommandServer, RecordingHandler]) -> None:
    srv, handler = server
    responses = raw_exchange(srv.path, b'{"cmd": "status", "pad": "' + b"x" * 5000 + b'"}\n')
    assert responses[0]["ok"] is False and "longer than 1024 bytes" in responses[0]["error"]
    assert handler.requests == []


def test_a_flood_is_rate_limited(server: tuple[CommandServer, RecordingHandler]) -> None:
    srv, handler = server
    responses = raw_exchange(srv.path, b'{"cmd": "status"}\n' * 50)
    assert len(responses) == 50
    refused = [r for r in responses if not r["ok"]]
    assert refused and all("rate limit" in r["error"] for r in refused)
    assert len(handler.requests) < 50


def test_client_reports_a_missing_daemon(tmp_path: Path) -> None:
    with pytest.raises(CommandError, match="is asmcd running"):
        send_command(tmp_path / "none.sock", {"cmd": "status"})


def test_socket_file_has_the_configured_mode(tmp_path: Path) -> None:
    srv = CommandServer(tmp_path / "m.sock", RecordingHandler(), mode=0o660)
    try:
        assert (srv.path.stat().st_mode & 0o777) == 0o660
    finally:
        srv.close()
    assert not srv.path.exists()


NOBODY = 65534

CLIENT = """
import os, socket, sys
os.setgid({uid}); os.setuid({uid})
s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
try:
    s.connect(sys.argv[1])
except PermissionError:
    print("EACCES"); sys.exit(0)
s.sendall(b'{{"cmd": "enable"}}\\n')
print(s.recv(4096).decode().strip())
"""


@pytest.mark.skipif(os.getuid() != 0, reason="needs root to act as another user")
@pytest.mark.parametrize("mode", [0o666, 0o660])
def test_a_peer_without_permission_is_refused(mode: int) -> None:
    # pytest's tmp_path sits below a 0700 folder another user cannot traverse
    folder = Path(tempfile.mkdtemp(prefix="asmcd-sock-"))
    folder.chmod(0o755)
    handler = RecordingHandler()
    srv = CommandServer(folder / "p.sock", handler, mode=mode)
    srv.start()
    try:
        out = subprocess.run([sys.executable, "-c", CLIENT.format(uid=NOBODY), str(srv.path)],
                             capture_output=True, text=True, timeout=30, check=True).stdout
    finally:
        srv.close()
        shutil.rmtree(folder)
    if mode == 0o660:
        assert out.strip() == "EACCES"          # the file mode already stops it
    else:
        response = json.loads(out)              # the peer-credential check stops it
        assert response["ok"] is False and "permission denied" in response["error"]
        assert srv.refused == 1
    assert handler.requests == []


def test_parse_request_accepts_every_simple_command() -> None:
    for cmd in ("status", "enable", "disable", "stop", "quick_stop", "reset", "reset_adaptation"):
        assert parse_request(json.dumps({"cmd": cmd}).encode()).cmd == cmd
