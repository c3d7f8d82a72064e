"""The service shell around the daemon: commands, systemd, logs, telemetry, signals.

:class:`Service` is what ``asmcd run --config FILE`` runs (and, pointed at the
in-process simulated rig, what ``asmcd demo`` runs). The control loop owns the main
thread; around it:

* the command socket (:mod:`asmcd.commands`) on its own thread, whose requests reach
  the axis through its thread-safe queue and are answered once the loop took them;
* a housekeeping thread that, off the loop thread, turns the axis's events into log
  lines (state changes, move start/end with its accuracy, faults with reasons), logs
  the timing statistics every ``loop.status_interval_s``, sends ``STATUS=`` and — only
  while the loop keeps completing cycles — ``WATCHDOG=1`` to systemd, so a stalled
  loop stops the pings and systemd restarts the service;
* the telemetry writer thread (:mod:`asmcd.telemetry`).

Signals: SIGTERM/SIGINT end the loop at the end of the current cycle, then the valve
is made safe and stopped, telemetry flushed and the estimates saved; SIGHUP reopens
the log file and starts a new telemetry file.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from types import FrameType
from typing import Any

import structlog

from asmcd import logs
from asmcd.axis import (
    CommandRejected,
    Disable,
    Enable,
    QuickStop,
    Reset,
    ResetAdaptation,
    RunProgram,
    Stop,
)
from asmcd.capture import CanCapture
from asmcd.clock import Clock
from asmcd.commands import CommandError, CommandServer, Request
from asmcd.config import DaemonConfig
from asmcd.daemon import Daemon
from asmcd.systemd import Notifier, watchdog_interval_s
from asmcd.telemetry import Telemetry
from drivers.base import Encoder, Valve

log = structlog.get_logger("asmcd")

_SIMPLE_COMMANDS = {"enable": Enable, "disable": Disable, "stop": Stop, "quick_stop": QuickStop,
                    "reset": Reset, "reset_adaptation": ResetAdaptation}


class Service:
    """One daemon run with its shell; see the module docstring."""

    def __init__(self, config: DaemonConfig, clock: Clock, encoder: Encoder, valve: Valve, *,
                 run_id: str, notifier: Notifier | None = None) -> None:
        self.config = config
        self.run_id = run_id
        self.daemon = Daemon(config, clock, encoder, valve)
        self.notifier = notifier or Notifier()
        self.telemetry = Telemetry.from_settings(
            config.telemetry, self.daemon.controller, run_id=run_id,
            period_s=config.loop.period_s, header_extra=config.summary(),
            on_report=self._telemetry_report)
        if self.telemetry is not None:
            self.daemon.cycle.recorder = self.telemetry.recorder
        self.capture: CanCapture | None = None
        self.server: CommandServer | None = None
        if config.socket.path is not None:
            self.server = CommandServer(config.socket.path, self.handle, group=config.socket.group,
                                        mode=config.socket.mode)
        self._stop = threading.Event()
        self._housekeeper = threading.Thread(target=self._housekeeping, name="asmcd-housekeeping",
                                             daemon=True)
        self.command_timeout_s = max(2.0, 50.0 * config.loop.period_s)
        self._watchdog_s = watchdog_interval_s()
        self.watchdog_pings = 0
        self._next_ping_s = -math.inf
        self._cycles_at_ping = -1
        self._next_stats_s = -math.inf
        self._last_status = ""
        self._last_overruns = 0

    # --- commands (socket thread) ---------------------------------------------------------

    def handle(self, request: Request) -> dict[str, Any]:
        """Execute one validated request; raises CommandError with the refusal."""
        axis = self.daemon.axis
        if request.cmd == "status":
            return {"run": self.run_id, **self.daemon.status(),
                    "telemetry": self.telemetry.stats() if self.telemetry else None}
        if request.cmd in ("move", "program"):
            command: Any = RunProgram(request.moves)
        else:
            command = _SIMPLE_COMMANDS[request.cmd]()
        try:
            ticket = axis.request(command)
        except CommandRejected as err:
            raise CommandError(str(err)) from err
        if not ticket.wait(self.command_timeout_s):
            raise CommandError(f"the control loop did not take the command within "
                               f"{self.command_timeout_s:g} s")
        if ticket.error is not None:
            raise CommandError(ticket.error)
        log.info("command", cmd=request.cmd, moves=len(request.moves) or None)
        return {"state": axis.state.value}

    # --- housekeeping (its own thread) ------------------------------------------------------

    _TELEMETRY_INFO = frozenset({"telemetry_file_opened", "telemetry_rotated",
                                 "telemetry_reopened", "telemetry_file_deleted",
                                 "telemetry_recovered", "telemetry_directory_recreated"})

    def _telemetry_report(self, event: str, fields: dict[str, Any]) -> None:
        (log.info if event in self._TELEMETRY_INFO else log.warning)(event, **fields)

    def _status_line(self) -> str:
        axis = self.daemon.axis
        text = f"{axis.state.value}, position {axis.position_m * 1e3:.3f} mm"
        if axis.fault is not None:
            text += f", fault: {axis.fault.reason}"
        return text

    def _log_events(self) -> None:
        for event in self.daemon.axis.drain_events():
            kind = event.pop("event")
            if kind == "fault":
                log.error("fault", **event)
            elif kind == "state":
                log.info("state", **event)
            else:
                log.info(kind, **event)

    def housekeeping_step(self, now_s: float) -> None:
        """One pass of the housekeeping thread at monotonic time ``now_s``.

        Logs queued axis events; pings the watchdog if it is due *and* the loop has
        completed a cycle since the last ping; sends STATUS when it changed; logs the
        timing statistics (and new overruns) every ``loop.status_interval_s``.
        """
        loop = self.daemon.loop
        self._log_events()
        if self._watchdog_s is not None and now_s >= self._next_ping_s:
            if loop.cycles != self._cycles_at_ping:
                self.notifier.watchdog()
                self.watchdog_pings += 1
                self._cycles_at_ping = loop.cycles
            self._next_ping_s = now_s + self._watchdog_s
        status = self._status_line()
        if status != self._last_status:
            self.notifier.status(status)
            self._last_status = status
        if now_s >= self._next_stats_s:
            if loop.overruns != self._last_overruns:
                log.warning("overruns", new=loop.overruns - self._last_overruns,
                            total=loop.overruns, skipped_ticks=loop.skipped_ticks)
                self._last_overruns = loop.overruns
            if loop.cycles:
                log.info("timing", **{k: v for k, v in loop.summary().as_dict().items()
                                      if not (isinstance(v, float) and math.isnan(v))})
            self._next_stats_s = now_s + self.config.loop.status_interval_s

    def _housekeeping(self) -> None:
        tick_s = min(0.1, self._watchdog_s or 0.1)
        self._next_stats_s = time.monotonic() + self.config.loop.status_interval_s
        while not self._stop.wait(tick_s):
            self.housekeeping_step(time.monotonic())
        self._log_events()

    # --- lifecycle (main thread) ---------------------------------------------------------

    def install_signal_handlers(self) -> None:
        """The daemon's SIGTERM/SIGINT (end the loop); SIGHUP reopens log and telemetry."""
        self.daemon.install_signal_handlers()

        def reopen(signum: int, frame: FrameType | None) -> None:
            logs.reopen()
            if self.telemetry is not None:
                self.telemetry.request_reopen()

        signal.signal(signal.SIGHUP, reopen)

    def start(self, *, housekeeping_thread: bool = True) -> None:
        """Bring the valve up and start the threads around the loop; READY to systemd.

        Without the housekeeping thread (lock-step tests) the caller drives
        :meth:`housekeeping_step` itself.
        """
        log.info("starting", **self.config.summary())
        self.capture = CanCapture.from_config(self.config, self.run_id)
        if self.capture is not None:
            self.capture.start()  # before the valve's bring-up, to record it; never fatal
        self.daemon.start()
        if self.telemetry is not None:
            self.telemetry.start()
        if self.server is not None:
            self.server.start()
        if housekeeping_thread:
            self._housekeeper.start()
        self.notifier.ready(self._status_line())
        log.info("ready", socket=str(self.config.socket.path) if self.server else None)

    def run(self, start_s: float | None = None) -> None:
        """Start everything, run the loop until stopped, then stop in order."""
        try:
            self.start()
            self.daemon.run(start_s)
        finally:
            self.shutdown()

    def shutdown(self) -> None:
        self.notifier.stopping("controlled stop")
        log.info("stopping")
        self.daemon.request_stop()
        if not self.daemon.closed:
            log.info("drivers", encoder=self.daemon.encoder.stats(),
                     valve=self.daemon.valve.stats(), driver_errors=self.daemon.cycle.driver_errors)
        self.daemon.shutdown()
        self._stop.set()
        if self._housekeeper.is_alive():
            self._housekeeper.join(timeout=2.0)
        else:
            self._log_events()
        if self.server is not None:
            self.server.close()
        if self.capture is not None:
            self.capture.stop()
        if self.telemetry is not None:
            self.telemetry.close()
            log.info("telemetry_closed", **self.telemetry.stats())
        log.info("stopped", **{k: v for k, v in self.daemon.loop.summary().as_dict().items()
                                if not (isinstance(v, float) and math.isnan(v))})
        self.notifier.close()
