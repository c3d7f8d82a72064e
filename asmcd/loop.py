"""The fixed-period scheduler: absolute deadlines, an explicit overrun policy, timing.

One loop runs the control cycle on any :class:`~asmcd.clock.Clock`. Deadlines are
absolute (``start + k * period``), so the period never drifts by the work time.
When a cycle ends after the next deadline the loop *skips* the missed ticks and
resumes on the grid — never a catch-up burst of back-to-back cycles, which would
hand the valve a string of commands computed from stale samples. Each overrun is
counted; ``overrun_fault_streak`` consecutive overrunning cycles are reported to the
body (the daemon faults the axis on it).

Timing statistics (wake-up lateness, execution time of the cycle body, measured
period) are written into preallocated ring buffers on the hot path and summarised
(p50/p99/max) only when asked.

``prefetch`` (optional) is called ``prefetch_lead_s`` before every deadline: the
daemon uses it to ask a slow polled encoder for its value just in time, so a 100 ms
loop acts on a sample some milliseconds old rather than a whole period old.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from asmcd.clock import Clock
from asmcd.errors import ConfigError


class CycleBody(Protocol):
    """What the loop runs once per period."""

    def __call__(self, tick: Tick) -> bool:
        """Run one cycle; return False to end the loop after this cycle."""
        ...


@dataclass(slots=True)
class Tick:
    """The loop's view of the current cycle, reused (not reallocated) every cycle.

    ``index`` counts scheduled ticks from 0, including skipped ones, so
    ``deadline_s == start_s + index * period_s`` always holds.
    """

    index: int = 0
    deadline_s: float = 0.0
    wake_s: float = 0.0
    lateness_s: float = 0.0
    missed_before: int = 0
    overrun_streak: int = 0
    overrun_fault: bool = False
    last_exec_s: float = 0.0
    """Execution time of the previous cycle's body (this one's is not known yet)."""


@dataclass(frozen=True, slots=True)
class TimingSummary:
    """Percentiles over the last ``window`` cycles, in seconds."""

    cycles: int
    overruns: int
    skipped_ticks: int
    max_overrun_streak: int
    lateness_p50_s: float
    lateness_p99_s: float
    lateness_max_s: float
    exec_p50_s: float
    exec_p99_s: float
    exec_max_s: float
    period_p50_s: float
    period_max_s: float

    def as_dict(self) -> dict[str, float | int]:
        return {name: getattr(self, name) for name in self.__slots__}


class FixedPeriodLoop:
    """Run ``body`` every ``period_s`` on ``clock`` until it returns False or ``stop()``.

    ``stopwatch`` measures the body's execution time; it defaults to the process's
    performance counter, so a lock-step run on a virtual clock still reports what a
    cycle costs in CPU time.
    """

    def __init__(
        self,
        clock: Clock,
        period_s: float,
        body: CycleBody,
        *,
        overrun_fault_streak: int = 10,
        stats_window: int = 10_000,
        stopwatch: Callable[[], float] = time.perf_counter,
        prefetch: Callable[[float], object] | None = None,
        prefetch_lead_s: float = 0.0,
    ) -> None:
        if not (period_s > 0.0 and np.isfinite(period_s)):
            raise ConfigError("loop.period_s", f"must be > 0 s: {period_s!r}")
        if overrun_fault_streak < 1:
            raise ConfigError("loop.overrun_fault_streak", "must be >= 1")
        if stats_window < 2:
            raise ConfigError("loop.stats_window", "must be >= 2")
        if prefetch is not None and not 0.0 < prefetch_lead_s < period_s:
            raise ConfigError("loop.encoder_lead_s",
                              f"must be inside the period (0, {period_s:g}) s: {prefetch_lead_s!r}")
        self.clock = clock
        self.period_s = float(period_s)
        self.body = body
        self.overrun_fault_streak = overrun_fault_streak
        self._stopwatch = stopwatch
        self._stop_requested = False
        self.tick = Tick()
        self.cycles = 0
        self.overruns = 0
        self.skipped_ticks = 0
        self.max_overrun_streak = 0
        self.prefetch = prefetch
        self.prefetch_lead_s = prefetch_lead_s
        self._window = stats_window
        self._lateness_s = np.zeros(stats_window)
        self._exec_s = np.zeros(stats_window)
        self._period_s = np.zeros(stats_window)
        self._start_s = 0.0

    def stop(self) -> None:
        """Ask the loop to end after the current cycle (thread- and signal-safe)."""
        self._stop_requested = True

    @property
    def start_s(self) -> float:
        return self._start_s

    def run(self, start_s: float | None = None) -> None:
        """Run until the body returns False or :meth:`stop` is called.

        The first deadline is ``start_s`` (default: now, rounded to nothing).
        """
        clock = self.clock
        period_s = self.period_s
        tick = self.tick
        stopwatch = self._stopwatch
        window = self._window
        lateness_buf, exec_buf, period_buf = self._lateness_s, self._exec_s, self._period_s
        self._start_s = clock.now_s() if start_s is None else start_s
        index = 0
        previous_wake_s = float("nan")
        streak = 0
        missed = 0
        prefetch = self.prefetch
        lead_s = self.prefetch_lead_s
        while not self._stop_requested:
            deadline_s = self._start_s + index * period_s
            if prefetch is not None:
                clock.sleep_until(deadline_s - lead_s)
                prefetch(clock.now_s())
            clock.sleep_until(deadline_s)
            wake_s = clock.now_s()
            tick.index = index
            tick.deadline_s = deadline_s
            tick.wake_s = wake_s
            tick.lateness_s = wake_s - deadline_s
            tick.missed_before = missed
            tick.overrun_streak = streak
            tick.overrun_fault = streak >= self.overrun_fault_streak
            slot = self.cycles % window
            lateness_buf[slot] = tick.lateness_s
            period_buf[slot] = wake_s - previous_wake_s
            previous_wake_s = wake_s
            began = stopwatch()
            keep_going = self.body(tick)
            tick.last_exec_s = exec_buf[slot] = stopwatch() - began
            self.cycles += 1
            if not keep_going:
                break
            # Overrun policy: the next tick is the first grid point still ahead of now.
            end_s = clock.now_s()
            next_index = index + 1
            if end_s > self._start_s + next_index * period_s:
                late_ticks = int((end_s - self._start_s) / period_s) - index
                missed = max(late_ticks, 1)
                next_index = index + missed + 1
                self.overruns += 1
                self.skipped_ticks += missed
                streak += 1
                self.max_overrun_streak = max(self.max_overrun_streak, streak)
            else:
                missed = 0
                streak = 0
            index = next_index

    def summary(self) -> TimingSummary:
        """p50/p99/max of lateness, execution time and period over the stats window."""
        n = min(self.cycles, self._window)
        if n == 0:
            nan = float("nan")
            return TimingSummary(0, 0, 0, 0, nan, nan, nan, nan, nan, nan, nan, nan)
        late = self._lateness_s[:n]
        exe = self._exec_s[:n]
        per = self._period_s[:n]
        per = per[np.isfinite(per)]
        p_late = np.percentile(late, [50, 99])
        p_exec = np.percentile(exe, [50, 99])
        return TimingSummary(
            cycles=self.cycles,
            overruns=self.overruns,
            skipped_ticks=self.skipped_ticks,
            max_overrun_streak=self.max_overrun_streak,
            lateness_p50_s=float(p_late[0]),
            lateness_p99_s=float(p_late[1]),
            lateness_max_s=float(late.max()),
            exec_p50_s=float(p_exec[0]),
            exec_p99_s=float(p_exec[1]),
            exec_max_s=float(exe.max()),
            period_p50_s=float(np.percentile(per, 50)) if per.size else float("nan"),
            period_max_s=float(per.max()) if per.size else float("nan"),
        )
