"""Warnings a run carries whatever its exit status says, worded once for the plant's summary
and for the review of its recording (a light module: the plant imports it)."""

from __future__ import annotations


def failsafe_flags(failsafe_steps: int, steps: int) -> list[str]:
    """Any time flown in failsafe, with its share."""
    if not failsafe_steps or not steps:
        return []
    return [f"{failsafe_steps} of {steps} steps ({100 * failsafe_steps / steps:.1f} %) flown in failsafe"]
