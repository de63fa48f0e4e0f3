"""Benchmarks: figures, never asserted (the latency/jitter suite, loop, codecs, sim, campaign,
review, placement, profile, soak)."""
