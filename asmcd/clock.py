"""Clocks: the one place the loop learns what time it is.

The same loop code runs on a :class:`MonotonicClock` (the service, the HIL tests)
and on a :class:`VirtualClock` (``asmcd sim``, ``asmcd demo``, the lock-step
tests). Nothing else in the project reads a global clock inside control code:
time is always passed in as seconds on the loop's clock.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol


class Clock(Protocol):
    """Seconds on a monotonic time base, and a way to wait for an absolute deadline."""

    def now_s(self) -> float:
        """Current time in seconds (monotonic, arbitrary origin)."""
        ...

    def sleep_until(self, deadline_s: float) -> None:
        """Return at (or as soon as possible after) ``deadline_s``; never before it."""
        ...


class MonotonicClock:
    """CLOCK_MONOTONIC: immune to wall-clock steps (NTP, manual changes)."""

    def now_s(self) -> float:
        return time.monotonic_ns() * 1e-9

    def sleep_until(self, deadline_s: float) -> None:
        # time.sleep is clock_nanosleep-based on Linux (Python >= 3.11); re-check
        # after waking because a signal may end the sleep early.
        while True:
            remaining_s = deadline_s - self.now_s()
            if remaining_s <= 0.0:
                return
            time.sleep(remaining_s)


class VirtualClock:
    """Time that moves only when the loop waits: lock-step simulation.

    ``sleep_until`` jumps to the deadline and calls ``on_advance(from_s, to_s)``
    first, which is where a simulated rig integrates its plant over the interval.
    Runs as fast as the CPU allows and is bit-for-bit repeatable.
    """

    def __init__(
        self,
        start_s: float = 0.0,
        on_advance: Callable[[float, float], None] | None = None,
    ) -> None:
        self._now_s = start_s
        self.on_advance = on_advance

    def now_s(self) -> float:
        return self._now_s

    def advance(self, duration_s: float) -> None:
        """Let ``duration_s`` of virtual time pass (computation time inside a cycle)."""
        self.sleep_until(self._now_s + duration_s)

    def sleep_until(self, deadline_s: float) -> None:
        if deadline_s <= self._now_s:
            return
        if self.on_advance is not None:
            self.on_advance(self._now_s, deadline_s)
        self._now_s = deadline_s


def pace_with_wall_clock(clock: VirtualClock) -> None:
    """Make ``clock`` follow the monotonic clock: each advance also waits out its interval.

    The lock-step rig still advances exactly one period per tick (repeatable data
    path), but the loop now runs in real time: ``asmcd demo --realtime``, and tests
    that talk to the daemon from another thread while it moves.
    """
    inner = clock.on_advance
    origin_s = time.monotonic() - clock.now_s()

    def paced(from_s: float, to_s: float) -> None:
        if inner is not None:
            inner(from_s, to_s)
        delay_s = origin_s + to_s - time.monotonic()
        if delay_s > 0.0:
            time.sleep(delay_s)

    clock.on_advance = paced
