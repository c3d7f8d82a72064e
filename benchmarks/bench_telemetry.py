"""Telemetry figures: loop-thread cost per record, writer throughput, reader throughput.

Run from the repository root::

    PYTHONPATH=. /work/venv/bin/python benchmarks/bench_telemetry.py [--rows 3600000]
        [--lateness-s 3] [--dir /tmp/asmcd-bench-telemetry]

1. ``record``: :meth:`CycleRecorder.record` on a real ControlCycle / Axis / ASMC in
   MOVING (components packed) and in DISABLED (safe: NaN components), per call
   (timer overhead subtracted) and as a batch mean; and the whole ControlCycle with
   and without the recorder.
2. ``writer``: rows/s of :meth:`TelemetryWriter.step` for bulk batches, and the
   cost of one typical 200-row block (1 kHz, 0.2 s flush interval), with no fsync.
3. ``reader``: read ``--rows`` rows (default one hour at 1 kHz) from rotated
   256 MiB files of 200-row blocks (as the daemon writes them at 1 kHz), with
   and without CRC checks, then a per-column min/max/mean summary.
4. ``lateness``: a 1 kHz loop on the real monotonic clock recording every cycle,
   with the writer thread off and on: wake-up lateness p50/p99/max (what the
   writer's share of the GIL costs the loop). Skipped with ``--lateness-s 0``.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from asmcd.axis import Axis, AxisLimits, Enable, RunProgram
from asmcd.clock import MonotonicClock, VirtualClock
from asmcd.control import make_controller
from asmcd.daemon import ControlCycle
from asmcd.estimate import VelocityEstimator
from asmcd.loop import FixedPeriodLoop, Tick
from asmcd.telemetry import (
    CycleRecorder,
    TelemetryRing,
    TelemetrySchema,
    TelemetryWriter,
    read_telemetry_files,
    telemetry_files,
)
from asmcd.trajectory import Move
from drivers.base import Encoder, EncoderSample, Valve, ValveState, ValveStatus

PERIOD_S = 0.001
LIMITS = AxisLimits(min_position_m=0.0, max_position_m=0.5, max_speed_m_per_s=0.25,
                    following_error_m=0.05, min_following_error_m=0.02, encoder_stale_s=0.01)


class ToyEncoder(Encoder):
    def __init__(self) -> None:
        self.position_m = 0.1
        self.seq = 0

    def read(self, now_s: float) -> EncoderSample:
        self.seq += 1
        return EncoderSample(self.position_m, now_s - 0.0002, self.seq, True)

    def min_period_s(self) -> float:
        return 0.0

    def stats(self) -> dict[str, Any]:
        return {}

    def _close(self) -> None:
        pass


class ToyValve(Valve):
    def __init__(self) -> None:
        self.spool = 0.0

    def start(self, now_s: float) -> None:
        pass

    def command(self, u: float, now_s: float) -> None:
        self.spool = max(-1.0, min(1.0, u))

    def safe(self, now_s: float) -> None:
        self.spool = 0.0

    def poll(self, now_s: float) -> ValveStatus:
        return ValveStatus(ValveState.ACTIVE, self.spool, now_s)

    def stop(self, now_s: float) -> None:
        pass

    def stats(self) -> dict[str, Any]:
        return {}

    def _close(self) -> None:
        pass


def moving_cycle(ring_rows: int = 65_536,
                 warm_up_cycles: int = 500) -> tuple[ControlCycle, CycleRecorder, VirtualClock]:
    """A ControlCycle with a recorder, run on virtual time until the axis is MOVING.

    The move lasts 60 s of virtual time: every later cycle still controls.
    """
    controller = make_controller("asmc", PERIOD_S)
    ring = TelemetryRing(TelemetrySchema.for_controller(controller), ring_rows)
    recorder = CycleRecorder(ring, controller)
    encoder, valve = ToyEncoder(), ToyValve()
    axis = Axis(controller, VelocityEstimator(PERIOD_S, 5e-6), LIMITS)
    cycle = ControlCycle(encoder, valve, axis, recorder)

    def plant(from_s: float, to_s: float) -> None:
        encoder.position_m += 0.25 * valve.spool * (to_s - from_s)

    clock = VirtualClock(on_advance=plant)

    def script(tick: Tick) -> None:
        if tick.index == 5:
            axis.request(Enable())
        elif tick.index == 10:
            axis.request(RunProgram((Move(0.3, duration_s=60.0),)))

    run_cycles(cycle, clock, warm_up_cycles, script)
    assert axis.state.value == "moving", axis.state
    return cycle, recorder, clock


def run_cycles(cycle: ControlCycle, clock: VirtualClock | MonotonicClock, cycles: int,
               script: Any = None) -> FixedPeriodLoop:
    """Run ``cycles`` more cycles of ``cycle`` on ``clock``; the loop (with its timing)."""
    loop = FixedPeriodLoop(clock, PERIOD_S, cycle, overrun_fault_streak=10**9,
                           stats_window=max(cycles, 2))

    def on_cycle(tick: Tick) -> None:
        if script is not None:
            script(tick)
        if tick.index + 1 >= cycles:
            cycle.stop_requested = True

    cycle.on_cycle = on_cycle
    cycle.stop_requested = False
    loop.run()
    cycle.on_cycle = None
    return loop


class NoRecorder:
    def record(self, tick: Tick, cycle: ControlCycle) -> None:
        pass


def per_call_ns(fn: Any, calls: int) -> tuple[float, float, float, float]:
    """(mean of a batch, p50, p99, max) in ns; per-call figures minus the timer's own cost."""
    clock = time.perf_counter_ns
    overhead = min(-(clock() - clock()) for _ in range(10_000))
    samples = np.empty(calls)
    for i in range(calls):
        began = clock()
        fn()
        samples[i] = clock() - began - overhead
    began = clock()
    for _ in range(calls):
        fn()
    batch_mean = (clock() - began) / calls
    p50, p99 = np.percentile(samples, [50, 99])
    return batch_mean, float(p50), float(p99), float(samples.max())


def bench_record(calls: int) -> None:
    cycle, recorder, clock = moving_cycle()
    ring = recorder._ring
    tick = Tick(index=501, wake_s=clock.now_s(), lateness_s=2e-5, last_exec_s=3e-5)

    def record() -> None:
        recorder.record(tick, cycle)
        if ring.head - ring.next_row > ring.capacity // 2:
            ring.take()

    mean, p50, p99, worst = per_call_ns(record, calls)
    print(f"record, axis MOVING ({recorder.schema.width} columns, components packed): "
          f"mean {mean / 1e3:.2f} us, p50 {p50 / 1e3:.2f} us, p99 {p99 / 1e3:.2f} us, "
          f"max {worst / 1e3:.1f} us  (mean includes the consumer's ring.take() now and then)")
    cycle.axis.output_safe = True
    mean, p50, p99, worst = per_call_ns(record, calls)
    print(f"record, output safe (NaN components): mean {mean / 1e3:.2f} us, "
          f"p50 {p50 / 1e3:.2f} us, p99 {p99 / 1e3:.2f} us")
    cycle.axis.output_safe = False
    # the whole control cycle on virtual time (the loop's own stopwatch), without and with
    for label, with_recorder in (("without recorder", False), ("with recorder   ", True)):
        cycle, recorder, clock = moving_cycle()
        if not with_recorder:
            cycle.recorder = NoRecorder()

        def drain(tick: Tick, ring: TelemetryRing = recorder._ring) -> None:
            if ring.head - ring.next_row > ring.capacity // 2:
                ring.take()

        loop = run_cycles(cycle, clock, calls // 2, drain)
        s = loop.summary()
        assert cycle.axis.state.value == "moving"
        print(f"ControlCycle {label} (ASMC, MOVING): exec p50 {s.exec_p50_s * 1e6:.2f} us, "
              f"p99 {s.exec_p99_s * 1e6:.2f} us")


def bulk_rows(schema: TelemetrySchema, start: int, count: int) -> np.ndarray:
    rows = np.random.default_rng(start).normal(size=(count, schema.width))
    rows[:, 0] = (start + np.arange(count)) * PERIOD_S
    return rows


def publish(ring: TelemetryRing, rows: np.ndarray) -> None:
    """A bulk producer: rows into their slots, then published (the ring's contract)."""
    head = ring.head
    ring.array[(head + np.arange(len(rows))) % ring.slots] = rows
    ring.head = head + len(rows)


def bench_writer(directory: Path) -> None:
    schema = TelemetrySchema.for_controller(make_controller("asmc", PERIOD_S))
    ring = TelemetryRing(schema, 200_000)
    writer = TelemetryWriter(ring, directory / "writer", run_id="bench", fsync_interval_s=None)
    chunk = bulk_rows(schema, 0, 200_000)
    total_s = 0.0
    rows = 0
    for _ in range(10):
        publish(ring, chunk)
        began = time.perf_counter()
        rows += writer.step()
        total_s += time.perf_counter() - began
    print(f"writer, bulk 200 000-row batches: {rows / total_s / 1e6:.2f} M rows/s "
          f"({rows * schema.row_bytes / total_s / 1e6:.0f} MB/s), no fsync")
    small = chunk[:200]
    costs = []
    for _ in range(500):
        publish(ring, small)
        began = time.perf_counter()
        writer.step()
        costs.append(time.perf_counter() - began)
    print(f"writer, one 200-row block (1 kHz, 0.2 s flush): median "
          f"{statistics.median(costs) * 1e6:.0f} us, max {max(costs) * 1e6:.0f} us")
    began = time.perf_counter()
    writer.flush(sync=True)
    print(f"writer, fsync after the run: {(time.perf_counter() - began) * 1e3:.1f} ms")
    writer.close()


def bench_reader(directory: Path, total_rows: int, block_rows: int = 200) -> None:
    """Files as the daemon writes them: one ``block_rows`` block per flush, rotated."""
    schema = TelemetrySchema.for_controller(make_controller("asmc", PERIOD_S))
    ring = TelemetryRing(schema, 200_000)
    where = directory / "reader"
    writer = TelemetryWriter(ring, where, run_id="hour", fsync_interval_s=None, max_files=64)
    pattern = bulk_rows(schema, 0, 200_000)
    done = 0
    began = time.perf_counter()
    while done < total_rows:
        count = min(block_rows, total_rows - done)
        at = done % (len(pattern) - block_rows)
        rows = pattern[at:at + count].copy()
        rows[:, 0] = (done + np.arange(count)) * PERIOD_S
        publish(ring, rows)
        writer.step()
        done += count
    writer.close()
    print(f"writer, {total_rows} rows in {block_rows}-row blocks: "
          f"{time.perf_counter() - began:.1f} s including making the rows")
    files = telemetry_files(where)
    size = sum(f.stat().st_size for f in files)
    for verify in (True, False):
        began = time.perf_counter()
        data = read_telemetry_files(files, verify_crc=verify)
        read_s = time.perf_counter() - began
        began = time.perf_counter()
        low = np.nanmin(data.rows, axis=0)
        high = np.nanmax(data.rows, axis=0)
        mean = np.nanmean(data.rows, axis=0)
        summary_s = time.perf_counter() - began
        assert len(data) == total_rows and low.shape == high.shape == mean.shape
        print(f"reader, {total_rows} rows x {schema.width} columns in {len(files)} files "
              f"({size / 1e6:.0f} MB), CRC {'on' if verify else 'off'}: read {read_s:.2f} s "
              f"({total_rows / read_s / 1e6:.1f} M rows/s), min/max/mean of every column "
              f"{summary_s:.2f} s")
        del data


class TimedWriter(TelemetryWriter):
    """A writer that notes when each of its steps ran (monotonic seconds)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.step_spans: list[tuple[float, float]] = []

    def step(self) -> int:
        began = time.monotonic()
        written = super().step()
        self.step_spans.append((began, time.monotonic()))
        return written


def bench_lateness(directory: Path, seconds: float, late_s: float = 3e-4) -> None:
    """Lateness with the writer thread off and on, and whether late cycles meet its steps."""
    cycles = int(seconds / PERIOD_S)
    for with_writer in (False, True):
        cycle, recorder, _ = moving_cycle(ring_rows=20_000)
        ring = recorder._ring
        writer = TimedWriter(ring, directory / "lateness", run_id=f"late-{with_writer}",
                             fsync_interval_s=5.0)
        stop = threading.Event()
        consumer: threading.Thread | None = None
        if with_writer:
            writer.start()
        else:  # a consumer that only discards, so the ring never overflows
            def drain(stop: threading.Event = stop, ring: TelemetryRing = ring) -> None:
                while not stop.wait(0.2):
                    ring.take()
            consumer = threading.Thread(target=drain, daemon=True)
            consumer.start()
        loop = run_cycles(cycle, MonotonicClock(), cycles)
        stop.set()
        if consumer is not None:
            consumer.join()
        else:
            writer.close()
        s = loop.summary()
        late = loop._lateness_s[:min(loop.cycles, cycles)]
        late_idx = np.nonzero(late > late_s)[0]
        label = "ON " if with_writer else "OFF"
        print(f"1 kHz loop {seconds:g} s, writer thread {label}: lateness p50 "
              f"{s.lateness_p50_s * 1e6:.0f} us, p99 {s.lateness_p99_s * 1e6:.0f} us, "
              f"max {s.lateness_max_s * 1e6:.0f} us, > {late_s * 1e3:g} ms: {len(late_idx)}; "
              f"overruns {s.overruns}/{s.cycles}; rows written {writer.rows_written}, "
              f"dropped {writer.stats()['rows_dropped']}")
        if with_writer and writer.step_spans:
            spans = np.array(writer.step_spans)
            durations = spans[:, 1] - spans[:, 0]
            deadlines = loop.start_s + late_idx * PERIOD_S
            margin = 1e-3
            near = sum(bool(np.any((spans[:, 0] - margin <= t) & (t <= spans[:, 1] + margin)))
                       for t in deadlines)
            covered = float(np.sum(durations + 2 * margin)) / seconds
            print(f"  writer steps: {len(spans)}, median {np.median(durations) * 1e6:.0f} us, "
                  f"max {durations.max() * 1e6:.0f} us (thread time, GIL mostly released in "
                  f"I/O); late cycles within 1 ms of a step: {near} of {len(late_idx)} "
                  f"(by chance: {covered * len(late_idx):.1f})")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=3_600_000)
    parser.add_argument("--calls", type=int, default=100_000)
    parser.add_argument("--lateness-s", type=float, default=3.0)
    parser.add_argument("--dir", type=Path, default=None)
    args = parser.parse_args(argv)
    directory = args.dir or Path(tempfile.mkdtemp(prefix="asmcd-bench-telemetry-"))
    print(f"python {sys.version.split()[0]}, numpy {np.__version__}, "
          f"switch interval {sys.getswitchinterval() * 1e3:.1f} ms")
    try:
        bench_record(args.calls)
        bench_writer(directory)
        bench_reader(directory, args.rows)
        if args.lateness_s > 0:
            bench_lateness(directory, args.lateness_s)
    finally:
        if args.dir is None:
            shutil.rmtree(directory, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
