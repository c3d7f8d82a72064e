"""The SPSC telemetry ring: order, wrap-around, exact drop counting, torn-row safety."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from asmcd.errors import ConfigError
from asmcd.telemetry import Column, TelemetryRing, TelemetrySchema

SCHEMA = TelemetrySchema([Column("row_s", "s", ""), Column("twice", "1", ""),
                          Column("neg", "1", "")])


def row(i: int) -> list[float]:
    return [float(i), 2.0 * i, -float(i)]


def test_rows_come_out_in_order_with_their_row_numbers() -> None:
    ring = TelemetryRing(SCHEMA, 8)
    for i in range(5):
        ring.append(row(i))
    batch = ring.take()
    assert batch.first_row == 0 and batch.dropped_before == 0
    np.testing.assert_array_equal(batch.rows, [row(i) for i in range(5)])
    assert ring.take().rows.shape == (0, 3)


def test_take_across_the_wrap_point_keeps_the_order() -> None:
    ring = TelemetryRing(SCHEMA, 8)
    for i in range(6):
        ring.append(row(i))
    ring.take()
    for i in range(6, 13):
        ring.append(row(i))
    batch = ring.take()
    assert batch.first_row == 6
    np.testing.assert_array_equal(batch.rows[:, 0], np.arange(6, 13))


def test_overflow_drops_the_oldest_rows_and_counts_them_exactly() -> None:
    ring = TelemetryRing(SCHEMA, 8)
    for i in range(8 + 5):
        ring.append(row(i))
    batch = ring.take()
    assert batch.dropped_before == 5 and ring.dropped == 5
    assert batch.first_row == 5
    np.testing.assert_array_equal(batch.rows[:, 0], np.arange(5, 13))


def test_max_rows_takes_a_prefix_and_leaves_the_rest() -> None:
    ring = TelemetryRing(SCHEMA, 16)
    for i in range(10):
        ring.append(row(i))
    first = ring.take(max_rows=4)
    second = ring.take()
    assert (first.first_row, len(first.rows)) == (0, 4)
    assert (second.first_row, len(second.rows)) == (4, 6)


def test_capacity_must_be_an_int_of_at_least_two() -> None:
    with pytest.raises(ConfigError, match=r"telemetry.capacity_rows"):
        TelemetryRing(SCHEMA, 1)


@settings(max_examples=60, deadline=None)
@given(capacity=st.integers(2, 12),
       ops=st.lists(st.one_of(st.integers(0, 30), st.none()), max_size=40))
def test_every_row_is_either_taken_once_or_counted_dropped(capacity: int,
                                                           ops: list[int | None]) -> None:
    ring = TelemetryRing(SCHEMA, capacity)
    taken: list[float] = []
    dropped = 0
    produced = 0
    for op in [*ops, None]:
        if op is None:
            batch = ring.take()
            expected_first = len(taken) + dropped + batch.dropped_before
            assert batch.first_row == expected_first
            taken.extend(batch.rows[:, 0].tolist())
            dropped += batch.dropped_before
        else:
            for _ in range(op):
                ring.append(row(produced))
                produced += 1
    assert len(taken) + dropped == produced == ring.head
    assert ring.dropped == dropped
    assert taken == sorted(set(taken))
    # what was kept is always the newest `capacity` rows at each take
    assert all(taken[i] < taken[i + 1] for i in range(len(taken) - 1))


def test_a_producer_overwriting_during_takes_never_yields_a_torn_row() -> None:
    ring = TelemetryRing(SCHEMA, 64)
    total = 200_000
    done = threading.Event()

    def produce() -> None:
        for i in range(total):
            ring.append(row(i))
        done.set()

    producer = threading.Thread(target=produce)
    producer.start()
    taken = 0
    dropped = 0
    while True:
        finished = done.is_set()
        batch = ring.take()
        rows = batch.rows
        # each row must be one producer row, whole: columns agree and numbers are consecutive
        np.testing.assert_array_equal(rows[:, 1], 2.0 * rows[:, 0])
        np.testing.assert_array_equal(rows[:, 2], -rows[:, 0])
        np.testing.assert_array_equal(rows[:, 0], np.arange(batch.first_row, batch.end_row))
        taken += len(rows)
        dropped += batch.dropped_before
        if finished:
            break
    producer.join()
    assert taken + dropped == total
    assert ring.dropped == dropped


class _MeddlingArray(np.ndarray[Any, np.dtype[np.float64]]):
    """An array whose next slice read lets a "producer" append rows first."""

    hook: list[Callable[[], None]]

    def __getitem__(self, key: Any) -> Any:
        result = super().__getitem__(key)
        hooks = getattr(self, "hook", [])
        while hooks:
            hooks.pop()()
        return result


def test_rows_overwritten_while_they_are_copied_are_discarded_and_counted() -> None:
    ring = TelemetryRing(SCHEMA, 8)
    for i in range(8):
        ring.append(row(i))
    meddling = ring.array.view(_MeddlingArray)
    produced = [8]

    def producer_runs_during_the_copy() -> None:
        # the slice view is taken, its copy not yet made: 3 new rows land in it
        for _ in range(3):
            ring.array[produced[0] % ring.slots] = row(produced[0])
            ring.head = produced[0] = produced[0] + 1

    meddling.hook = [producer_runs_during_the_copy]
    ring.array = meddling
    batch = ring.take()
    np.testing.assert_array_equal(batch.rows[:, 0], np.arange(batch.first_row, batch.end_row))
    assert batch.end_row == 8
    assert batch.dropped_before == 3 and ring.dropped == 3
    rest = ring.take()
    assert rest.first_row == 8 and len(rest.rows) == 3
