"""A single-producer, single-consumer ring of telemetry rows with exact drop counting.

The loop thread (producer) writes one row in place into a preallocated 2-D float64
array and then publishes it by storing ``head + 1`` into :attr:`TelemetryRing.head`;
it never takes a lock and never allocates. The writer thread (consumer) takes every
committed row in bulk with :meth:`TelemetryRing.take`.

Memory ordering. ``head`` is a plain int attribute: in CPython with the GIL an
attribute store is atomic, and every hand-over of the GIL is a mutex release/acquire
(a full barrier), so a consumer that reads ``head == h + 1`` also sees the bytes of
row ``h`` the producer wrote before that store. (A free-threaded build would need an
explicit atomic; this module is for the GIL build the project runs on.)

Overrun. The producer never waits: when the consumer falls behind by more than the
capacity, the oldest rows are overwritten. The consumer detects that seqlock-style:
it reads ``head``, copies the rows it wants, reads ``head`` again, and discards (and
counts) every copied row whose slot the producer may have reached in the meantime --
the producer writing row ``j`` clobbers the slot of row ``j - slots`` *before* it
publishes ``j`` (between its write and its ``head`` store the GIL may pass to the
consumer), so after seeing ``head2`` only rows with index ``> head2 - slots`` are
intact. One spare slot (``slots = capacity + 1``) makes ``capacity`` the exact
number of rows the ring holds without loss. No row is lost silently:
``taken + dropped == head`` after the final take.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from asmcd.errors import ConfigError
from asmcd.telemetry.schema import DTYPE, TelemetrySchema

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class RowBatch:
    """Rows taken from the ring: rows ``first_row ..`` (producer's row numbers, from 0).

    ``dropped_before`` rows immediately before ``first_row`` were overwritten before
    they could be taken.
    """

    first_row: int
    rows: FloatArray
    dropped_before: int

    @property
    def end_row(self) -> int:
        """One past the last row number in the batch."""
        return self.first_row + len(self.rows)


class TelemetryRing:
    """``capacity_rows`` preallocated rows of ``schema.width`` float64 (SPSC, no lock)."""

    __slots__ = ("_tail", "array", "buffer", "capacity", "dropped", "head", "schema", "slots",
                 "taken")

    def __init__(self, schema: TelemetrySchema, capacity_rows: int) -> None:
        if isinstance(capacity_rows, bool) or not isinstance(capacity_rows, int) \
                or capacity_rows < 2:
            raise ConfigError("telemetry.capacity_rows", f"must be an int >= 2: {capacity_rows!r}")
        self.schema = schema
        self.capacity = capacity_rows
        """Rows the ring holds without loss while the consumer is away."""
        self.slots = capacity_rows + 1
        """Rows of :attr:`array`: row ``n`` lives in slot ``n % slots``."""
        # np.full touches every page now, not on the loop thread's first lap
        self.array: FloatArray = np.full((self.slots, schema.width), math.nan, dtype=DTYPE)
        self.buffer = self.array.data.cast("B")
        """The array's bytes, for ``struct.pack_into`` by the producer."""
        self.head = 0
        """Rows published so far (producer-owned; the next row's number)."""
        self._tail = 0
        self.taken = 0
        self.dropped = 0

    # --- producer (loop thread) -------------------------------------------------------------

    def append(self, values: Sequence[float]) -> None:
        """Write one row (``schema.width`` values) and publish it.

        The general-purpose producer path; :class:`~asmcd.telemetry.CycleRecorder`
        packs its row straight into :attr:`buffer` instead, which is cheaper.
        """
        head = self.head
        self.array[head % self.slots] = values
        self.head = head + 1

    # --- consumer (writer thread) -----------------------------------------------------------

    @property
    def backlog(self) -> int:
        """Rows published but not taken yet (may exceed the capacity: those are lost)."""
        return self.head - self._tail

    @property
    def next_row(self) -> int:
        """The row number the next :meth:`take` starts from (before any drop)."""
        return self._tail

    def take(self, max_rows: int | None = None) -> RowBatch:
        """Copy out the oldest committed rows not yet taken (at most ``max_rows``).

        Only one thread may call this. Rows overwritten before they could be copied
        are counted in :attr:`dropped` and in the batch's ``dropped_before``.
        """
        capacity = self.capacity
        slots = self.slots
        head = self.head
        tail = self._tail
        lost = 0
        if head - tail > capacity:
            lost = head - tail - capacity
            tail = head - capacity
        end = head if max_rows is None else min(head, tail + max(max_rows, 0))
        count = end - tail
        start_slot = tail % slots
        if start_slot + count <= slots:
            rows = self.array[start_slot:start_slot + count].copy()
        else:
            rows = np.concatenate((self.array[start_slot:],
                                   self.array[:start_slot + count - slots]))
        oldest_intact = self.head - slots + 1
        if tail < oldest_intact:
            cut = min(oldest_intact - tail, count)
            rows = rows[cut:]
            lost += cut
            tail += cut
        self._tail = end
        self.dropped += lost
        self.taken += len(rows)
        return RowBatch(first_row=tail, rows=rows, dropped_before=lost)
