"""Hardware-in-the-loop fixtures: the kernel's SocketCAN on a vcan, separate processes.

Where the suite runs: any Linux whose kernel has CAN and a ``vcan0``
(``modprobe vcan && ip link add dev vcan0 type vcan && ip link set up vcan0``),
or the VM that ``tools/hil-vm`` boots where the host kernel has none. Elsewhere
every test is skipped with one reason, which pytest's ``-ra`` summary folds into
one line (``HIL: skipped: ...``); with ``ASMCD_HIL_REQUIRE=1`` (set by
``tools/hil-vm`` inside the VM) a missing vcan fails the suite instead, so a VM
that lost its vcan can never pass by skipping.

What runs: ``asmcd rig`` (the plant, the CiA 408 valve emulator on SocketCAN and
the ND readout emulator on a pty) and ``asmcd run --config FILE`` (the daemon),
each its own process, started as systemd starts the service: ``NOTIFY_SOCKET``
names a datagram socket this process reads (READY, STATUS, WATCHDOG, STOPPING),
``WATCHDOG_USEC`` is set and ``WATCHDOG_PID`` is the daemon's own pid. The rig's
control socket (:class:`asmcd.sim.rig.RigControlServer`) shows the plant and the
emulators' state and injects encoder faults; foreign CAN frames come from this
process's own python-can bus.

Timeouts. Under software emulation (the VM on a machine without usable KVM)
Python runs 10-60 times slower than on the host: importing the daemon takes
20-45 s, importing numba and loading (or, the first time, compiling) the rig's
plant kernel 60-130 s (measured in the VM on a loaded 2-core host). The waits for
a process to come up are therefore minutes (:data:`START_TIMEOUT_S`); they bound a
hang, they do not measure speed. The fault-detection bounds are the configured
timeouts plus a slack (:data:`DETECTION_SLACK_S`) for the scheduling delay of
two emulated processes on two virtual CPUs; the measured times are recorded in
the results file for the report, never asserted against a speed.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[2]
CHANNEL = os.environ.get("ASMCD_HIL_CHANNEL", "vcan0")
REQUIRE = os.environ.get("ASMCD_HIL_REQUIRE") == "1"
RESULTS = os.environ.get("ASMCD_HIL_RESULTS")
"""A JSON-lines file the tests append their measured figures to (tools/hil-vm sets it)."""

PERIOD_S = float(os.environ.get("ASMCD_HIL_PERIOD_S", "0.05"))
"""Loop period: 50 ms suits software emulation, where one cycle takes 5-50 ms (the
paper's own period is 100 ms)."""
RIG_STEP_S = 0.002
"""The rig's plant step in real time: 2 ms leaves the emulated CPUs time for the rest."""

VALVE_NODE_ID = 32
MASTER_NODE_ID = 1
START_TIMEOUT_S = 600.0
"""A process coming up (imports, numba, valve bring-up) in the slowest VM; see module doc."""
DETECTION_SLACK_S = 1.0
"""Scheduling slack on top of a configured timeout in the VM; see the module doc."""
WATCHDOG_USEC = 4_000_000
"""As ``WatchdogSec=4s`` would set it: the daemon pings every 2 s while its loop runs."""


def vcan_unavailable(channel: str = CHANNEL) -> str | None:
    """Why SocketCAN on ``channel`` cannot be used here, or None if it can."""
    if not sys.platform.startswith("linux"):
        return f"SocketCAN needs Linux, this is {sys.platform}"
    family = getattr(socket, "AF_CAN", None)
    if family is None:
        return "this Python has no AF_CAN"
    try:
        sock = socket.socket(family, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as err:
        return f"the kernel has no SocketCAN ({err.strerror or err})"
    try:
        sock.bind((channel,))
    except OSError as err:
        return (f"no CAN interface {channel} ({err.strerror or err}); create it with "
                f"'ip link add dev {channel} type vcan && ip link set up {channel}', "
                "or run tools/hil-vm")
    finally:
        sock.close()
    return None


_REASON = vcan_unavailable()


def pytest_report_header(config: pytest.Config) -> str:
    return f"HIL: SocketCAN on {CHANNEL}" if _REASON is None else f"HIL: skipped: {_REASON}"


@pytest.hookimpl(tryfirst=True)  # before -m selects by the marker added here
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark the tests that need SocketCAN (those using ``can_channel``) and skip them here
    if it is missing; the hooks' own tests (no vcan needed) run everywhere."""
    here = Path(__file__).parent
    for item in items:
        if here not in item.path.parents or "can_channel" not in getattr(item, "fixturenames",
                                                                         ()):
            continue
        item.add_marker(pytest.mark.hil)
        if _REASON is not None and not REQUIRE:
            item.add_marker(pytest.mark.skip(reason=f"HIL: skipped: {_REASON}"))


@pytest.fixture(scope="session")
def can_channel() -> str:
    if _REASON is not None:
        pytest.fail(f"HIL: ASMCD_HIL_REQUIRE=1 but {_REASON}")
    return CHANNEL


def record_result(what: str, /, **figures: Any) -> None:
    """Append measured figures to the results file (when one is set), for the report."""
    if not RESULTS:
        return
    with open(RESULTS, "a", encoding="utf-8") as out:
        out.write(json.dumps({"test": what, **figures}, default=str) + "\n")


# --- processes --------------------------------------------------------------------------

def _child_env(extra: Mapping[str, str] | None = None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}
    env["PYTHONPATH"] = os.pathsep.join(
        [str(REPO), *([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])])
    env["PYTHONUNBUFFERED"] = "1"
    env.update(extra or {})
    return env


class Process:
    """A child process with its stdout + stderr in a file (JSON log lines are parsed)."""

    def __init__(self, name: str, argv: list[str], log_path: Path,
                 env: Mapping[str, str]) -> None:
        self.name = name
        self.log_path = log_path
        self._log = open(log_path, "wb")  # noqa: SIM115 - closed in close()
        self.popen = subprocess.Popen(argv, stdout=self._log, stderr=subprocess.STDOUT,
                                      stdin=subprocess.DEVNULL, env=dict(env), cwd=REPO)
        self.started_s = time.monotonic()

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None

    def output(self) -> str:
        return self.log_path.read_text(errors="replace")

    def tail(self, lines: int = 30) -> str:
        return "\n".join(self.output().splitlines()[-lines:])

    def log_events(self) -> list[dict[str, Any]]:
        """The JSON log lines written so far."""
        events = []
        for line in self.output().splitlines():
            if line.startswith("{"):
                with contextlib.suppress(json.JSONDecodeError):
                    events.append(json.loads(line))
        return events

    def signal(self, signum: int) -> float:
        """Send ``signum``; returns the monotonic time it was sent."""
        at_s = time.monotonic()
        self.popen.send_signal(signum)
        return at_s

    def wait(self, timeout_s: float) -> int:
        return self.popen.wait(timeout_s)

    def close(self, grace_s: float = 60.0) -> None:
        """SIGTERM, then SIGKILL after ``grace_s``; always reaps."""
        if self.alive():
            self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(grace_s)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(30.0)
        self._log.close()


def wait_for(predicate: Callable[[], Any], timeout_s: float, what: str,
             poll_s: float = 0.05, alive: Process | None = None) -> Any:
    """Poll ``predicate`` until it returns something truthy; fail naming ``what``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if alive is not None and not alive.alive():
            pytest.fail(f"{alive.name} exited ({alive.popen.returncode}) while waiting for "
                        f"{what}:\n{alive.tail()}")
        if time.monotonic() >= deadline:
            pytest.fail(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(poll_s)


def _request(path: Path, request: Mapping[str, Any], timeout_s: float = 30.0) -> Any:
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
    answer = json.loads(buffer.split(b"\n", 1)[0])
    if not answer.get("ok"):
        raise AssertionError(f"refused: {answer.get('error')}")
    return answer["result"]


class Rig:
    """``asmcd rig`` on SocketCAN with its encoder pty and control socket."""

    def __init__(self, workdir: Path, channel: str) -> None:
        self.workdir = workdir
        self.pty_path = workdir / "encoder-pty"
        self.control_path = workdir / "rig.sock"
        env = _child_env({"NUMBA_CACHE_DIR": str(workdir / "numba-cache")})
        argv = [sys.executable, "-m", "asmcd", "rig", "--can", f"socketcan:{channel}",
                "--node-id", str(VALVE_NODE_ID), "--encoder-pty", str(self.pty_path),
                "--control-socket", str(self.control_path), "--status-interval", "30",
                "--step", str(RIG_STEP_S)]
        self.process = Process("asmcd rig", argv, workdir / "rig.log", env)

    def request(self, cmd: str, **fields: Any) -> Any:
        return _request(self.control_path, {"cmd": cmd, **fields})

    def status(self) -> dict[str, Any]:
        result: dict[str, Any] = self.request("status")
        return result

    def wait_ready(self) -> None:
        def serving() -> bool:
            if not self.control_path.exists():
                return False
            try:
                return int(self.status()["steps"]) > 0
            except OSError:
                return False
        wait_for(serving, START_TIMEOUT_S, "the rig to serve", poll_s=0.5, alive=self.process)


class Notifications:
    """The datagram socket ``NOTIFY_SOCKET`` names; a thread keeps (time, message)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.bind(str(path))
        self._sock.settimeout(0.2)
        self.messages: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            self.messages.append((time.monotonic(), data.decode(errors="replace")))

    def times_of(self, assignment: str) -> list[float]:
        """When each message carrying the line ``assignment`` (e.g. WATCHDOG=1) came."""
        return [t for t, text in list(self.messages) if assignment in text.split("\n")]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._sock.close()


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"cannot write {value!r} to TOML")
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML for {value!r}")


def write_toml(path: Path, tables: Mapping[str, Mapping[str, Any]]) -> None:
    lines = []
    for name, table in tables.items():
        lines.append(f"[{name}]")
        lines.extend(f"{key} = {_toml_value(value)}" for key, value in table.items())
        lines.append("")
    path.write_text("\n".join(lines))


def daemon_tables(workdir: Path, rig: Rig, channel: str,
                  overrides: Mapping[str, Mapping[str, Any]] | None = None
                  ) -> dict[str, dict[str, Any]]:
    """The daemon's configuration for the HIL rig (systemd/asmcd.toml's keys).

    Timeouts are the example's orders of magnitude, widened where a software-emulated
    guest's scheduling would otherwise trip them in normal operation (measured: cycles
    of up to 55 ms, encoder replies late by more than 65 ms while another process
    starts): 0.5 s on the heartbeats (periods of 0.1 s), the status TPDO and the setpoint
    RPDO; 0.1 s per encoder request, 0.3 s before a sample is stale, and five bad
    cycles (250 ms at 50 ms) before an encoder fault.
    """
    tables: dict[str, dict[str, Any]] = {
        "loop": {"period_s": PERIOD_S, "overrun_fault_streak": 10, "status_interval_s": 2.0},
        "loop.realtime": {"fifo_priority": 0, "cpus": [], "lock_memory": False,
                          "freeze_gc": False},
        "encoder": {"driver": "heidenhain-nd", "port": str(rig.pty_path), "baud": 38400,
                    "max_speed_m_per_s": 0.5, "request_timeout_s": 0.1,
                    "stale_limit_s": 0.3},
        "valve": {"driver": "cia408", "interface": "socketcan", "channel": channel,
                  "node_id": VALVE_NODE_ID, "master_node_id": MASTER_NODE_ID,
                  "valve_heartbeat_period_s": 0.1, "heartbeat_timeout_s": 0.5,
                  "master_heartbeat_period_s": 0.1, "master_heartbeat_timeout_s": 0.5,
                  "rpdo_timeout_s": 0.5, "status_timeout_s": 0.5,
                  "boot_timeout_s": 30.0, "sdo_timeout_s": 2.0, "state_timeout_s": 10.0},
        "controller": {"kind": "pid", "state_file": str(workdir / "estimates.json")},
        "axis": {"min_position_m": 0.01, "max_position_m": 0.59, "max_speed_m_per_s": 0.1,
                 "following_error_m": 0.005, "min_following_error_m": 0.002,
                 "encoder_stale_s": 0.3, "encoder_max_bad_cycles": 5},
        "telemetry": {"directory": str(workdir / "telemetry")},
        "logging": {"level": "info", "format": "json"},
        "socket": {"path": str(workdir / "asmcd.sock")},
    }
    for name, table in (overrides or {}).items():
        tables.setdefault(name, {}).update(table)
    return tables


class Daemon:
    """``asmcd run --config FILE`` started the way systemd starts a Type=notify service."""

    def __init__(self, workdir: Path, tables: Mapping[str, Mapping[str, Any]]) -> None:
        workdir.mkdir(parents=True, exist_ok=True)
        self.workdir = workdir
        self.tables = tables
        self.config_path = workdir / "asmcd.toml"
        write_toml(self.config_path, tables)
        self.socket_path = Path(tables["socket"]["path"])
        self.telemetry_dir = Path(tables["telemetry"]["directory"])
        self.notify = Notifications(workdir / "notify.sock")
        env = _child_env({"NOTIFY_SOCKET": str(self.notify.path),
                          "WATCHDOG_USEC": str(WATCHDOG_USEC)})
        # systemd sets WATCHDOG_PID to the service's own pid: the shell's, kept by exec
        argv = ["/bin/sh", "-c", 'WATCHDOG_PID=$$; export WATCHDOG_PID; exec "$@"', "sh",
                sys.executable, "-m", "asmcd", "run", "--config", str(self.config_path)]
        self.process = Process("asmcd run", argv, workdir / "daemon.log", env)

    @property
    def period_s(self) -> float:
        return float(self.tables["loop"]["period_s"])

    def wait_ready(self) -> float:
        """Wait for READY=1; returns when it came."""
        times: list[float] = wait_for(lambda: self.notify.times_of("READY=1"), START_TIMEOUT_S,
                                      "READY=1 from the daemon", poll_s=0.2, alive=self.process)
        return times[0]

    def command(self, cmd: str, **fields: Any) -> Any:
        from asmcd.commands import send_command

        return send_command(self.socket_path, {"cmd": cmd, **fields}, timeout_s=30.0)

    def status(self) -> dict[str, Any]:
        result: dict[str, Any] = self.command("status")
        return result

    def wait_state(self, state: str, timeout_s: float = 60.0) -> dict[str, Any]:
        status: dict[str, Any] = wait_for(
            lambda: (s := self.status())["state"] == state and s, timeout_s,
            f"the axis to be {state}", poll_s=0.1, alive=self.process)
        return status

    def cli(self, *args: str, timeout_s: float = START_TIMEOUT_S
            ) -> subprocess.CompletedProcess[str]:
        """``asmcd ARGS --socket PATH`` as an operator would type it."""
        return subprocess.run([sys.executable, "-m", "asmcd", *args, "--socket",
                               str(self.socket_path)], capture_output=True, text=True,
                              env=_child_env(), cwd=REPO, timeout=timeout_s, check=False)

    def close(self) -> None:
        self.process.close()
        self.notify.close()


# --- fixtures ---------------------------------------------------------------------------

@dataclass
class Workspace:
    """Short paths (AF_UNIX paths must stay under 108 bytes) in a private temp folder."""

    root: Path
    counter: int = 0
    kept: list[Path] = field(default_factory=list)

    def folder(self, name: str) -> Path:
        self.counter += 1
        path = self.root / f"{self.counter:02d}-{name}"
        path.mkdir(parents=True)
        return path


@pytest.fixture(scope="session")
def workspace() -> Iterator[Workspace]:
    root = Path(tempfile.mkdtemp(prefix="asmcd-hil-"))
    yield Workspace(root)
    keep = os.environ.get("ASMCD_HIL_KEEP")
    if keep:
        shutil.copytree(root, Path(keep) / root.name, dirs_exist_ok=True,
                        ignore=shutil.ignore_patterns("*.sock", "encoder-pty", "numba-cache"))
    shutil.rmtree(root, ignore_errors=True)


class RigHolder:
    """One rig process for the session (it is slow to start in a VM), restarted if dead."""

    def __init__(self, workspace: Workspace, channel: str) -> None:
        self.workspace = workspace
        self.channel = channel
        self.rig: Rig | None = None
        self.starts = 0

    def get(self) -> Rig:
        if self.rig is None or not self.rig.process.alive():
            if self.rig is not None:
                self.rig.process.close()
            rig = Rig(self.workspace.folder("rig"), self.channel)
            self.rig = rig
            self.starts += 1
            started = time.monotonic()
            rig.wait_ready()
            record_result("rig_start", start_s=time.monotonic() - started, starts=self.starts)
        return self.rig

    def close(self) -> None:
        if self.rig is not None:
            self.rig.process.close()


@pytest.fixture(scope="session")
def rig_holder(workspace: Workspace, can_channel: str) -> Iterator[RigHolder]:
    holder = RigHolder(workspace, can_channel)
    yield holder
    holder.close()


@pytest.fixture
def rig(rig_holder: RigHolder) -> Rig:
    return rig_holder.get()


@pytest.fixture
def start_daemon(workspace: Workspace, can_channel: str
                 ) -> Iterator[Callable[..., Daemon]]:
    """Start a daemon against a rig (waits for READY); every one is stopped afterwards."""
    daemons: list[Daemon] = []

    def start(rig: Rig, name: str = "daemon",
              overrides: Mapping[str, Mapping[str, Any]] | None = None) -> Daemon:
        folder = workspace.folder(name)
        daemon = Daemon(folder, daemon_tables(folder, rig, can_channel, overrides))
        daemons.append(daemon)
        started = time.monotonic()
        daemon.wait_ready()
        record_result("daemon_start", name=name, ready_s=time.monotonic() - started)
        return daemon

    yield start
    for daemon in daemons:
        daemon.close()
