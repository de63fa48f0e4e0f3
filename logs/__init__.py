"""Recording and offline review: MCAP logs and the metrics computed from them."""
