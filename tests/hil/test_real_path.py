"""The real path: two processes, the kernel's SocketCAN, a pty, the daemon as systemd starts it.

One rig process serves the whole module (see conftest: it is slow to start in a VM);
each scenario starts its own daemon. The first three tests read one daemon run
(enable, a 50 mm move, hold, SIGTERM) recorded with a python-can capture of the bus.
"""

from __future__ import annotations

import json
import random
import signal
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from asmcd.telemetry import TelemetryData, read_telemetry_files, telemetry_files
from tests.hil.conftest import (
    DETECTION_SLACK_S,
    MASTER_NODE_ID,
    START_TIMEOUT_S,
    VALVE_NODE_ID,
    WATCHDOG_USEC,
    Daemon,
    Rig,
    RigHolder,
    Workspace,
    daemon_tables,
    record_result,
    wait_for,
)

MOVE_M = 0.05
MOVE_SPEED_M_PER_S = 0.01
"""50 mm at 10 mm/s average (cubic profile: 15 mm/s peak), 5 s: long enough to track."""
HOLD_CYCLES = 40
FOREIGN_FRAMES = 200
"""Back to back: within a socket's default receive buffer (~200 frames), and within what
the emulated rig drains before its heartbeat is late (2000 made it 1 s late in the VM)."""

NMT_START, NMT_STOP, NMT_PRE_OPERATIONAL = 0x01, 0x02, 0x80
HB_OPERATIONAL, HB_STOPPED, HB_PRE_OPERATIONAL = 0x05, 0x04, 0x7F
COB_NMT, COB_SYNC = 0x000, 0x080
COB_RPDO1 = 0x200 + VALVE_NODE_ID
COB_VALVE_HEARTBEAT = 0x700 + VALVE_NODE_ID
COB_MASTER_HEARTBEAT = 0x700 + MASTER_NODE_ID
VALVE_FAULT_STATES = ("fault_reaction", "fault_hold", "fault_disabled")
HEARTBEAT_STATES = {0x00, HB_STOPPED, HB_OPERATIONAL, HB_PRE_OPERATIONAL}


def wait_cycles(daemon: Daemon, cycles: int) -> dict[str, Any]:
    """Let the loop run ``cycles`` more cycles (a hold is a number of periods)."""
    target = daemon.status()["timing"]["cycles"] + cycles
    status: dict[str, Any] = wait_for(
        lambda: (s := daemon.status())["timing"]["cycles"] >= target and s,
        60.0 + cycles * daemon.period_s * 20, f"{cycles} cycles", poll_s=0.1,
        alive=daemon.process)
    return status


def read_run_telemetry(daemon: Daemon) -> TelemetryData:
    """The daemon's telemetry: whole after it stopped, the flushed blocks while it runs."""
    return read_telemetry_files(telemetry_files(daemon.telemetry_dir))


class _Seen(can.Listener):
    """Remembers the frames the capture received (to await the last one, not to analyse)."""

    def __init__(self) -> None:
        self.frames: list[tuple[int, bytes]] = []

    def on_message_received(self, msg: can.Message) -> None:
        self.frames.append((msg.arbitration_id, bytes(msg.data)))


@dataclass
class TrackedRun:
    daemon: Daemon
    start_m: float
    target_m: float
    holding_status: dict[str, Any]
    cli_status: dict[str, Any]
    rig_after_hold: dict[str, Any]
    rig_after_stop: dict[str, Any]
    exit_code: int
    sigterm_at_s: float
    capture_path: Path
    cli_outputs: list[str]


@pytest.fixture(scope="module")
def tracked_run(rig_holder: RigHolder, workspace: Workspace, can_channel: str
                ) -> Iterator[TrackedRun]:
    """Capture on; daemon up; enable, move 50 mm, hold (CLI); SIGTERM; capture off."""
    rig = rig_holder.get()
    folder = workspace.folder("tracked")
    capture_path = folder / "capture.log"
    bus = can.Bus(interface="socketcan", channel=can_channel)
    logger = can.Logger(str(capture_path))
    seen = _Seen()
    notifier = can.Notifier(bus, [logger, seen])
    daemon = Daemon(folder, daemon_tables(folder, rig, can_channel))
    try:
        record_result("daemon_start", name="tracked",
                      ready_s=daemon.wait_ready() - daemon.process.started_s)
        daemon.wait_state("disabled")
        enable = daemon.cli("enable")
        assert enable.returncode == 0, enable.stderr
        holding = daemon.wait_state("holding")
        start_m = holding["position_m"]
        target_m = round(start_m + MOVE_M, 4)
        move = daemon.cli("move", "--to", f"{target_m}", "--speed", f"{MOVE_SPEED_M_PER_S}")
        assert move.returncode == 0, move.stderr
        daemon.wait_state("holding", timeout_s=60.0 + 20 * MOVE_M / MOVE_SPEED_M_PER_S)
        holding_status = wait_cycles(daemon, HOLD_CYCLES)
        rig_after_hold = rig.status()
        status_cli = daemon.cli("status", "--json")
        assert status_cli.returncode == 0, status_cli.stderr
        cli_status = json.loads(status_cli.stdout)
        sigterm_at_s = daemon.process.signal(signal.SIGTERM)
        exit_code = daemon.process.wait(START_TIMEOUT_S)
        stop_frame = (COB_NMT, bytes([NMT_STOP, VALVE_NODE_ID]))
        wait_for(lambda: stop_frame in seen.frames, 30.0, "the NMT stop in the capture")
        wait_for(lambda: rig.status()["valve_nmt_state"] == HB_STOPPED, 30.0,
                 "the valve to be NMT stopped")
        rig_after_stop = rig.status()
    finally:
        notifier.stop()
        logger.stop()
        bus.shutdown()
        daemon.close()
    yield TrackedRun(daemon, start_m, target_m, holding_status, cli_status, rig_after_hold,
                     rig_after_stop, exit_code, sigterm_at_s, capture_path,
                     [enable.stdout, move.stdout])


def test_enable_move_50mm_and_hold_is_tracked(tracked_run: TrackedRun) -> None:
    run = tracked_run
    events = run.daemon.process.log_events()
    moves = [e for e in events if e.get("event") == "move_done"]
    programs = [e for e in events if e.get("event") == "program_done"]
    assert len(moves) == 1 and moves[0]["completed"], moves
    assert len(programs) == 1, programs
    move = moves[0]
    assert move["to_m"] == pytest.approx(run.target_m)
    # the daemon's status and the operator's CLI agree: holding at the target
    for status in (run.holding_status, run.cli_status):
        assert status["state"] == "holding"
        assert status["fault"] is None
        assert status["x_d_m"] == pytest.approx(run.target_m, abs=1e-9)
        assert abs(status["position_m"] - run.target_m) < 0.1e-3
    assert "holding" in run.cli_outputs[0] and "accepted" in run.cli_outputs[1]
    # the rod itself (the rig's plant, not what the daemon believes) is at the target
    assert abs(run.rig_after_hold["position_m"] - run.target_m) < 0.1e-3
    # telemetry: the reference went from start to target, the error stayed small
    data = read_run_telemetry(run.daemon)
    codes = data.header["codes"]["state"]
    moving = data.column("state") == codes["moving"]
    t_moving = data.column("t_s")[moving]
    assert t_moving[-1] - t_moving[0] == pytest.approx(MOVE_M / MOVE_SPEED_M_PER_S, rel=0.05)
    x_d = data.column("x_d_m")[moving]
    assert x_d[0] == pytest.approx(run.start_m, abs=0.1e-3)
    assert x_d[-1] == pytest.approx(run.target_m, abs=0.1e-3)
    e = data.column("e_m")[moving]
    max_abs_e = float(np.max(np.abs(e)))
    # the log's per-move figure is the telemetry's (the measured figures also go to the
    # results file)
    assert max_abs_e == pytest.approx(move["max_abs_error_m"], rel=1e-6, abs=1e-9)
    # Bound for PID at 50 ms on this plant under software emulation. Measured: 0.25-0.27 mm
    # in most VM runs, 0.62 mm in one CI run where the guest's cycles ran late (exec up to
    # 36 ms of the 50 ms period): in the VM this figure depends on scheduling, so the gate
    # is 1 mm (well inside the axis's own 2 mm following-error envelope at this speed) and
    # the figure itself goes to the results file. The error at the profile's last cycle
    # varies with the cycle timing and is not bounded apart: the hold above must settle.
    assert max_abs_e < 1.0e-3
    record_result("tracking", period_s=run.daemon.period_s, max_abs_error_m=max_abs_e,
                  rms_error_m=move["rms_error_m"], final_error_m=move["final_error_m"],
                  true_position_error_after_hold_m=run.rig_after_hold["position_m"]
                  - run.target_m, timing=run.holding_status["timing"])


def test_sigterm_is_a_controlled_stop_with_complete_telemetry(tracked_run: TrackedRun
                                                               ) -> None:
    run = tracked_run
    assert run.exit_code == 0, run.daemon.process.tail()
    events = [e.get("event") for e in run.daemon.process.log_events()]
    for name in ("stopping", "telemetry_closed", "stopped"):
        assert name in events, (name, events[-10:])
    # systemd's view: READY once, STOPPING after the signal, no watchdog gap
    notify = run.daemon.notify
    ready = notify.times_of("READY=1")
    stopping = notify.times_of("STOPPING=1")
    assert len(ready) == 1 and len(stopping) == 1
    assert stopping[0] >= run.sigterm_at_s
    pings = [t for t in notify.times_of("WATCHDOG=1") if ready[0] <= t <= stopping[0]]
    marks = [ready[0], *pings, stopping[0]]
    gaps = np.diff(marks)
    assert len(pings) >= (stopping[0] - ready[0]) / (WATCHDOG_USEC * 1e-6) - 1
    assert gaps.max() < WATCHDOG_USEC * 1e-6, "systemd would have killed the service"
    # the valve: safe, DISABLED, NMT stopped, by the daemon's stop sequence
    assert run.rig_after_stop["valve_state"] == "disabled"
    assert run.rig_after_stop["spool_setpoint"] == 0.0
    # telemetry: closed with its end block, every cycle recorded, none dropped
    data = read_run_telemetry(run.daemon)
    stopped = next(e for e in run.daemon.process.log_events() if e.get("event") == "stopped")
    assert data.closed, data.notes
    assert data.dropped_rows == 0
    assert len(data) == stopped["cycles"]
    assert np.all(np.diff(data.row_index) == 1)
    record_result("sigterm", exit_code=run.exit_code, stop_s=stopping[0] - run.sigterm_at_s,
                  watchdog_pings=len(pings), watchdog_max_gap_s=float(gaps.max()),
                  telemetry_rows=len(data), cycles=stopped["cycles"])


def test_bus_capture_matches_what_the_daemon_claims(tracked_run: TrackedRun) -> None:
    run = tracked_run
    frames = [m for m in can.LogReader(str(run.capture_path))
              if not m.is_error_frame and not m.is_extended_id]
    assert frames, "empty capture"
    data = read_run_telemetry(run.daemon)
    period_s = run.daemon.period_s
    # NMT: pre-operational (to configure), start, and at the stop: stop
    nmt = [bytes(m.data) for m in frames if m.arbitration_id == COB_NMT]
    assert all(len(d) == 2 and d[1] == VALVE_NODE_ID for d in nmt), nmt
    commands = [d[0] for d in nmt]
    assert commands[-2:] == [NMT_START, NMT_STOP], commands
    assert set(commands[:-2]) == {NMT_PRE_OPERATIONAL}, commands
    start_at, stop_at = (next(m.timestamp for m in frames if m.arbitration_id == COB_NMT
                              and bytes(m.data) == bytes([command, VALVE_NODE_ID]))
                         for command in (NMT_START, NMT_STOP))
    # setpoint PDOs: one per cycle (and the stop sequence's safe + disabled), each
    # followed by a SYNC; their spacing is the loop's, as its telemetry says
    rpdo = [m for m in frames if m.arbitration_id == COB_RPDO1]
    syncs = [m for m in frames if m.arbitration_id == COB_SYNC]
    cycles = len(data)
    assert cycles <= len(rpdo) <= cycles + 3
    assert len(syncs) == len(rpdo)
    loop_rpdo = np.array([m.timestamp for m in rpdo[:cycles]])
    intervals = np.diff(loop_rpdo)
    wake = data.column("t_s")
    claimed = np.diff(wake)
    ticks = np.diff(data.column("tick"))
    assert np.mean(intervals) == pytest.approx(np.mean(claimed), abs=1e-3)
    assert np.mean(intervals) == pytest.approx(period_s * np.mean(ticks), rel=0.01)
    # each interval is the claimed wake-up interval give or take the execution time
    # before the send: bounded by the longest cycle the daemon itself measured
    exec_max_s = float(np.nanmax(data.column("prev_exec_s")))
    deviation = np.abs(intervals - claimed)
    assert deviation.max() <= exec_max_s + 0.005
    # heartbeats: the master's (this daemon, 0x05 while running) at its period, ending
    # at the stop; the valve's state as the daemon drove it
    master = [m for m in frames if m.arbitration_id == COB_MASTER_HEARTBEAT]
    assert master and all(bytes(m.data) == bytes([HB_OPERATIONAL]) for m in master)
    master_t = np.array([m.timestamp for m in master])
    assert master_t[0] >= start_at - 1e-3 and master_t[-1] <= stop_at + 1e-3
    master_gaps = np.diff(master_t)
    assert float(np.median(master_gaps)) == pytest.approx(0.1, rel=0.2)
    assert master_gaps.max() < run.daemon.tables["valve"]["master_heartbeat_timeout_s"]
    valve_hb = [m.data[0] for m in frames if m.arbitration_id == COB_VALVE_HEARTBEAT]
    collapsed = [s for i, s in enumerate(valve_hb) if i == 0 or valve_hb[i - 1] != s]
    assert collapsed[-2:] == [HB_OPERATIONAL, HB_STOPPED], collapsed
    assert set(collapsed) <= HEARTBEAT_STATES, collapsed
    record_result("capture", frames=len(frames), rpdo=len(rpdo), cycles=cycles,
                  period_s=period_s, interval_mean_s=float(np.mean(intervals)),
                  interval_median_s=float(np.median(intervals)),
                  interval_std_s=float(np.std(intervals)),
                  interval_p99_s=float(np.percentile(intervals, 99)),
                  interval_min_s=float(intervals.min()), interval_max_s=float(intervals.max()),
                  max_deviation_from_telemetry_s=float(deviation.max()),
                  exec_max_s=exec_max_s, skipped_ticks=int(np.sum(ticks - 1)),
                  master_heartbeat_median_s=float(np.median(master_gaps)),
                  master_heartbeat_max_s=float(master_gaps.max()),
                  nmt=[hex(c) for c in commands], valve_heartbeat_states=collapsed)


def _foreign_frames(rng: random.Random, count: int) -> list[can.Message]:
    """Frames of other nodes and of no CANopen service of this link (never its own ids)."""
    own = {COB_NMT, COB_SYNC, COB_RPDO1, COB_VALVE_HEARTBEAT, COB_MASTER_HEARTBEAT,
           0x080 + VALVE_NODE_ID, 0x180 + VALVE_NODE_ID, 0x580 + VALVE_NODE_ID,
           0x600 + VALVE_NODE_ID}
    frames = []
    for i in range(count):
        kind = i % 4
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(9)))
        if kind == 0:
            frames.append(can.Message(arbitration_id=rng.randrange(1 << 29), data=data,
                                      is_extended_id=True))
        elif kind == 1:
            frames.append(can.Message(arbitration_id=0x705, data=bytes([HB_OPERATIONAL]),
                                      is_extended_id=False))
        else:
            can_id = rng.randrange(0x800)
            while can_id in own:
                can_id = rng.randrange(0x800)
            frames.append(can.Message(arbitration_id=can_id, data=data, is_extended_id=False,
                                      is_remote_frame=kind == 3 and not data,
                                      dlc=len(data)))
    return frames


def _send_burst(bus: can.BusABC, frames: list[can.Message]) -> int:
    sent = 0
    for msg in frames:
        try:
            bus.send(msg, timeout=1.0)
        except can.CanError:
            continue  # vcan's queue full: the burst is as dense as the kernel allows
        sent += 1
    return sent


def test_foreign_frames_and_encoder_garbage_never_move_the_axis(
        rig: Rig, start_daemon: Any, can_channel: str) -> None:
    daemon: Daemon = start_daemon(rig, "foreign")
    daemon.wait_state("disabled")
    daemon.command("enable")
    before = daemon.wait_state("holding")
    hold_m = before["x_d_m"]
    unknown_before = before["valve"]["unknown_frames"]
    with can.Bus(interface="socketcan", channel=can_channel) as bus:
        sent = _send_burst(bus, _foreign_frames(random.Random(7), FOREIGN_FRAMES))
    assert sent == FOREIGN_FRAMES
    # the daemon received every one, counted it as foreign, and went on holding: the
    # rod (the plant's, not what the daemon believes) stays at the hold reference
    counted = wait_for(lambda: (s := daemon.status())["valve"]["unknown_frames"]
                       >= unknown_before + sent and s, 60.0, "the foreign frames counted",
                       alive=daemon.process)
    foreign_counted = counted["valve"]["unknown_frames"] - unknown_before
    after = wait_cycles(daemon, 20)
    assert after["state"] == "holding" and after["fault"] is None
    assert after["x_d_m"] == hold_m
    assert abs(rig.status()["position_m"] - hold_m) < 0.1e-3
    # garbage on the encoder line: the daemon faults on it, the valve goes safe, no
    # garbage becomes a position; the daemon stays up and says why
    rig.request("encoder_faults", garbage=True)
    garbage_at_s = time.monotonic()
    faulted = daemon.wait_state("fault", timeout_s=60.0)
    detected_s = time.monotonic() - garbage_at_s
    assert faulted["fault"]["code"] == "encoder", faulted["fault"]
    assert faulted["output_safe"] is True and faulted["output_u"] == 0.0
    assert faulted["encoder"]["frames_bad"] > 0
    assert abs(faulted["position_m"] - hold_m) < 0.1e-3
    wait_for(lambda: rig.status()["valve_state"] == "hold", 30.0, "the valve in HOLD")
    still = wait_cycles(daemon, 50)
    assert still["state"] == "fault" and daemon.process.alive()
    assert still["position_m"] == faulted["position_m"]
    rig_now = rig.status()
    assert rig_now["spool_setpoint"] == 0.0 and rig_now["encoder_faults"]["garbage"]
    # with the spool centred the rod only creeps by the piston's internal leakage
    # (~0.05 mm/s measured on this plant); any valve opening would move it faster
    assert abs(rig_now["velocity_m_per_s"]) < 0.5e-3

    def fault_rows() -> tuple[TelemetryData, Any] | None:
        telemetry = read_run_telemetry(daemon)
        rows = telemetry.column("state") == telemetry.header["codes"]["state"]["fault"]
        return (telemetry, rows) if rows.sum() >= 10 else None

    telemetry, faulted_rows = wait_for(fault_rows, 30.0, "fault rows in the telemetry")
    assert np.all(telemetry.column("u")[faulted_rows] == 0.0)
    measured = telemetry.column("x_meas_m")[faulted_rows]
    valid = measured[np.isfinite(measured)]
    assert np.all(np.abs(valid - hold_m) < 0.1e-3), "a garbage frame became a position"
    # the cause gone, a reset clears the fault
    rig.request("encoder_faults", clear=True)
    wait_for(lambda: daemon.status()["encoder"]["ok"], 30.0, "valid encoder samples")
    daemon.command("reset")
    assert daemon.wait_state("disabled")["fault"] is None
    record_result("foreign_and_garbage", foreign_sent=sent, foreign_counted=foreign_counted,
                  garbage_detected_within_s=detected_s,
                  frames_bad=faulted["encoder"]["frames_bad"],
                  rod_velocity_in_fault_m_per_s=rig_now["velocity_m_per_s"],
                  hold_error_after_burst_m=after["following_error_m"])


def test_daemon_killed_valve_goes_fail_safe_by_itself(rig: Rig, start_daemon: Any) -> None:
    rpdo_timeout_s = 0.5
    # the master heartbeat consumer is set longer so that the RPDO deadline is what trips
    daemon: Daemon = start_daemon(rig, "sigkill", {"valve": {
        "rpdo_timeout_s": rpdo_timeout_s, "master_heartbeat_timeout_s": 2.0}})
    daemon.wait_state("disabled")
    daemon.command("enable")
    holding = daemon.wait_state("holding")
    daemon.command("move", to_m=round(holding["position_m"] + MOVE_M, 4),
                   speed_m_per_s=MOVE_SPEED_M_PER_S)
    wait_cycles(daemon, 50)
    moving = rig.status()
    assert moving["valve_state"] == "active" and moving["spool_setpoint"] != 0.0
    emcy_before = len(moving["emcy_codes"])
    killed_at_s = daemon.process.signal(signal.SIGKILL)
    daemon.process.wait(30.0)
    failed = wait_for(lambda: (s := rig.status())["valve_state"] in VALVE_FAULT_STATES and s,
                      rpdo_timeout_s + 30.0, "the valve's fail-safe")
    fault_at_s = next(t for t, state in failed["valve_transitions"]
                      if state in VALVE_FAULT_STATES and t >= killed_at_s)
    after_last_rpdo_s = fault_at_s - failed["last_rpdo_s"]
    after_kill_s = fault_at_s - killed_at_s
    assert failed["emcy_codes"][emcy_before:][:1] == [0x8250], failed["emcy_codes"]
    # the valve's own deadline: not before it, and within it plus the rig's step and
    # the emulator thread's tick (the slack covers a descheduled rig in the VM)
    assert rpdo_timeout_s - 0.01 <= after_last_rpdo_s <= rpdo_timeout_s + DETECTION_SLACK_S
    assert after_kill_s <= rpdo_timeout_s + DETECTION_SLACK_S
    # the spool is centred: the rod stops
    settled = wait_for(lambda: (s := rig.status())["spool_setpoint"] == 0.0 and s, 30.0,
                       "the spool centred")
    later = wait_for(lambda: (s := rig.status())["now_s"] >= settled["now_s"] + 1.0 and s,
                     30.0, "a second of rig time", poll_s=0.1)
    assert abs(later["position_m"] - settled["position_m"]) < 0.5e-3
    record_result("sigkill", rpdo_timeout_s=rpdo_timeout_s,
                  fail_safe_after_last_rpdo_s=after_last_rpdo_s,
                  fail_safe_after_kill_s=after_kill_s, emcy=hex(0x8250),
                  drift_after_m=later["position_m"] - settled["position_m"])


def test_rig_killed_daemon_faults_within_its_timeouts(rig_holder: RigHolder,
                                                      start_daemon: Any) -> None:
    rig = rig_holder.get()
    daemon: Daemon = start_daemon(rig, "rigkill")
    daemon.wait_state("disabled")
    daemon.command("enable")
    daemon.wait_state("holding")
    wait_cycles(daemon, 20)
    killed_at_s = rig.process.signal(signal.SIGKILL)
    rig.process.wait(30.0)
    valve = daemon.tables["valve"]
    axis = daemon.tables["axis"]
    encoder_bound_s = axis["encoder_stale_s"] + axis["encoder_max_bad_cycles"] * daemon.period_s
    faulted = daemon.wait_state("fault", timeout_s=60.0)
    fault = faulted["fault"]
    fault_after_s = fault["at_s"] - killed_at_s
    assert fault["code"] in ("encoder", "valve"), fault
    assert faulted["output_safe"] is True and faulted["output_u"] == 0.0
    assert fault_after_s <= max(encoder_bound_s, valve["heartbeat_timeout_s"]) \
        + DETECTION_SLACK_S
    # the valve driver also latches the lost heartbeat, within its timeout
    lost = wait_for(lambda: (s := daemon.status())["valve"]["fault"] and s,
                    valve["heartbeat_timeout_s"] + 30.0, "the valve driver's fault",
                    alive=daemon.process)
    heartbeat_seen_s = time.monotonic() - killed_at_s
    assert "heartbeat" in lost["valve"]["fault"] or "TPDO" in lost["valve"]["fault"], \
        lost["valve"]
    assert daemon.process.alive()
    still = wait_cycles(daemon, 20)
    assert still["state"] == "fault" and still["output_safe"] is True
    record_result("rig_killed", fault_code=fault["code"], fault_reason=fault["reason"],
                  fault_after_kill_s=fault_after_s, encoder_bound_s=encoder_bound_s,
                  valve_fault=lost["valve"]["fault"],
                  valve_fault_seen_within_s=heartbeat_seen_s,
                  heartbeat_timeout_s=valve["heartbeat_timeout_s"])
