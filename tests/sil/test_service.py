"""The service shell in lock-step: sd_notify as systemd sees it, the command socket."""

from __future__ import annotations

import math
import os
import socket
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from asmcd.axis import AxisState
from asmcd.clock import VirtualClock, pace_with_wall_clock
from asmcd.commands import CommandError, send_command
from asmcd.config import config_from_mapping
from asmcd.daemon import open_drivers
from asmcd.loop import Tick
from asmcd.service import Service
from asmcd.sim.params import load_rig_params
from asmcd.sim.plant import make_plant
from asmcd.sim.rig import LockStepRig

PERIOD_S = 0.01


class Stack:
    def __init__(self, tmp_path: Path, socket_path: Path | None = None) -> None:
        self.clock = VirtualClock()
        self.plant = make_plant("hydraulic", load_rig_params(), seed=3)
        self.plant.reset(0.05)
        self.rig = LockStepRig(self.plant, self.clock)
        mapping: dict[str, Any] = {
            "loop": {"period_s": PERIOD_S},
            "encoder": {"driver": "heidenhain-nd", **self.rig.encoder_options()},
            "valve": {"driver": "cia408", **self.rig.valve_options()},
            "controller": {"kind": "pid"},
            "axis": {"min_position_m": 0.01, "max_position_m": 0.59,
                     "max_speed_m_per_s": 0.1, "following_error_m": 0.005,
                     "min_following_error_m": 0.002},
            "telemetry": {"directory": str(tmp_path / "telemetry")},
        }
        if socket_path is not None:
            mapping["socket"] = {"path": str(socket_path)}
        config = config_from_mapping(mapping)
        encoder, valve = open_drivers(config)
        self.service = Service(config, self.clock, encoder, valve, run_id="test-run")
        self.daemon = self.service.daemon

    def start(self, **kwargs: Any) -> None:
        with self.rig.serving():
            self.service.start(**kwargs)

    def run_cycles(self, n: int) -> None:
        target = self.daemon.loop.cycles + n

        def stop_after(tick: Tick) -> None:
            if self.daemon.loop.cycles + 1 >= target:
                self.daemon.loop.stop()

        self.daemon.cycle.on_cycle = stop_after
        self.daemon.loop._stop_requested = False
        self.daemon.run(start_s=self.clock.now_s())

    def close(self) -> None:
        self.service.shutdown()
        self.rig.close()


@pytest.fixture
def notify(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[socket.socket]:
    path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(5.0)
    monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    monkeypatch.setenv("WATCHDOG_USEC", "200000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    yield sock
    sock.close()


def _drain(sock: socket.socket) -> list[str]:
    sock.settimeout(0.0)
    messages: list[str] = []
    try:
        while True:
            messages.append(sock.recv(4096).decode())
    except BlockingIOError:
        pass
    sock.settimeout(5.0)
    return messages


def test_ready_status_watchdog_and_stopping_reach_systemd(tmp_path: Path,
                                                          notify: socket.socket) -> None:
    stack = Stack(tmp_path)
    try:
        stack.start(housekeeping_thread=False)
        ready = notify.recv(4096).decode()
        assert ready.startswith("READY=1\nSTATUS=")
        stack.run_cycles(20)
        stack.service.housekeeping_step(100.0)
        messages = _drain(notify)
        assert "WATCHDOG=1" in messages
        assert any(m.startswith("STATUS=disabled, position 50.0") for m in messages)
    finally:
        stack.close()
    assert any(m.startswith("STOPPING=1") for m in _drain(notify))


def test_a_stalled_loop_stops_the_watchdog_pings(tmp_path: Path,
                                                 notify: socket.socket) -> None:
    stack = Stack(tmp_path)
    try:
        stack.start(housekeeping_thread=False)
        _drain(notify)
        stack.run_cycles(5)
        stack.service.housekeeping_step(10.0)
        assert _drain(notify).count("WATCHDOG=1") == 1
        # the loop makes no progress: however often housekeeping runs, no ping
        for t_s in (10.2, 10.4, 10.6, 10.8):
            stack.service.housekeeping_step(t_s)
        assert "WATCHDOG=1" not in _drain(notify)
        assert stack.service.watchdog_pings == 1
        stack.run_cycles(5)
        stack.service.housekeeping_step(11.0)
        assert _drain(notify).count("WATCHDOG=1") == 1
    finally:
        stack.close()


def test_commands_over_the_socket_drive_the_axis(tmp_path: Path) -> None:
    sock_path = tmp_path / "asmcd.sock"
    stack = Stack(tmp_path, socket_path=sock_path)
    # real-time pacing: the move below really lasts 5 s while the client talks to it
    pace_with_wall_clock(stack.clock)
    stop = threading.Event()
    loop: threading.Thread | None = None
    try:
        stack.start(housekeeping_thread=False)

        started = threading.Event()

        def keep_running(tick: Tick) -> None:
            if stack.daemon.axis.state is not AxisState.STARTING:
                started.set()
            if stop.is_set():
                stack.daemon.loop.stop()

        stack.daemon.cycle.on_cycle = keep_running
        loop = threading.Thread(target=stack.daemon.run, kwargs={"start_s": 0.0}, daemon=True)
        loop.start()
        assert started.wait(30.0)
        assert send_command(sock_path, {"cmd": "enable"})["state"] == "holding"
        with pytest.raises(CommandError, match="soft limits"):
            send_command(sock_path, {"cmd": "move", "to_m": 0.9, "duration_s": 1.0})
        assert send_command(sock_path, {"cmd": "move", "to_m": 0.06,
                                        "duration_s": 5.0})["state"] == "moving"
        status = send_command(sock_path, {"cmd": "status"})
        assert status["run"] == "test-run"
        assert status["valve"]["state"] == "active"
        assert status["telemetry"] is not None
        assert math.isfinite(status["position_m"])
        with pytest.raises(CommandError, match="in progress"):
            send_command(sock_path, {"cmd": "move", "to_m": 0.07, "duration_s": 1.0})
        assert send_command(sock_path, {"cmd": "disable"})["state"] == "disabled"
    finally:
        stop.set()
        stack.daemon.loop.stop()
        if loop is not None:
            loop.join(timeout=30.0)
        stack.close()
    assert stack.daemon.axis.state is AxisState.DISABLED


def test_signals_reach_the_service_sighup_reopens_sigterm_stops(tmp_path: Path) -> None:
    import signal

    stack = Stack(tmp_path)
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT,
                                                       signal.SIGHUP)}
    try:
        stack.start(housekeeping_thread=False)
        stack.service.install_signal_handlers()
        telemetry = stack.service.telemetry
        assert telemetry is not None
        opened = telemetry.stats()["files_opened"]
        os.kill(os.getpid(), signal.SIGHUP)
        telemetry.writer.step()             # what the writer thread does at its next flush
        assert telemetry.stats()["files_opened"] == opened + 1   # closed and opened anew
        os.kill(os.getpid(), signal.SIGTERM)
        assert stack.daemon.cycle.stop_requested
        stack.daemon.run(start_s=stack.clock.now_s())   # returns at once: stop requested
        assert stack.daemon.loop.cycles == 0
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        stack.close()
