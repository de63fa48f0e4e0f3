"""The offline loop: plant and autopilot in one process, scalar and batched, and re-flights of recordings."""
