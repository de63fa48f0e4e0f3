"""Bounded per-period statistics against numpy's exact percentiles of every sample."""

from __future__ import annotations

import numpy as np
import pytest

from rig_support.streaming_stats import BIN_RATIO, StreamingQuantiles


@pytest.mark.parametrize("seed", [0, 1])
def test_percentiles_are_within_half_a_bin_of_the_exact_ones(seed):
    rng = np.random.default_rng(seed)
    # A latency-like mix: a lognormal body about 100 us, a tail to tens of ms, a few sub-us values.
    samples = np.concatenate([rng.lognormal(np.log(100e3), 0.4, 200_000), rng.uniform(1e6, 3e7, 300),
                              rng.integers(0, 900, 50)]).astype(np.int64)
    rng.shuffle(samples)
    s = StreamingQuantiles()
    for v in samples.tolist():
        s.add(v)
    assert len(s) == len(samples)
    qs = (1, 50, 95, 99, 99.9)
    exact = np.percentile(samples, qs, method="inverted_cdf") / 1e3
    for q, got, want in zip(qs, s.percentiles_us(qs), exact, strict=True):
        assert abs(got / want - 1) <= (BIN_RATIO - 1) / 2 + 1e-12, (q, got, want)
    assert s.percentiles_us((0, 100)) == [samples.min() / 1e3, samples.max() / 1e3]
    assert s.mean_us == pytest.approx(samples.mean() / 1e3, rel=1e-12)


def test_memory_does_not_grow_with_samples():
    import tracemalloc

    s = StreamingQuantiles()
    for v in range(10_000):
        s.add(v)
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    for v in range(10_000, 1_010_000):
        s.add(v)
    grown = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    assert grown < 4096, grown  # a million samples more: a few ints, not 8 MB of them
    assert len(s) == 1_010_000


def test_no_samples_gives_none():
    assert StreamingQuantiles().percentiles_us((50, 99)) == [None, None]
