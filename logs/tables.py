"""Plain-text tables for terminals: metrics at a glance."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from logs.step_metrics import METRIC_NAMES, StepMetrics

_HEADERS = {
    "sse": "sse",
    "overshoot": "overshoot",
    "overshoot_rel_final": "os/final",
    "rise_time_s": "rise [s]",
    "settling_time_s": "settle [s]",
    "peak_time_s": "peak [s]",
}


def format_table(headers: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """Left-aligned text columns separated by two spaces, with a rule under the header."""
    cells = [[str(h) for h in headers]] + [["-" if c is None else str(c) for c in r] for r in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(headers))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _fmt(value: float | None, name: str) -> str | None:
    if value is None:
        return None
    return f"{value:.3f}" if name.endswith("_s") else f"{value:.4f}"


def format_metrics(results: Mapping[str, Mapping[str, StepMetrics]]) -> str:
    """Table of {controller: {channel: metrics}}; '-' where a metric is undefined."""
    rows = []
    for controller, channels in results.items():
        for channel, metrics in channels.items():
            rows.append([controller, channel, *(_fmt(metrics[m], m) for m in METRIC_NAMES)])
    return format_table(["controller", "channel", *(_HEADERS[m] for m in METRIC_NAMES)], rows)
