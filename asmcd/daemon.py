"""The daemon: wires configuration, drivers, axis and loop, and runs the control cycle.

One control cycle (:class:`ControlCycle`, the loop's body)::

    encoder.read(now)        -> EncoderSample     (never blocks)
    valve.poll(now)          -> ValveStatus       (never blocks; heartbeat, EMCY, faults)
    axis.cycle(...)          -> output u or safe  (state machine, supervisor, controller)
    valve.command(u) | valve.safe() | valve.reset_fault()   (one exchange)
    recorder.record(...)     -> ring buffer       (no I/O on the loop thread)

A driver error inside the cycle (a serial port that vanished, a CAN send refused)
is turned into a fault reason for the axis, never into an exception that ends the
loop: the valve gets its safe state in the same cycle and the daemon stays up to
say why. :class:`Daemon` owns start-up (valve to ACTIVE, state file), the loop,
signals, and the controlled stop (safe, DISABLED, NMT stop, state saved).
"""

from __future__ import annotations

import json
import math
import os
import signal
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any, Protocol

import structlog

from asmcd import realtime
from asmcd.axis import Axis, AxisState
from asmcd.clock import Clock
from asmcd.config import DaemonConfig
from asmcd.control import Controller, make_controller
from asmcd.errors import AsmcdError
from asmcd.estimate import VelocityEstimator
from asmcd.loop import FixedPeriodLoop, Tick
from drivers.base import (
    Encoder,
    EncoderSample,
    Valve,
    ValveState,
    ValveStatus,
    encoder_class,
    valve_class,
)
from drivers.errors import DriverError

log = structlog.get_logger("asmcd.daemon")


class CycleRecorder(Protocol):
    """Where each cycle's record goes (the telemetry ring buffer); must be cheap."""

    def record(self, tick: Tick, cycle: ControlCycle) -> None: ...


class _NoRecorder:
    def record(self, tick: Tick, cycle: ControlCycle) -> None:
        pass


class ControlCycle:
    """The loop body; see the module docstring. Holds the last sample and status."""

    def __init__(self, encoder: Encoder, valve: Valve, axis: Axis,
                 recorder: CycleRecorder | None = None) -> None:
        self.encoder = encoder
        self.valve = valve
        self.axis = axis
        self.recorder: CycleRecorder = recorder or _NoRecorder()
        self.gc_hold: realtime.GcHold | None = None
        """Set by the daemon when ``loop.realtime.freeze_gc`` asks for it."""
        self.sample: EncoderSample | None = None
        self.valve_status: ValveStatus | None = None
        self.valve_error: str | None = None
        self.driver_errors = 0
        self.stop_requested = False
        self.on_cycle: Callable[[Tick], None] | None = None

    def __call__(self, tick: Tick) -> bool:
        now_s = tick.wake_s
        try:
            sample = self.encoder.read(now_s)
        except DriverError as err:
            self.driver_errors += 1
            sample = EncoderSample(math.nan, -math.inf, -1, False, f"encoder driver: {err}")
        try:
            status = self.valve.poll(now_s)
        except DriverError as err:
            self.driver_errors += 1
            status = ValveStatus(ValveState.UNKNOWN, math.nan, now_s, fault=f"valve driver: {err}")
        if self.valve_error is not None and status.fault is None:
            status = ValveStatus(status.state, status.spool_actual, status.stamp_s,
                                 fault=self.valve_error)
        self.sample = sample
        self.valve_status = status
        axis = self.axis
        axis.cycle(now_s, sample, status, tick.overrun_fault)
        if self.gc_hold is not None:
            self.gc_hold.update(axis.state.enabled)
        try:
            if axis.valve_reset_requested:
                self.valve.reset_fault(now_s)
            elif axis.output_safe:
                self.valve.safe(now_s)
            else:
                self.valve.command(axis.output_u, now_s)
            self.valve_error = None
        except DriverError as err:
            self.driver_errors += 1
            self.valve_error = f"valve send failed: {err}"
        self.recorder.record(tick, self)
        if self.on_cycle is not None:
            self.on_cycle(tick)
        return not self.stop_requested


@dataclass(frozen=True, slots=True)
class SavedEstimates:
    """The adaptive estimates persisted across restarts (state file, JSON)."""

    kind: str
    params: dict[str, float]

    @staticmethod
    def load(path: Path) -> SavedEstimates | None:
        try:
            data = json.loads(path.read_text())
            params = {str(k): float(v) for k, v in data["params"].items()}
            if not all(math.isfinite(v) for v in params.values()):
                raise ValueError("non-finite estimate")
            return SavedEstimates(kind=str(data["kind"]), params=params)
        except FileNotFoundError:
            return None
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
            log.warning("state_file_unreadable", path=str(path), error=repr(err))
            return None

    def save(self, path: Path) -> None:
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps({"kind": self.kind, "params": self.params}, indent=1))
        os.replace(tmp, path)


def open_drivers(config: DaemonConfig) -> tuple[Encoder, Valve]:
    """The encoder and valve named by the configuration, opened (not yet started)."""
    encoder = encoder_class(config.encoder.driver).from_config(
        config.encoder.options, period_s=config.loop.period_s)
    try:
        valve = valve_class(config.valve.driver).from_config(config.valve.options)
    except BaseException:
        encoder.close()
        raise
    return encoder, valve


PREFETCH_MIN_PERIODS = 4.0
"""Request on cue only when the loop period is at least this many encoder link times."""
PREFETCH_MARGIN_S = 0.02
"""Lead beyond one link time: covers a USB serial adapter's 16 ms latency timer."""


def encoder_lead_s(config: DaemonConfig, encoder: Encoder) -> float:
    """How long before each deadline to request the encoder (0: keep pipelining).

    A pipelined request is answered in one link time but read one period later: at
    100 ms the controller would act on a 100 ms old position. Requested a short lead
    before the deadline instead, the value is ``lead`` old. Automatic when the period
    is at least :data:`PREFETCH_MIN_PERIODS` link times: ``min(period / 2, link time +
    PREFETCH_MARGIN_S)``; ``loop.encoder_lead_s`` sets it (0 = off).
    """
    if type(encoder).prefetch is Encoder.prefetch:
        return 0.0
    period_s = config.loop.period_s
    if config.loop.encoder_lead_s is not None:
        return config.loop.encoder_lead_s
    link_s = encoder.min_period_s()
    if period_s < PREFETCH_MIN_PERIODS * link_s:
        return 0.0
    return min(0.5 * period_s, link_s + PREFETCH_MARGIN_S)


def build_controller(config: DaemonConfig) -> Controller:
    return make_controller(config.controller.kind, config.loop.period_s,
                           config.controller.preset, config.controller.overrides)


def build_estimator(config: DaemonConfig) -> VelocityEstimator:
    return VelocityEstimator(config.loop.period_s, config.estimator.resolution_m,
                             **dict(config.estimator.options))


class Daemon:
    """The whole controller process minus its service shell (socket, systemd, logs)."""

    def __init__(self, config: DaemonConfig, clock: Clock, encoder: Encoder, valve: Valve,
                 recorder: CycleRecorder | None = None) -> None:
        self.config = config
        self.clock = clock
        self.encoder = encoder
        self.valve = valve
        self.controller = build_controller(config)
        self.estimator = build_estimator(config)
        self.axis = Axis(self.controller, self.estimator, config.axis)
        self.cycle = ControlCycle(encoder, valve, self.axis, recorder)
        self.encoder_lead_s = encoder_lead_s(config, encoder)
        self.loop = FixedPeriodLoop(
            clock, config.loop.period_s, self.cycle,
            overrun_fault_streak=config.loop.overrun_fault_streak,
            prefetch=encoder.prefetch if self.encoder_lead_s else None,
            prefetch_lead_s=self.encoder_lead_s or 0.0)
        self.realtime_results: list[realtime.StepResult] = []
        self._stopped = False
        self._state_file = config.controller.state_file
        self._restore_estimates()

    def _restore_estimates(self) -> None:
        if self._state_file is None:
            return
        saved = SavedEstimates.load(self._state_file)
        if saved is None:
            return
        if saved.kind != self.config.controller.kind:
            log.warning("state_file_ignored", path=str(self._state_file),
                        reason=f"saved for {saved.kind}, running {self.config.controller.kind}")
            return
        try:
            self.controller.set_params(saved.params)
        except AsmcdError as err:
            log.warning("state_file_ignored", path=str(self._state_file), reason=str(err))
            return
        log.info("estimates_restored", path=str(self._state_file), params=saved.params)

    def save_estimates(self) -> None:
        if self._state_file is None:
            return
        try:
            SavedEstimates(self.config.controller.kind, self.controller.params()).save(
                self._state_file)
        except OSError as err:
            log.error("state_file_write_failed", path=str(self._state_file), error=str(err))

    def start(self) -> None:
        """Bring the valve up (blocking) and apply the real-time settings."""
        self.valve.start(self.clock.now_s())
        self.realtime_results = realtime.apply(self.config.loop.realtime)
        if self.config.loop.realtime.freeze_gc:
            self.cycle.gc_hold = realtime.GcHold()
        for result in self.realtime_results:
            (log.info if result.ok else log.warning)(
                "realtime_step", step=result.step, ok=result.ok, detail=result.detail)

    def run(self, start_s: float | None = None) -> None:
        """Run the loop until :meth:`request_stop` (or a signal)."""
        self.loop.run(start_s)

    def request_stop(self) -> None:
        """Ask for a controlled stop at the end of the current cycle (signal-safe)."""
        self.cycle.stop_requested = True
        self.loop.stop()

    def install_signal_handlers(self) -> None:
        """SIGTERM/SIGINT end the loop; the caller's ``shutdown`` does the rest."""

        def handler(signum: int, frame: FrameType | None) -> None:
            self.request_stop()

        signal.signal(signal.SIGTERM, handler)
        signal.signal(signal.SIGINT, handler)

    @property
    def closed(self) -> bool:
        return self._stopped

    def shutdown(self) -> None:
        """Controlled stop: valve safe, DISABLED, NMT stop; estimates saved; drivers closed."""
        if self._stopped:
            return
        self._stopped = True
        now_s = self.clock.now_s()
        try:
            self.valve.safe(now_s)
            self.valve.stop(now_s)
        except DriverError as err:
            log.error("valve_stop_failed", error=str(err))
        if self.axis.state is not AxisState.STARTING:
            self.save_estimates()
        if self.cycle.gc_hold is not None:
            self.cycle.gc_hold.release()
        self.valve.close()
        self.encoder.close()

    def status(self) -> dict[str, Any]:
        """Everything ``asmcd status`` shows (called off the loop thread)."""
        summary = self.loop.summary().as_dict()
        sample = self.cycle.sample
        valve = self.cycle.valve_status
        return {
            **self.axis.status(),
            "timing": summary,
            "encoder": {"ok": sample.ok if sample else False,
                        "status": sample.status if sample else "no sample",
                        **self.encoder.stats()},
            "valve": {"state": valve.state.value if valve else "unknown",
                      "fault": valve.fault if valve else None,
                      "spool_actual": valve.spool_actual if valve else math.nan,
                      **self.valve.stats()},
            "driver_errors": self.cycle.driver_errors,
            "encoder_lead_s": self.encoder_lead_s,
            "realtime": [r.detail for r in self.realtime_results],
        }


def run_until_stopped(daemon: Daemon, ready: Callable[[], None] | None = None) -> None:
    """The bare daemon's main (no shell): signal handlers, start, loop, controlled stop.

    ``asmcd run`` goes through :meth:`asmcd.service.Service.run`, which adds the shell
    around the same sequence and the same signal handlers.
    """
    daemon.install_signal_handlers()
    daemon.start()
    if ready is not None:
        ready()
    try:
        daemon.run()
    finally:
        daemon.shutdown()
