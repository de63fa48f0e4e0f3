"""`hil record`: log every frame on a CAN bus to MCAP, as an independent bus logger would.

It listens only (a monitor link): frames are decoded with the project's DBC and every
rejection is recorded with its reason, but nothing is ever sent.
"""

from __future__ import annotations

import json
import signal
import sys
import time
from collections.abc import Callable
from typing import Any

from logs.recorder import Recorder
from logs.run_metadata import run_metadata
from protocols.can_link import CanLink


class RecordingFailed(RuntimeError):
    pass


def record_bus(interface: str | None, channel: str | None, out: str, duration_s: float | None = None,
               summary_json: str | None = None, should_stop: Callable[[], str | None] | None = None,
               ready: Callable[[], None] | None = None) -> dict[str, Any]:
    """Log until `should_stop()` returns a reason (or duration_s passes)."""
    link = CanLink(None, interface=interface, channel=channel)
    recorder = Recorder(out, run_metadata("bus-logger", transport="can",
                                          run={"bus": json.dumps(link.config, default=str)}))
    link.tap = recorder.tap
    print(f"hil record: logging {link.config.get('interface')}/{link.config.get('channel')} to {out}",
          file=sys.stderr, flush=True)
    if ready is not None:
        ready()
    start = time.monotonic()
    stopped_by = "duration"
    try:
        while duration_s is None or time.monotonic() - start < duration_s:
            reason = should_stop() if should_stop is not None else None
            if reason:
                stopped_by = reason
                break
            link.recv(0.05)
            recorder.commit()
            if recorder.failed:
                stopped_by = "recording failed"
                break
        # A clean stop loses nothing already on the bus: drain the socket until it is quiet.
        # Quiet is a wait that neither returned a message nor read a frame: one frame can
        # complete two messages, and the second is returned without reading.
        while not recorder.failed:
            units = link.counters.rx_units
            got = link.recv(0.05)
            recorder.commit()
            if got is None and link.counters.rx_units == units:
                break
    finally:
        link.close()
        recorder.close()
    summary = {"frames": link.counters.rx_units, "messages": link.counters.as_dict()["received"],
               "rejected": dict(link.counters.rejected), "recording": out,
               "stopped_by": stopped_by, "recording_failed": recorder.failed, "dropped": recorder.dropped}
    if summary_json:
        with open(summary_json, "w", encoding="utf-8") as fh:
            json.dump(summary, fh, indent=2)
    print(f"hil record: {summary['frames']} frames, rejected {summary['rejected'] or 0}", file=sys.stderr)
    if recorder.failed:
        raise RecordingFailed(recorder.failed)
    return summary


def record_bus_until_signalled(interface: str | None, channel: str | None, out: str,
                               duration_s: float | None = None, summary_json: str | None = None) -> dict[str, Any]:
    """The CLI's version: SIGINT or SIGTERM ends the log cleanly (summary and index written)."""
    stop: list[str] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _f: stop.append(signal.Signals(signum).name))
    return record_bus(interface, channel, out, duration_s, summary_json, lambda: stop[0] if stop else None)
