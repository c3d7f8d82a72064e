"""The axis: its state machine, its supervisor, and the command interface to both.

The axis decides, once per cycle, what the valve gets: a command ``u`` from the
controller, or the safe state. It owns no I/O: the control cycle hands it the
encoder sample and the valve status and sends what :meth:`Axis.cycle` leaves in
:attr:`Axis.output_u` / :attr:`Axis.output_safe`.

States::

    STARTING --(first valid sample, valve reachable)--> DISABLED
    DISABLED --enable--> HOLDING --move/program--> MOVING --(end)--> HOLDING
    HOLDING/MOVING --disable--> DISABLED;  MOVING --stop--> (decelerate) HOLDING
    any --fault--> FAULT --reset (cause gone)--> DISABLED

Enabling re-syncs the reference to the measured position and clears the
controller's transient state, so the first command holds where the rod is: no
jump. The adaptive estimates are kept (they are what the axis has learnt).

Supervision (every cycle, in the cycle the condition is seen; the output of that
same cycle is already the safe state): non-finite values anywhere in the
computation, invalid or stale encoder samples beyond a short streak, valve fault
states or a valve that leaves ACTIVE while enabled, faults the valve driver reports
(heartbeat loss, EMCY, bus errors), the actual position beyond the soft limits,
the following error beyond ``max(min_following_error_m, following_error_m *
|v_d| / max_speed_m_per_s)`` (LinuxCNC's MIN_FERROR / FERROR), and loop overrun
streaks. A fault is latched with its reason until a reset finds the cause gone.

Commands come from other threads (the command socket) through :meth:`Axis.request`;
they are checked at once against what does not change (limits, speeds) and applied
at the start of the next cycle, which resolves their :class:`Ticket`.
"""

from __future__ import annotations

import enum
import math
import queue
import threading
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from asmcd.errors import AsmcdError, ConfigError, ControlError
from asmcd.trajectory import PROFILES, Move, Program
from drivers.base import EncoderSample, ValveState, ValveStatus

if TYPE_CHECKING:
    from asmcd.control import Controller
    from asmcd.estimate import VelocityEstimator


class AxisState(enum.Enum):
    STARTING = "starting"
    DISABLED = "disabled"
    HOLDING = "holding"
    MOVING = "moving"
    FAULT = "fault"

    @property
    def enabled(self) -> bool:
        return self in (AxisState.HOLDING, AxisState.MOVING)


class CommandRejected(AsmcdError):
    """A command was refused; nothing changed. The message says why."""


@dataclass(frozen=True, slots=True)
class AxisLimits:
    """Soft limits and supervision thresholds, SI units."""

    min_position_m: float
    max_position_m: float
    max_speed_m_per_s: float
    following_error_m: float
    min_following_error_m: float
    encoder_stale_s: float
    encoder_max_bad_cycles: int = 3
    stop_deceleration_m_per_s2: float = 0.05
    valve_activation_s: float = 0.2
    overrun_faults: bool = True

    def __post_init__(self) -> None:
        for name in ("min_position_m", "max_position_m", "max_speed_m_per_s", "following_error_m",
                     "min_following_error_m", "encoder_stale_s", "stop_deceleration_m_per_s2"):
            if not math.isfinite(getattr(self, name)):
                raise ConfigError(f"axis.{name}", "must be finite")
        if self.max_position_m <= self.min_position_m:
            raise ConfigError("axis.max_position_m", "must be above axis.min_position_m")
        for name in ("max_speed_m_per_s", "following_error_m", "min_following_error_m",
                     "encoder_stale_s", "stop_deceleration_m_per_s2", "valve_activation_s"):
            if getattr(self, name) <= 0.0:
                raise ConfigError(f"axis.{name}", "must be > 0")
        if self.encoder_max_bad_cycles < 1:
            raise ConfigError("axis.encoder_max_bad_cycles", "must be >= 1")


@dataclass(frozen=True, slots=True)
class Fault:
    """A latched fault: what, why, when and where."""

    code: str
    reason: str
    at_s: float
    position_m: float
    state_before: AxisState

    def as_dict(self) -> dict[str, Any]:
        return {"code": self.code, "reason": self.reason, "at_s": self.at_s,
                "position_m": self.position_m, "state_before": self.state_before.value}


# --- commands -------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class Enable:
    pass


@dataclass(frozen=True, slots=True)
class Disable:
    pass


@dataclass(frozen=True, slots=True)
class RunProgram:
    """Moves executed in order from the current reference; a single move is a program too."""

    moves: tuple[Move, ...]


@dataclass(frozen=True, slots=True)
class Stop:
    """Decelerate along a ramp to rest, then hold."""


@dataclass(frozen=True, slots=True)
class QuickStop:
    """Hold at the measured position now."""


@dataclass(frozen=True, slots=True)
class Reset:
    """Clear a latched fault, if its cause is gone."""


@dataclass(frozen=True, slots=True)
class ResetAdaptation:
    """Return the adaptive estimates to the preset's initial values (axis not moving)."""


Command = Enable | Disable | RunProgram | Stop | QuickStop | Reset | ResetAdaptation


@dataclass(slots=True)
class Ticket:
    """The outcome of one command, resolved by the loop thread."""

    command: Command
    _done: threading.Event = field(default_factory=threading.Event)
    error: str | None = None

    def resolve(self, error: str | None = None) -> None:
        self.error = error
        self._done.set()

    @property
    def done(self) -> bool:
        return self._done.is_set()

    def wait(self, timeout_s: float) -> bool:
        return self._done.wait(timeout_s)


class _Ramp:
    """Constant deceleration from (x0, v0) to rest: the profile of a controlled stop."""

    __slots__ = ("_a", "_t_end", "_v0", "_x0", "_x_end")

    def __init__(self, x0_m: float, v0_m_per_s: float, deceleration_m_per_s2: float) -> None:
        self._x0 = x0_m
        self._v0 = v0_m_per_s
        self._t_end = abs(v0_m_per_s) / deceleration_m_per_s2
        self._a = -math.copysign(deceleration_m_per_s2, v0_m_per_s)
        self._x_end = x0_m + 0.5 * v0_m_per_s * self._t_end

    @property
    def duration_s(self) -> float:
        return self._t_end

    @property
    def final_position_m(self) -> float:
        return self._x_end

    def sample(self, t_s: float) -> tuple[float, float, float]:
        if t_s >= self._t_end:
            return (self._x_end, 0.0, 0.0)
        return (self._x0 + self._v0 * t_s + 0.5 * self._a * t_s * t_s,
                self._v0 + self._a * t_s, self._a)


class Axis:
    """One hydraulic axis; see the module docstring for states and supervision."""

    def __init__(self, controller: Controller, estimator: VelocityEstimator,
                 limits: AxisLimits) -> None:
        self.controller = controller
        self.estimator = estimator
        self.limits = limits
        self.state = AxisState.STARTING
        self.fault: Fault | None = None
        self._requests: queue.SimpleQueue[Ticket] = queue.SimpleQueue()
        self._pending_reset: Ticket | None = None
        self._pending_reset_cycles = 0
        self.valve_reset_requested = False
        # per-cycle outputs and observations (overwritten, never reallocated)
        self.output_u = 0.0
        self.output_safe = True
        self.now_s = float("nan")
        self.position_m = float("nan")
        self.velocity_m_per_s = float("nan")
        self.x_d_m = float("nan")
        self.v_d_m_per_s = 0.0
        self.a_d_m_per_s2 = 0.0
        self.following_error_m = 0.0
        self.peak_following_error_m = 0.0
        self.move_index = -1
        self.moves_completed = 0
        self.transitions = 0
        self._bad_samples = 0
        self._last_seq = -1
        self._last_sample_ok = False
        self._last_valve: ValveStatus | None = None
        self._profile: Program | _Ramp | None = None
        self._profile_start_s = 0.0
        self._hold_m = float("nan")
        self._speed_ratio = 1.0 / limits.max_speed_m_per_s
        self._enabled_at_s = 0.0
        self._program: Program | None = None
        self._move_cycles = -1
        self._move_sum_sq_m2 = 0.0
        self._move_max_m = 0.0
        self._move_last_m = 0.0
        self._estimate_m = float("nan")
        self._estimate_stamp_s = 0.0
        self.events: deque[dict[str, Any]] = deque(maxlen=10_000)
        """Transitions, move ends and faults not yet drained (rare; bounded)."""

    # --- commands (any thread) -----------------------------------------------------------

    def request(self, command: Command) -> Ticket:
        """Check ``command`` against the static limits and queue it for the next cycle.

        Raises CommandRejected at once for what can be judged now; state-dependent
        refusals come back through the ticket.
        """
        if isinstance(command, RunProgram):
            self._check_moves(command.moves)
        ticket = Ticket(command)
        self._requests.put(ticket)
        return ticket

    def _check_moves(self, moves: Sequence[Move]) -> None:
        if not moves:
            raise CommandRejected("a program needs at least one move")
        lim = self.limits
        for i, move in enumerate(moves):
            if not lim.min_position_m <= move.to_m <= lim.max_position_m:
                raise CommandRejected(
                    f"move {i}: target {move.to_m:.6f} m is outside the soft limits "
                    f"[{lim.min_position_m:.6f}, {lim.max_position_m:.6f}] m")
            if move.profile not in PROFILES:
                raise CommandRejected(f"move {i}: unknown profile {move.profile!r}")
            if (move.average_speed_m_per_s is not None
                    and move.average_speed_m_per_s > lim.max_speed_m_per_s):
                raise CommandRejected(
                    f"move {i}: average speed {move.average_speed_m_per_s:g} m/s exceeds "
                    f"axis.max_speed_m_per_s = {lim.max_speed_m_per_s:g}")

    # --- the cycle (loop thread) ----------------------------------------------------------

    def cycle(self, now_s: float, sample: EncoderSample, valve: ValveStatus,
              overrun_fault: bool = False) -> None:
        """Advance one period: apply commands, supervise, compute the output."""
        self.now_s = now_s
        self._last_valve = valve
        self.valve_reset_requested = False
        self._take_sample(now_s, sample)
        if not self._requests.empty():
            self._apply_requests(now_s)
        if self._pending_reset is not None:
            self._progress_reset()
        state = self.state
        if state is AxisState.STARTING:
            if self._last_sample_ok and not valve.state.is_fault and valve.fault is None \
                    and valve.state is not ValveState.UNKNOWN:
                self._enter(AxisState.DISABLED, now_s)
        elif state is not AxisState.FAULT:
            self._supervise(now_s, valve, overrun_fault)
        if self.state.enabled:
            self._control(now_s)
        else:
            self.output_safe = True
            self.output_u = 0.0

    def _take_sample(self, now_s: float, sample: EncoderSample) -> None:
        fresh = sample.ok and now_s - sample.stamp_s <= self.limits.encoder_stale_s
        if fresh and sample.seq != self._last_seq:
            self._last_seq = sample.seq
            try:
                x_m, v_m_per_s = self.estimator.update(sample.position_m, sample.stamp_s)
            except ControlError:
                fresh = False
            else:
                if math.isfinite(x_m) and math.isfinite(v_m_per_s):
                    self._estimate_m, self.velocity_m_per_s = x_m, v_m_per_s
                    self._estimate_stamp_s = sample.stamp_s
                else:
                    fresh = False
        if fresh:
            # the sample was latched at stamp_s (a serial readout answers a period late):
            # extrapolate the estimate to the control instant
            self.position_m = (self._estimate_m
                               + self.velocity_m_per_s * (now_s - self._estimate_stamp_s))
        self._bad_samples = 0 if fresh else self._bad_samples + 1
        self._last_sample_ok = fresh
        self._last_sample_status = sample.status if not sample.ok else (
            "ok" if fresh else f"stale: {now_s - sample.stamp_s:.4f} s old")

    def _supervise(self, now_s: float, valve: ValveStatus, overrun_fault: bool) -> None:
        lim = self.limits
        if self._bad_samples >= lim.encoder_max_bad_cycles:
            self._trip("encoder", f"{self._bad_samples} cycles without a valid sample "
                                  f"(last: {self._last_sample_status})", now_s)
            return
        if valve.fault is not None:
            self._trip("valve", valve.fault, now_s)
            return
        if valve.state.is_fault:
            self._trip("valve", f"valve in {valve.state.value}", now_s)
            return
        if overrun_fault and lim.overrun_faults:
            self._trip("overrun", "loop overran its period too many cycles in a row", now_s)
            return
        if not self.state.enabled:
            return
        if (valve.state is not ValveState.ACTIVE
                and now_s - self._enabled_at_s > lim.valve_activation_s):
            self._trip("valve", f"valve not ACTIVE while the axis is enabled "
                                f"(now {valve.state.value})", now_s)
            return
        x = self.position_m
        if not lim.min_position_m <= x <= lim.max_position_m:
            self._trip("limit", f"position {x:.6f} m beyond the soft limits "
                                f"[{lim.min_position_m:.6f}, {lim.max_position_m:.6f}] m", now_s)

    def _control(self, now_s: float) -> None:
        profile = self._profile
        ended = False
        if profile is None:
            x_d, v_d, a_d = self._hold_m, 0.0, 0.0
        else:
            t_s = now_s - self._profile_start_s
            x_d, v_d, a_d = profile.sample(t_s)
            if isinstance(profile, Program):
                index = profile.segment_index(t_s)
                if index != self.move_index:
                    self._close_move(now_s, completed=True)
                    self.move_index = index
            ended = t_s >= profile.duration_s
        self.x_d_m, self.v_d_m_per_s, self.a_d_m_per_s2 = x_d, v_d, a_d
        error_m = self.position_m - x_d
        self.following_error_m = error_m
        abs_error_m = abs(error_m)
        if abs_error_m > self.peak_following_error_m:
            self.peak_following_error_m = abs_error_m
        if self._move_cycles >= 0:
            self._move_cycles += 1
            self._move_sum_sq_m2 += error_m * error_m
            if abs_error_m > self._move_max_m:
                self._move_max_m = abs_error_m
            self._move_last_m = error_m
        if ended:
            self._finish_profile(now_s, x_d)
        lim = self.limits
        allowed_m = lim.following_error_m * abs(v_d) * self._speed_ratio
        if allowed_m < lim.min_following_error_m:
            allowed_m = lim.min_following_error_m
        if abs_error_m > allowed_m:
            self._trip("following_error", f"following error {error_m * 1e6:.1f} um exceeds "
                                          f"{allowed_m * 1e6:.1f} um", now_s)
            return
        try:
            u = self.controller.update(x_d, v_d, a_d, self.position_m, self.velocity_m_per_s)
        except ControlError as err:
            self._trip("non_finite", str(err), now_s)
            return
        if not math.isfinite(u):
            self._trip("non_finite", f"controller output {u!r}", now_s)
            return
        self.output_u = u
        self.output_safe = False

    def _open_move(self) -> None:
        self._move_cycles = 0
        self._move_sum_sq_m2 = 0.0
        self._move_max_m = 0.0
        self._move_last_m = 0.0

    def _close_move(self, now_s: float, *, completed: bool) -> None:
        """Report the move (segment with its dwell) that just ended: measured errors."""
        program = self._program
        if self._move_cycles < 0 or program is None or self.move_index < 0:
            return
        n = self._move_cycles
        self._event(now_s, "move_done", index=self.move_index,
                    to_m=program.segment_targets_m[self.move_index], completed=completed,
                    cycles=n, max_abs_error_m=self._move_max_m,
                    rms_error_m=math.sqrt(self._move_sum_sq_m2 / n) if n else math.nan,
                    final_error_m=self._move_last_m)
        self._open_move()

    def _abandon_program(self, now_s: float) -> None:
        if self._program is not None:
            self._close_move(now_s, completed=False)
            self._program = None
            self._move_cycles = -1

    def _finish_profile(self, now_s: float, x_end_m: float) -> None:
        was_program = isinstance(self._profile, Program)
        self._profile = None
        self._hold_m = x_end_m
        if was_program:
            self._close_move(now_s, completed=True)
            self._program = None
            self._move_cycles = -1
            self.moves_completed += 1
            self._event(now_s, "program_done", final_error_m=self.position_m - x_end_m,
                        peak_following_error_m=self.peak_following_error_m)
        self._enter(AxisState.HOLDING, now_s)

    # --- commands applied (loop thread) -----------------------------------------------------

    def _apply_requests(self, now_s: float) -> None:
        while True:
            try:
                ticket = self._requests.get_nowait()
            except queue.Empty:
                return
            try:
                self._apply(ticket, now_s)
            except CommandRejected as err:
                ticket.resolve(str(err))

    def _apply(self, ticket: Ticket, now_s: float) -> None:
        command = ticket.command
        state = self.state
        if isinstance(command, Reset):
            if state is not AxisState.FAULT:
                ticket.resolve()
                return
            self._pending_reset = ticket
            self._pending_reset_cycles = 0
            return
        if state is AxisState.FAULT:
            raise CommandRejected(f"axis is in FAULT ({self.fault.reason if self.fault else '?'});"
                                  " reset first")
        if state is AxisState.STARTING:
            raise CommandRejected("axis is still starting (no valid encoder sample or valve "
                                  "status yet)")
        if isinstance(command, Enable):
            if state is AxisState.DISABLED:
                if not self._last_sample_ok:
                    raise CommandRejected("cannot enable without a valid encoder sample")
                self.controller.reset()
                self._hold_m = self.position_m
                self._profile = None
                self.peak_following_error_m = 0.0
                self._enabled_at_s = now_s
                self._enter(AxisState.HOLDING, now_s)
        elif isinstance(command, Disable):
            self._abandon_program(now_s)
            self._profile = None
            self._enter(AxisState.DISABLED, now_s)
        elif isinstance(command, RunProgram):
            if not state.enabled:
                raise CommandRejected("axis is disabled; enable it first")
            start_m = self._reference_now(now_s)
            if state is AxisState.MOVING:
                raise CommandRejected("a move is in progress; stop it first")
            self._profile = self._program = Program(start_m, command.moves)
            self._profile_start_s = now_s
            self.move_index = 0
            self._open_move()
            self.peak_following_error_m = 0.0
            self._event(now_s, "program_start", moves=len(command.moves),
                        targets_m=[m.to_m for m in command.moves],
                        duration_s=self._profile.duration_s)
            self._enter(AxisState.MOVING, now_s)
        elif isinstance(command, Stop):
            if state is AxisState.MOVING and self._profile is not None:
                x_d, v_d, _ = self._profile.sample(now_s - self._profile_start_s)
                self._abandon_program(now_s)
                if v_d == 0.0:
                    self._profile = None
                    self._hold_m = x_d
                    self._enter(AxisState.HOLDING, now_s)
                else:
                    self._profile = _Ramp(x_d, v_d, self.limits.stop_deceleration_m_per_s2)
                    self._profile_start_s = now_s
                    self._event(now_s, "stopping", stop_at_m=self._profile.final_position_m)
        elif isinstance(command, QuickStop):
            if state.enabled:
                self._abandon_program(now_s)
                self._profile = None
                self._hold_m = self.position_m
                self.controller.reset()
                self._enter(AxisState.HOLDING, now_s)
        elif isinstance(command, ResetAdaptation):
            if state is AxisState.MOVING:
                raise CommandRejected("cannot reset the adaptation while moving")
            self.controller.reset_params()
            self._event(now_s, "adaptation_reset")
        ticket.resolve()

    def _reference_now(self, now_s: float) -> float:
        if self._profile is None:
            return self._hold_m
        return self._profile.sample(now_s - self._profile_start_s)[0]

    def _progress_reset(self) -> None:
        """Finish a pending reset once every cause is gone (or refuse it after a while)."""
        ticket = self._pending_reset
        assert ticket is not None
        valve = self._last_valve
        causes: list[str] = []
        if not self._last_sample_ok:
            causes.append(f"encoder: {self._last_sample_status}")
        if valve is None or valve.fault is not None:
            causes.append(f"valve: {valve.fault if valve else 'no status'}")
            # a fault the driver latched (heartbeat, EMCY, bus) is acknowledged there too
            self.valve_reset_requested = valve is not None
        if valve is not None and valve.state.is_fault:
            causes.append(f"valve in {valve.state.value}")
            self.valve_reset_requested = True
        elif valve is not None and valve.state is ValveState.UNKNOWN:
            causes.append("valve state unknown")
        lim = self.limits
        if self._last_sample_ok and not lim.min_position_m <= self.position_m <= lim.max_position_m:
            causes.append(f"position {self.position_m:.6f} m beyond the soft limits")
        if not causes:
            self._pending_reset = None
            self.fault = None
            self._bad_samples = 0
            self._enter(AxisState.DISABLED, self.now_s)
            ticket.resolve()
            return
        self._pending_reset_cycles += 1
        # a valve fault reset takes a few frames; anything else must be gone already
        if self._pending_reset_cycles > 20 or not self.valve_reset_requested:
            self._pending_reset = None
            ticket.resolve("cause still present: " + "; ".join(causes))

    # --- bookkeeping ----------------------------------------------------------------------

    def _trip(self, code: str, reason: str, now_s: float) -> None:
        self.fault = Fault(code, reason, now_s, self.position_m, self.state)
        self._abandon_program(now_s)
        self._profile = None
        self._event(now_s, "fault", code=code, reason=reason, position_m=self.position_m,
                    peak_following_error_m=self.peak_following_error_m)
        self._enter(AxisState.FAULT, now_s)
        self.output_safe = True
        self.output_u = 0.0

    def _enter(self, state: AxisState, now_s: float) -> None:
        if state is self.state:
            return
        self._event(now_s, "state", old=self.state.value, new=state.value)
        self.state = state
        self.transitions += 1

    def _event(self, now_s: float, kind: str, **fields: Any) -> None:
        # rare (state changes, faults, program ends): not a per-cycle cost
        self.events.append({"event": kind, "t_s": now_s, **fields})

    def drain_events(self) -> list[dict[str, Any]]:
        """Take the events recorded so far (safe from another thread)."""
        events: list[dict[str, Any]] = []
        while self.events:
            events.append(self.events.popleft())
        return events

    def status(self) -> dict[str, Any]:
        """A snapshot for the status command (not for the hot path)."""
        return {
            "state": self.state.value,
            "fault": self.fault.as_dict() if self.fault else None,
            "position_m": self.position_m,
            "velocity_m_per_s": self.velocity_m_per_s,
            "x_d_m": self.x_d_m,
            "following_error_m": self.following_error_m,
            "peak_following_error_m": self.peak_following_error_m,
            "move_index": self.move_index,
            "output_u": self.output_u,
            "output_safe": self.output_safe,
            "params": self.controller.params(),
        }
