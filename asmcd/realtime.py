"""Real-time set-up of the loop thread: each step optional, each result reported.

A failed step (no CAP_SYS_NICE, a memlock limit too small) does not stop the
daemon — a rig may run without SCHED_FIFO while commissioning — but it is never
silent either: :func:`apply` returns one :class:`StepResult` per requested step and
the daemon logs them and shows them in its status.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
from dataclasses import dataclass

MCL_CURRENT = 1
MCL_FUTURE = 2


@dataclass(frozen=True, slots=True)
class StepResult:
    step: str
    ok: bool
    detail: str


@dataclass(frozen=True, slots=True)
class RealtimeSettings:
    """``fifo_priority`` 0 = leave the scheduler alone; ``cpus`` empty = any CPU."""

    fifo_priority: int = 0
    cpus: tuple[int, ...] = ()
    lock_memory: bool = False
    freeze_gc: bool = False


def _set_fifo(priority: int) -> StepResult:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as err:
        return StepResult("sched_fifo", False, f"SCHED_FIFO priority {priority} refused: {err}")
    return StepResult("sched_fifo", True, f"SCHED_FIFO priority {priority}")


def _set_affinity(cpus: tuple[int, ...]) -> StepResult:
    try:
        os.sched_setaffinity(0, set(cpus))
    except (OSError, ValueError) as err:
        return StepResult("affinity", False, f"CPU affinity {list(cpus)} refused: {err}")
    return StepResult("affinity", True, f"CPUs {sorted(os.sched_getaffinity(0))}")


def _lock_memory() -> StepResult:
    libc_name = ctypes.util.find_library("c")
    if libc_name is None:
        return StepResult("mlockall", False, "libc not found")
    libc = ctypes.CDLL(libc_name, use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        errno = ctypes.get_errno()
        return StepResult("mlockall", False,
                          f"mlockall failed: {os.strerror(errno)} (raise LimitMEMLOCK)")
    return StepResult("mlockall", True, "current and future pages locked")


class GcHold:
    """Keeps the garbage collector out of the loop while the axis is enabled.

    On enable the objects alive then are frozen out of the collector's reach and
    automatic collection stops, so no generation-2 pass can stall a cycle while the
    valve is commanded; on disable collection resumes (a long-running daemon must
    not accumulate cyclic garbage). :meth:`update` is called every cycle and does
    nothing unless the enabled state changed.
    """

    __slots__ = ("active", "transitions")

    def __init__(self) -> None:
        self.active = False
        self.transitions = 0

    def update(self, axis_enabled: bool) -> None:
        if axis_enabled is self.active:
            return
        self.active = axis_enabled
        self.transitions += 1
        if axis_enabled:
            gc.freeze()
            gc.disable()
        else:
            gc.unfreeze()
            gc.enable()

    def release(self) -> None:
        self.update(False)


def apply(settings: RealtimeSettings) -> list[StepResult]:
    """Apply the requested steps to the calling thread/process; report each."""
    results: list[StepResult] = []
    if settings.fifo_priority:
        results.append(_set_fifo(settings.fifo_priority))
    if settings.cpus:
        results.append(_set_affinity(settings.cpus))
    if settings.lock_memory:
        results.append(_lock_memory())
    if settings.freeze_gc:
        results.append(StepResult("gc", True, "collector frozen and off while the axis is "
                                              "enabled"))
    return results
