"""Warnings a run carries whatever its exit status says, worded once for the plant's summary
and for the review of its recording (a light module: the plant imports it)."""

from __future__ import annotations

# A realtime run with more of its periods late than this was flown behind its clock: its
# figures describe a loop slower than the one specified (issue 27: flagged, exit unchanged).
MISS_FLAG_SHARE = 0.01
# About two seconds of 1 kHz traffic: a recorder that far behind is starved, not just late.
RECORDER_BEHIND_BYTES = 1 << 20


def failsafe_flags(failsafe_steps: int, steps: int) -> list[str]:
    """Any time flown in failsafe, with its share."""
    if not failsafe_steps or not steps:
        return []
    return [f"{failsafe_steps} of {steps} steps ({100 * failsafe_steps / steps:.1f} %) flown in failsafe"]


def timing_flags(deadline_misses: int | None, steps: int, latency_p99_us: float | None,
                 period_us: float | None) -> list[str]:
    """A realtime run flown late: deadline misses beyond MISS_FLAG_SHARE of its periods, and a
    latency p99 beyond one period (most answers then act a period or more after their state)."""
    out = []
    if deadline_misses and steps and deadline_misses > MISS_FLAG_SHARE * steps:
        out.append(f"{deadline_misses} of {steps} periods ({100 * deadline_misses / steps:.1f} %) missed their "
                   f"deadline: the run was flown late (more than {100 * MISS_FLAG_SHARE:g} %)")
    if latency_p99_us is not None and period_us and latency_p99_us > period_us:
        out.append(f"latency p99 {latency_p99_us:.0f} us is more than a period ({period_us:.0f} us)")
    return out


def recorder_flags(backlog_max_bytes: int) -> list[str]:
    """A recorder that fell behind: the loop process held its records in memory meanwhile."""
    if backlog_max_bytes < RECORDER_BEHIND_BYTES:
        return []
    return [f"the recorder fell behind: the plant held up to {backlog_max_bytes / 2**20:.1f} MiB of records for "
            "it (its memory grows while it does; past the backlog limit records are dropped)"]



def wrap_flags(transport: str, times: int) -> list[str]:
    """The attitude sent past what the wire carries as itself (the plant's attitude_wrapped)."""
    if not times:
        return []
    return [f"the attitude left what {transport} carries as itself {times} time(s) (a half turn: "
            "docs/wire-contract.md): the autopilot saw other angles (2 pi away in pitch or roll) and flew on them"]
