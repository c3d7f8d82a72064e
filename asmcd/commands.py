"""The command socket: a Unix-domain socket speaking JSON lines, and its client.

Protocol (one request per line, one response per line, UTF-8 JSON objects)::

    -> {"cmd": "status"}
    <- {"ok": true, "result": {...}}
    -> {"cmd": "move", "to_m": 0.35, "speed_m_per_s": 0.0016667}
    <- {"ok": false, "error": "move 0: target 0.700000 m is outside the soft limits ..."}

Commands: ``status``, ``enable``, ``disable``, ``move`` (``to_m`` and exactly one of
``speed_m_per_s`` / ``duration_s``; optional ``profile`` "cubic" | "quintic"),
``program`` (``moves``: a list of ``{to_m, speed_m_per_s | duration_s, profile,
dwell_s}``), ``stop``, ``quick_stop``, ``reset``, ``reset_adaptation``. A request
that is not valid JSON, not an object, has an unknown command or key, or an
out-of-range value gets ``ok: false`` with the reason and changes nothing.

Access: the socket file is created with mode 0660 (configurable) and the configured
group; on top of the file mode every connection's peer credentials (SO_PEERCRED)
are checked: root, the daemon's own user and members of the socket's group may
command; anyone else gets an error line and the connection is closed. A line longer
than ``max_request_bytes`` is refused, and each connection may send at most
``max_requests_per_s`` requests per second (token bucket) — enough for a person and a
script, not for a flood that would starve the daemon.
"""

from __future__ import annotations

import contextlib
import grp
import json
import math
import os
import pwd
import socket
import struct
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from asmcd.errors import AsmcdError
from asmcd.trajectory import PROFILES, Move

MAX_REQUEST_BYTES = 64 * 1024
MAX_REQUESTS_PER_S = 20.0


class CommandError(AsmcdError):
    """A request was malformed or refused; the message is sent back to the client."""


@dataclass(frozen=True, slots=True)
class Request:
    cmd: str
    moves: tuple[Move, ...] = ()


_SIMPLE = ("status", "enable", "disable", "stop", "quick_stop", "reset", "reset_adaptation")
_MOVE_KEYS = {"to_m", "speed_m_per_s", "duration_s", "profile", "dwell_s"}


def _number(data: Mapping[str, Any], key: str, where: str) -> float | None:
    if key not in data:
        return None
    value = data[key]
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise CommandError(f"{where}{key} must be a finite number, got {value!r}")
    return float(value)


def _move(data: Any, where: str) -> Move:
    if not isinstance(data, dict):
        raise CommandError(f"{where.rstrip('.')} must be an object")
    unknown = sorted(set(data) - _MOVE_KEYS - {"cmd"})
    if unknown:
        raise CommandError(f"unknown key {where}{unknown[0]}")
    to_m = _number(data, "to_m", where)
    if to_m is None:
        raise CommandError(f"{where}to_m is required")
    speed = _number(data, "speed_m_per_s", where)
    duration = _number(data, "duration_s", where)
    if (speed is None) == (duration is None):
        raise CommandError(f"{where}: give exactly one of speed_m_per_s and duration_s")
    if speed is not None and speed <= 0.0:
        raise CommandError(f"{where}speed_m_per_s must be > 0")
    if duration is not None and duration <= 0.0:
        raise CommandError(f"{where}duration_s must be > 0")
    profile = data.get("profile", "cubic")
    if profile not in PROFILES:
        raise CommandError(f"{where}profile must be one of {list(PROFILES)}, got {profile!r}")
    dwell = _number(data, "dwell_s", where) or 0.0
    if dwell < 0.0:
        raise CommandError(f"{where}dwell_s must be >= 0")
    return Move(to_m=to_m, duration_s=duration, average_speed_m_per_s=speed, profile=profile,
                dwell_s=dwell)


def parse_request(line: bytes) -> Request:
    """Validate one request line; raises CommandError with a reason a person can act on."""
    try:
        data = json.loads(line.decode("utf-8"))
    except UnicodeDecodeError as err:
        raise CommandError(f"request is not UTF-8: {err.reason}") from err
    except json.JSONDecodeError as err:
        raise CommandError(f"request is not valid JSON: {err.msg} at column {err.colno}") from err
    if not isinstance(data, dict):
        raise CommandError("request must be a JSON object with a 'cmd' key")
    cmd = data.get("cmd")
    if not isinstance(cmd, str):
        raise CommandError("request needs a 'cmd' string")
    if cmd in _SIMPLE:
        extra = sorted(set(data) - {"cmd"})
        if extra:
            raise CommandError(f"unknown key {extra[0]!r} for {cmd}")
        return Request(cmd)
    if cmd == "move":
        return Request("move", (_move(data, ""),))
    if cmd == "program":
        extra = sorted(set(data) - {"cmd", "moves"})
        if extra:
            raise CommandError(f"unknown key {extra[0]!r} for program")
        moves = data.get("moves")
        if not isinstance(moves, list) or not moves:
            raise CommandError("program needs a non-empty 'moves' list")
        if len(moves) > 1000:
            raise CommandError("program has more than 1000 moves")
        return Request("program", tuple(_move(m, f"moves[{i}].") for i, m in enumerate(moves)))
    raise CommandError(f"unknown command {cmd!r}; known: {[*_SIMPLE, 'move', 'program']}")


Handler = Callable[[Request], dict[str, Any]]


def _peer_credentials(conn: socket.socket) -> tuple[int, int, int]:
    raw = conn.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    pid, uid, gid = struct.unpack("3i", raw)
    return pid, uid, gid


class AccessPolicy:
    """Who may command: root, the daemon's user, members of ``group`` (by gid or list)."""

    def __init__(self, group: str | None) -> None:
        self.gid: int | None = None
        self.members: frozenset[str] = frozenset()
        if group:
            try:
                entry = grp.getgrnam(group)
            except KeyError as err:
                raise CommandError(f"socket group {group!r} does not exist") from err
            self.gid = entry.gr_gid
            self.members = frozenset(entry.gr_mem)

    def allows(self, uid: int, gid: int) -> bool:
        if uid in (0, os.getuid()):
            return True
        if self.gid is None:
            return False
        if gid == self.gid:
            return True
        try:
            name = pwd.getpwuid(uid).pw_name
        except KeyError:
            return False
        return name in self.members


Answer = Callable[[bytes], dict[str, Any]]
"""One request line in, one response object out (errors are responses, not exceptions)."""


class JsonLineServer:
    """A Unix stream socket answering JSON lines: one thread, one thread per connection.

    The socket file gets ``mode`` (and the policy's group); every connection's peer
    credentials are checked against ``policy``; a line longer than
    ``max_request_bytes`` and requests beyond ``max_requests_per_s`` per connection
    are refused with an answer, then the connection is closed gracefully.
    """

    def __init__(self, path: Path, answer: Answer, *, mode: int = 0o660,
                 policy: AccessPolicy | None = None,
                 max_request_bytes: int = MAX_REQUEST_BYTES,
                 max_requests_per_s: float = MAX_REQUESTS_PER_S,
                 name: str = "asmcd-socket") -> None:
        self.path = path
        self.answer = answer
        self.max_request_bytes = max_request_bytes
        self.max_requests_per_s = max_requests_per_s
        self.policy = policy or AccessPolicy(None)
        self.refused = 0
        self.errors = 0
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        self._sock.bind(str(path))
        os.chmod(path, mode)
        if self.policy.gid is not None:
            os.chown(path, -1, self.policy.gid)
        self._sock.listen(8)
        self._sock.settimeout(0.2)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name=name, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self._sock.close()
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                self.errors += 1
                continue
            threading.Thread(target=self._connection, args=(conn,), daemon=True,
                             name=f"{self._thread.name}-conn").start()

    def _reply(self, conn: socket.socket, response: dict[str, Any]) -> None:
        conn.sendall(json.dumps(response, default=_jsonable).encode() + b"\n")

    def _refuse(self, conn: socket.socket, error: str) -> None:
        """Answer, then close gracefully: closing with unread input would send a reset
        that destroys the answer before the client reads it."""
        self._reply(conn, {"ok": False, "error": error})
        conn.shutdown(socket.SHUT_WR)
        conn.settimeout(1.0)
        discarded = 0
        with contextlib.suppress(OSError):
            while discarded < 1 << 20 and (chunk := conn.recv(65536)):
                discarded += len(chunk)

    def _connection(self, conn: socket.socket) -> None:
        with conn:
            conn.settimeout(30.0)
            try:
                _, uid, gid = _peer_credentials(conn)
                if not self.policy.allows(uid, gid):
                    self.refused += 1
                    self._refuse(conn, f"permission denied for uid {uid}")
                    return
                tokens = self.max_requests_per_s
                last = time.monotonic()
                buffer = b""
                while not self._stop.is_set():
                    chunk = conn.recv(4096)
                    if not chunk:
                        return
                    buffer += chunk
                    while b"\n" in buffer:
                        line, buffer = buffer.split(b"\n", 1)
                        now = time.monotonic()
                        tokens = min(self.max_requests_per_s,
                                     tokens + (now - last) * self.max_requests_per_s)
                        last = now
                        if tokens < 1.0:
                            self._reply(conn, {"ok": False, "error": "rate limit: at most "
                                               f"{self.max_requests_per_s:g} requests per s"})
                            continue
                        tokens -= 1.0
                        if len(line) > self.max_request_bytes:
                            self._refuse(conn, f"request longer than {self.max_request_bytes} "
                                               "bytes")
                            return
                        self._reply(conn, self.answer(line))
                    if len(buffer) > self.max_request_bytes:
                        self._refuse(conn, f"request longer than {self.max_request_bytes} bytes")
                        return
            except OSError:
                self.errors += 1


class CommandServer(JsonLineServer):
    """The daemon's command socket: validated requests (:func:`parse_request`) to ``handler``."""

    def __init__(self, path: Path, handler: Handler, *, group: str | None = None,
                 mode: int = 0o660, max_request_bytes: int = MAX_REQUEST_BYTES,
                 max_requests_per_s: float = MAX_REQUESTS_PER_S,
                 policy: AccessPolicy | None = None) -> None:
        self.handler = handler
        super().__init__(path, self._answer, mode=mode, policy=policy or AccessPolicy(group),
                         max_request_bytes=max_request_bytes,
                         max_requests_per_s=max_requests_per_s, name="asmcd-commands")

    def _answer(self, line: bytes) -> dict[str, Any]:
        try:
            request = parse_request(line)
            return {"ok": True, "result": self.handler(request)}
        except AsmcdError as err:
            return {"ok": False, "error": str(err)}


def _jsonable(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if hasattr(value, "value"):
        return value.value
    return str(value)


def send_command(path: Path, request: Mapping[str, Any], timeout_s: float = 10.0) -> Any:
    """Send one request, return the result; a refusal raises CommandError with its reason."""
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
            sock.settimeout(timeout_s)
            sock.connect(str(path))
            sock.sendall(json.dumps(request).encode() + b"\n")
            buffer = b""
            while b"\n" not in buffer:
                chunk = sock.recv(65536)
                if not chunk:
                    break
                buffer += chunk
    except FileNotFoundError as err:
        raise CommandError(f"no daemon socket at {path} (is asmcd running?)") from err
    except ConnectionRefusedError as err:
        raise CommandError(f"daemon socket {path} refused the connection") from err
    except PermissionError as err:
        raise CommandError(f"no permission to use {path} (group membership?)") from err
    except TimeoutError as err:
        raise CommandError(f"daemon did not answer within {timeout_s:g} s") from err
    if not buffer:
        raise CommandError("daemon closed the connection without an answer")
    response = json.loads(buffer.split(b"\n", 1)[0])
    if not response.get("ok"):
        raise CommandError(str(response.get("error", "refused")))
    return response.get("result")
