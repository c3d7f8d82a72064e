"""Tracking metrics of a run, overall and per segment of the reference.

Computed once after a run from the per-cycle arrays (vectorised numpy), never on
the control loop's hot path. Conventions:

* the error is the TRUE plant position minus the reference, ``e_k = x(t_k) - x_d(t_k)``
  (the measured position is quantised; the controller sees that, the metrics do not);
* the error is sampled at every cycle ``t_k = k T`` *and* once more at the end of
  the run ``t_n = n T``, after the last command has acted, so ``n + 1`` samples;
* segment ``i`` (a move with its dwell, ``[start_i, end_i]``) owns the error samples
  at ``t_k`` in that closed interval, the commands of the cycles in
  ``[start_i, end_i)``, and its *final* error is the sample at ``end_i``: where the
  rod is when the dwell ends.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class TrackingMetrics:
    """Errors in m, the command in its own units (normalised spool, [-1, 1])."""

    max_abs_error_m: float
    rms_error_m: float
    final_abs_error_m: float
    max_abs_command: float
    saturated_fraction: float

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


@dataclass(frozen=True, slots=True)
class SegmentMetrics:
    """One segment of the reference (a move with its dwell) and its metrics."""

    index: int
    to_m: float
    start_s: float
    end_s: float
    metrics: TrackingMetrics

    def as_dict(self) -> dict[str, float | int]:
        return {"index": self.index, "to_m": self.to_m, "start_s": self.start_s,
                "end_s": self.end_s, **self.metrics.as_dict()}


def cycle_at(t_s: float, period_s: float) -> int:
    """The cycle index whose time ``k T`` is ``t_s`` (up to rounding), or the last before it."""
    return math.floor(t_s / period_s + 1e-9)


def tracking_metrics(error_m: FloatArray, command: FloatArray,
                     saturated: npt.NDArray[np.bool_]) -> TrackingMetrics:
    """Metrics of one window: ``error_m`` (last sample = final), commands and saturation flags."""
    abs_e = np.abs(error_m)
    return TrackingMetrics(
        max_abs_error_m=float(abs_e.max()),
        rms_error_m=float(np.sqrt(np.mean(error_m * error_m))),
        final_abs_error_m=float(abs_e[-1]),
        max_abs_command=float(np.abs(command).max()) if command.size else 0.0,
        saturated_fraction=float(saturated.mean()) if saturated.size else 0.0,
    )


def segment_metrics(error_m: FloatArray, command: FloatArray, saturated: npt.NDArray[np.bool_],
                    period_s: float, end_times_s: Sequence[float],
                    targets_m: Sequence[float]) -> list[SegmentMetrics]:
    """Per-segment metrics; ``error_m`` has one more sample than ``command`` (see module doc)."""
    n = command.size
    if error_m.size != n + 1 or saturated.size != n:
        raise ValueError(f"need n + 1 errors for n commands, got {error_m.size} and {n}")
    result: list[SegmentMetrics] = []
    start_s = 0.0
    first = 0
    for i, (end_s, to_m) in enumerate(zip(end_times_s, targets_m, strict=True)):
        last = min(cycle_at(end_s, period_s), n)
        if i == len(end_times_s) - 1:
            last = n
        window = tracking_metrics(error_m[first:last + 1], command[first:last],
                                  saturated[first:last])
        result.append(SegmentMetrics(i, float(to_m), start_s, float(end_s), window))
        start_s = float(end_s)
        first = last
    return result
