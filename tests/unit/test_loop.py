"""The fixed-period loop on a virtual clock: deadlines, overrun policy, statistics."""

from __future__ import annotations

import itertools

import pytest

from asmcd.clock import VirtualClock
from asmcd.errors import ConfigError
from asmcd.loop import FixedPeriodLoop, Tick


class RecordingBody:
    """Records every tick; optionally burns virtual time to simulate slow cycles."""

    def __init__(self, clock: VirtualClock, cycles: int, work_s: dict[int, float] | None = None):
        self.clock = clock
        self.cycles = cycles
        self.work_s = work_s or {}
        self.ticks: list[tuple[int, float, float, int, int, bool]] = []

    def __call__(self, tick: Tick) -> bool:
        self.ticks.append((tick.index, tick.deadline_s, tick.wake_s, tick.missed_before,
                           tick.overrun_streak, tick.overrun_fault))
        work = self.work_s.get(len(self.ticks) - 1)
        if work:
            self.clock.advance(work)
        return len(self.ticks) < self.cycles


def test_deadlines_are_absolute_on_the_grid() -> None:
    clock = VirtualClock(start_s=5.0)
    body = RecordingBody(clock, cycles=5, work_s={i: 0.004 for i in range(5)})
    loop = FixedPeriodLoop(clock, 0.01, body)
    loop.run()
    assert [t[1] for t in body.ticks] == pytest.approx([5.0, 5.01, 5.02, 5.03, 5.04])
    assert loop.overruns == 0


def test_overrun_skips_missed_ticks_without_catch_up_burst() -> None:
    clock = VirtualClock()
    # cycle 2 takes 2.5 periods: ticks 3 and 4 are missed, the next runs at tick 5
    body = RecordingBody(clock, cycles=5, work_s={2: 0.025})
    loop = FixedPeriodLoop(clock, 0.01, body)
    loop.run()
    indices = [t[0] for t in body.ticks]
    assert indices == [0, 1, 2, 5, 6]
    assert body.ticks[3][3] == 2  # missed_before
    assert body.ticks[3][1] == pytest.approx(0.05)
    assert loop.overruns == 1 and loop.skipped_ticks == 2
    # no two cycles closer than one period: no burst
    wakes = [t[2] for t in body.ticks]
    assert min(b - a for a, b in itertools.pairwise(wakes)) >= 0.01 - 1e-12


def test_cycle_ending_exactly_on_next_deadline_is_not_an_overrun() -> None:
    clock = VirtualClock()
    body = RecordingBody(clock, cycles=3, work_s={0: 0.01})
    loop = FixedPeriodLoop(clock, 0.01, body)
    loop.run()
    assert [t[0] for t in body.ticks] == [0, 1, 2]
    assert loop.overruns == 0


def test_overrun_streak_reaches_the_body_as_a_fault_flag() -> None:
    clock = VirtualClock()
    body = RecordingBody(clock, cycles=6, work_s={i: 0.015 for i in range(6)})
    loop = FixedPeriodLoop(clock, 0.01, body, overrun_fault_streak=3)
    loop.run()
    streaks = [t[4] for t in body.ticks]
    faults = [t[5] for t in body.ticks]
    assert streaks == [0, 1, 2, 3, 4, 5]
    assert faults == [False, False, False, True, True, True]
    assert loop.max_overrun_streak == 5  # the final cycle ends the loop before accounting


def test_streak_resets_after_an_on_time_cycle() -> None:
    clock = VirtualClock()
    body = RecordingBody(clock, cycles=4, work_s={0: 0.015, 2: 0.015})
    loop = FixedPeriodLoop(clock, 0.01, body)
    loop.run()
    assert [t[4] for t in body.ticks] == [0, 1, 0, 1]


def test_stop_ends_the_loop_after_the_current_cycle() -> None:
    clock = VirtualClock()
    seen: list[int] = []
    loop: FixedPeriodLoop

    def body(tick: Tick) -> bool:
        seen.append(tick.index)
        if tick.index == 3:
            loop.stop()
        return True

    loop = FixedPeriodLoop(clock, 0.001, body)
    loop.run()
    assert seen == [0, 1, 2, 3]


def test_summary_reports_lateness_and_execution_percentiles() -> None:
    clock = VirtualClock()
    times = iter(float(i) * 0.5e-3 for i in range(100))
    body = RecordingBody(clock, cycles=20)
    loop = FixedPeriodLoop(clock, 0.01, body, stopwatch=lambda: next(times))
    loop.run()
    summary = loop.summary()
    assert summary.cycles == 20
    assert summary.lateness_max_s == 0.0
    assert summary.exec_p50_s == pytest.approx(0.5e-3)
    assert summary.period_p50_s == pytest.approx(0.01)
    assert set(summary.as_dict()) >= {"lateness_p99_s", "exec_max_s", "overruns"}


def test_statistics_window_wraps_without_growing() -> None:
    clock = VirtualClock()
    body = RecordingBody(clock, cycles=50)
    loop = FixedPeriodLoop(clock, 0.01, body, stats_window=8)
    loop.run()
    assert loop.summary().cycles == 50
    assert loop._exec_s.shape == (8,)


@pytest.mark.parametrize(("kwargs", "key"), [
    ({"period_s": 0.0}, "loop.period_s"),
    ({"period_s": float("nan")}, "loop.period_s"),
    ({"period_s": 0.01, "overrun_fault_streak": 0}, "loop.overrun_fault_streak"),
])
def test_invalid_settings_name_the_key(kwargs: dict[str, float], key: str) -> None:
    period = kwargs.pop("period_s")
    with pytest.raises(ConfigError) as info:
        FixedPeriodLoop(VirtualClock(), period, lambda tick: False, **kwargs)  # type: ignore[arg-type]
    assert info.value.key == key


def test_prefetch_runs_its_lead_before_every_deadline() -> None:
    clock = VirtualClock()
    calls: list[float] = []
    body = RecordingBody(clock, cycles=4)
    loop = FixedPeriodLoop(clock, 0.1, body, prefetch=calls.append, prefetch_lead_s=0.025)
    loop.run(start_s=1.0)
    assert calls == pytest.approx([0.975, 1.075, 1.175, 1.275])
    assert [t[1] for t in body.ticks] == pytest.approx([1.0, 1.1, 1.2, 1.3])


def test_prefetch_lead_must_lie_inside_the_period() -> None:
    with pytest.raises(ConfigError) as info:
        FixedPeriodLoop(VirtualClock(), 0.01, lambda tick: False, prefetch=lambda t: None,
                        prefetch_lead_s=0.02)
    assert info.value.key == "loop.encoder_lead_s"
