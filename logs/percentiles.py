"""The one percentile helper: nanosecond samples in, microsecond figures out."""

from __future__ import annotations

from array import array
from collections.abc import Sequence
from typing import Any

import numpy as np


def percentiles_us(samples_ns: Any, qs: Sequence[float] = (50, 99)) -> list[float | None]:
    """The qs-th percentiles of nanosecond samples (an array("q"), a list or an ndarray), in
    microseconds; None for each when there are no samples."""
    if len(samples_ns) == 0:
        return [None for _ in qs]
    arr = np.frombuffer(samples_ns, dtype=np.int64) if isinstance(samples_ns, array) else np.asarray(samples_ns)
    return [float(v) / 1e3 for v in np.percentile(arr, qs)]
