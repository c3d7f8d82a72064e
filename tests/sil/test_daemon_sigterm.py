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
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from asmcd.axis import Enable
from asmcd.clock import VirtualClock
from asmcd.daemon import run_until_stopped
from drivers import cia408_protocol as p
from tests.sil.conftest import NMT_COB_ID, SilStack, setpoint_frames

READY_TIMEOUT_S = 120.0
EXIT_TIMEOUT_S = 20.0
RUNNING_AFTER_CYCLES = 30


def pace_with_wall_clock(clock: VirtualClock) -> None:
    """Each advance of the virtual clock waits until the wall clock has caught up."""
    inner = clock.on_advance
    origin_s = time.monotonic() - clock.now_s()

    def paced(from_s: float, to_s: float) -> None:
        if inner is not None:
            inner(from_s, to_s)
        delay_s = origin_s + to_s - time.monotonic()
        if delay_s > 0.0:
            time.sleep(delay_s)

    clock.on_advance = paced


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
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    state_file = tmp_path / "estimates.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "tests.sil.test_daemon_sigterm", str(state_file)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
        cwd=env["PYTHONPATH"])
    try:
        assert proc.stdout is not None
        deadline_s = time.monotonic() + READY_TIMEOUT_S
        line = ""
        while not line.startswith("RUNNING"):
            line = proc.stdout.readline()
            assert line or proc.poll() is None, f"subprocess ended: {proc.stderr.read()}"  # type: ignore[union-attr]
            assert time.monotonic() < deadline_s, "subprocess did not start in time"
        assert line.split()[1:] == ["holding", "active"]
        sent_s = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=EXIT_TIMEOUT_S)
        took_s = time.monotonic() - sent_s
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    report = json.loads(out.strip().splitlines()[-1])
    assert json.loads(state_file.read_text()) == {"kind": "pid", "params": {}}
    return proc.returncode, report, err, took_s


def test_sigterm_stops_the_loop_and_shuts_the_valve_down(tmp_path: Path) -> None:
    code, report, err, took_s = run_and_terminate(tmp_path)
    assert code == 0, err
    assert took_s < EXIT_TIMEOUT_S
    assert report["cycles"] > RUNNING_AFTER_CYCLES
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
