"""Bounded streaming statistics for per-period samples (latency, lateness, compute time).

A run of hours at 1 kHz must not keep every sample. `StreamingQuantiles` counts nanosecond
samples into fixed logarithmic bins (each 1 % wide, 1 ns to 1000 s), exactly like an HDR
histogram: memory is fixed (about 22 KiB) whatever the run's length, count, min, max and mean
are exact, and a percentile is the geometric middle of its bin, within 0.5 % of the exact
sample percentile. Samples are buffered and folded into the bins by numpy in blocks, so adding
one costs an array append.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Sequence

import numpy as np

BIN_RATIO = 1.01
_LOG_RATIO = math.log(BIN_RATIO)
_MAX_NS = 1e12
N_BINS = math.ceil(math.log(_MAX_NS) / _LOG_RATIO) + 1  # bin 0: at or below 1 ns
_FOLD_EVERY = 4096


class StreamingQuantiles:
    """Nanosecond samples in, microsecond figures out, in fixed memory."""

    def __init__(self) -> None:
        self._bins = np.zeros(N_BINS, dtype=np.int64)
        self._buffer = array("q")
        self.count = 0
        self.min_ns: int | None = None
        self.max_ns: int | None = None
        self._sum_ns = 0

    def add(self, value_ns: int) -> None:
        self._buffer.append(value_ns)
        if len(self._buffer) >= _FOLD_EVERY:
            self._fold()

    def __len__(self) -> int:
        return self.count + len(self._buffer)

    def _fold(self) -> None:
        if not self._buffer:
            return
        v = np.frombuffer(self._buffer, dtype=np.int64)
        lo, hi = int(v.min()), int(v.max())
        self.min_ns = lo if self.min_ns is None else min(self.min_ns, lo)
        self.max_ns = hi if self.max_ns is None else max(self.max_ns, hi)
        self._sum_ns += int(v.sum())
        self.count += len(v)
        idx = np.ceil(np.log(np.maximum(v, 1).astype(np.float64)) / _LOG_RATIO).astype(np.int64)
        self._bins += np.bincount(np.minimum(idx, N_BINS - 1), minlength=N_BINS)
        self._buffer = array("q")

    @property
    def mean_us(self) -> float | None:
        self._fold()
        return self._sum_ns / self.count / 1e3 if self.count else None

    def percentiles_us(self, qs: Sequence[float] = (50, 99)) -> list[float | None]:
        """The qs-th percentiles in microseconds (0 is the exact min, 100 the exact max)."""
        self._fold()
        if not self.count:
            return [None for _ in qs]
        assert self.min_ns is not None and self.max_ns is not None
        cum = np.cumsum(self._bins)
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
