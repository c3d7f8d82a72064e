"""SIGTERM through the daemon's real signal path, in a subprocess.

The subprocess (this module's :func:`main`) builds the lock-step stack, paces the
virtual clock with the wall clock (so the loop runs at its 10 ms period, as the
service does) and calls :func:`asmcd.daemon.run_until_stopped`, which installs the
signal handlers, starts the valve, runs the loop and shuts down. Once the axis has
held for a while it prints ``RUNNING``; the test then sends SIGTERM and waits for
the exit. After ``run_until_stopped`` returns, the script lets the valve emulator
take what was sent during the shutdown and prints what it saw (a sniffer on the CAN
channel and the emulator's own state) as one JSON line.

Start-up of the subprocess (imports, numba cache, the valve bring-up) takes a few
seconds of wall time on this 2-core VM shared with other jobs, so the bounds are
generous: 120 s to get going, 20 s from SIGTERM to exit (the loop itself ends
within one period; the rest is the shutdown and the interpreter's exit).
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from asmcd.axis import Enable
from asmcd.clock import pace_with_wall_clock
from asmcd.daemon import run_until_stopped
from drivers import cia408_protocol as p
from tests.sil.conftest import NMT_COB_ID, SilStack, setpoint_frames

READY_TIMEOUT_S = 120.0
EXIT_TIMEOUT_S = 20.0
RUNNING_AFTER_CYCLES = 30


def main(state_file: str) -> int:
    stack = SilStack(controller={"kind": "pid", "state_file": state_file}, start=False,
                     sniff=True)

    def script(s: SilStack) -> None:
        s.sniffed()  # what is left after the loop ends is the shutdown's
        if s.cycles == 3:
            s.axis.request(Enable())
        elif s.cycles == RUNNING_AFTER_CYCLES:
            print("RUNNING", s.axis.state.value, s.emulator.state.value, flush=True)

    stack.hook = script
    try:
        pace_with_wall_clock(stack.clock)
        run_until_stopped(stack.daemon)
        frames = stack.sniffed()
        stack.serve_emulator()
        print(json.dumps({
            "cycles": stack.cycles,
            "axis_state": stack.axis.state.value,
            "last_exchange": stack.last.exchange,
            "setpoints": setpoint_frames(frames),
            "nmt": [bytes(m.data).hex() for m in frames if m.arbitration_id == NMT_COB_ID],
            "emulator_state": stack.emulator.state.value,
            "emulator_nmt": stack.emulator.nmt_state,
        }), flush=True)
    finally:
        stack.close()
    return 0


def run_and_terminate(tmp_path: Path) -> tuple[int, dict[str, Any], str, float]:
    """Start :func:`main` in a subprocess, SIGTERM it once RUNNING; (code, report, stderr, s)."""
    root = str(Path(__file__).resolve().parents[2])
    state_file = tmp_path / "estimates.json"
    stderr_path = tmp_path / "stderr.txt"
    lines: queue.Queue[str | None] = queue.Queue()
    with stderr_path.open("w") as stderr:
        proc = subprocess.Popen(
            [sys.executable, "-m", "tests.sil.test_daemon_sigterm", str(state_file)],
            stdout=subprocess.PIPE, stderr=stderr, text=True, cwd=root,
            env={**os.environ, "PYTHONPATH": root})
    assert proc.stdout is not None
    stdout = proc.stdout

    def read_lines() -> None:
        for text in stdout:
            lines.put(text)
        lines.put(None)

    reader = threading.Thread(target=read_lines, daemon=True)
    reader.start()
    try:
        line: str | None = ""
        while line is not None and not line.startswith("RUNNING"):
            line = lines.get(timeout=READY_TIMEOUT_S)
        assert line is not None, f"subprocess ended early: {stderr_path.read_text()}"
        assert line.split()[1:] == ["holding", "active"]
        sent_s = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=EXIT_TIMEOUT_S)
        took_s = time.monotonic() - sent_s
        reader.join(timeout=EXIT_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        stdout.close()
    rest = []
    while (text := lines.get_nowait()) is not None:
        rest.append(text)
    report = json.loads(rest[-1])
    assert json.loads(state_file.read_text()) == {"kind": "pid", "params": {}}
    return code, report, stderr_path.read_text(), took_s


def test_sigterm_stops_the_loop_and_shuts_the_valve_down(tmp_path: Path) -> None:
    code, report, err, took_s = run_and_terminate(tmp_path)
    assert code == 0, err
    assert took_s < EXIT_TIMEOUT_S
    assert report["cycles"] >= RUNNING_AFTER_CYCLES  # SIGTERM may land in that cycle
    assert report["axis_state"] == "holding"  # stopped from HOLDING, not through a fault
    # the last cycle still commanded the valve; then the safe state, DISABLED, NMT stop
    assert report["last_exchange"] == "command"
    shutdown = [tuple(sp) for sp in report["setpoints"]]
    assert shutdown[-1] == (p.CONTROL_WORD_DISABLED, 0)
    assert shutdown[:-1] and set(shutdown[:-1]) == {(p.CONTROL_WORD_HOLD, 0)}
    assert report["nmt"] == [p.nmt_payload(p.NMT_STOP, 32).hex()]
    assert report["emulator_state"] == "disabled"
    assert report["emulator_nmt"] == p.NMT_STATE_STOPPED


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1]))
