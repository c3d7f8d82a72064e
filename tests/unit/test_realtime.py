"""Real-time steps report their outcome instead of failing silently."""

from __future__ import annotations

import gc
import os

from asmcd import realtime


def test_no_steps_requested_reports_nothing() -> None:
    assert realtime.apply(realtime.RealtimeSettings()) == []


def test_each_requested_step_reports_a_result() -> None:
    cpus = os.sched_getaffinity(0)
    policy = os.sched_getscheduler(0)
    try:
        results = realtime.apply(realtime.RealtimeSettings(fifo_priority=10, cpus=(min(cpus),)))
    finally:
        os.sched_setscheduler(0, policy, os.sched_param(0))
        os.sched_setaffinity(0, cpus)
    assert [r.step for r in results] == ["sched_fifo", "affinity"]
    assert results[1].ok
    assert all(r.detail for r in results)


def test_impossible_affinity_is_reported_not_raised() -> None:
    (result,) = realtime.apply(realtime.RealtimeSettings(cpus=(4096,)))
    assert not result.ok
    assert "4096" in result.detail


def test_gc_hold_switches_collection_off_only_while_enabled() -> None:
    hold = realtime.GcHold()
    try:
        hold.update(False)
        assert gc.isenabled() and hold.transitions == 0
        hold.update(True)
        assert not gc.isenabled()
        assert gc.get_freeze_count() > 0
        hold.update(True)
        assert hold.transitions == 1
        hold.update(False)
        assert gc.isenabled() and gc.get_freeze_count() == 0
    finally:
        hold.release()
    assert gc.isenabled()


def test_gc_step_is_reported() -> None:
    (result,) = realtime.apply(realtime.RealtimeSettings(freeze_gc=True))
    assert result.ok and "enabled" in result.detail
    assert gc.isenabled()
