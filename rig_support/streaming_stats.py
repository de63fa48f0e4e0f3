"""Bounded streaming statistics for per-period samples (latency, lateness, compute time).

A run of hours at 1 kHz must not keep every sample. `StreamingQuantiles` counts nanosecond
samples into fixed logarithmic bins (each 1 % wide, 1 ns to 1000 s), exactly like an HDR
histogram: memory is fixed (about 22 KiB) whatever the run's length, count, min, max and mean
are exact, and a percentile is the geometric middle of its bin, within 0.5 % of the exact
sample percentile. A sample below 1 ns (a step taken early) counts in the lowest bin.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Sequence

import numpy as np

BIN_RATIO = 1.01
_INV_LOG_RATIO = 1.0 / math.log(BIN_RATIO)
_MAX_NS = 1e12
N_BINS = math.ceil(math.log(_MAX_NS) * _INV_LOG_RATIO) + 1  # bin 0: at or below 1 ns


class StreamingQuantiles:
    """Nanosecond samples in, microsecond figures out, in fixed memory."""

    def __init__(self) -> None:
        self._bins = array("q", bytes(8 * N_BINS))
        self.count = 0
        self.min_ns: int | None = None
        self.max_ns: int | None = None
        self._sum_ns = 0

    def add(self, value_ns: int) -> None:
        # Pure Python and constant time (about 0.3 us): this runs inside the loop's period, where
        # folding blocks of samples with numpy cost a 60-900 us stall every few seconds.
        if value_ns > 1:
            b = math.ceil(math.log(value_ns) * _INV_LOG_RATIO)
            self._bins[b if b < N_BINS else N_BINS - 1] += 1
        else:
            self._bins[0] += 1
        self.count += 1
        self._sum_ns += value_ns
        if self.min_ns is None or value_ns < self.min_ns:
            self.min_ns = value_ns
        if self.max_ns is None or value_ns > self.max_ns:
            self.max_ns = value_ns

    def __len__(self) -> int:
        return self.count

    @property
    def mean_us(self) -> float | None:
        return self._sum_ns / self.count / 1e3 if self.count else None

    def percentiles_us(self, qs: Sequence[float] = (50, 99)) -> list[float | None]:
        """The qs-th percentiles in microseconds (0 is the exact min, 100 the exact max)."""
        if not self.count:
            return [None for _ in qs]
        assert self.min_ns is not None and self.max_ns is not None
        cum = np.cumsum(np.frombuffer(self._bins, dtype=np.int64))
        out: list[float | None] = []
        for q in qs:
            if q <= 0:
                out.append(self.min_ns / 1e3)
                continue
            if q >= 100:
                out.append(self.max_ns / 1e3)
                continue
            # The sample of rank ceil(q% of n), as numpy's "inverted_cdf" percentile picks it.
            rank = max(1, math.ceil(q / 100 * self.count))
            b = int(np.searchsorted(cum, rank))
            middle_ns = BIN_RATIO ** (b - 0.5) if b > 0 else 1.0  # bin b holds (ratio^(b-1), ratio^b]
            out.append(min(max(middle_ns, self.min_ns), self.max_ns) / 1e3)
        return out
