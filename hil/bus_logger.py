"""`hil record`: log every frame on a CAN bus to MCAP, as an independent bus logger would.

It listens only (a monitor link): frames are decoded with the project's DBC and every
rejection is recorded with its reason, but nothing is ever sent.
"""

from __future__ import annotations

import json
import signal
import sys
import time
from typing import Any

from logs.recorder import Recorder
from plant_server.versions import versions
from protocols.can_link import CanLink


def record_bus(interface: str | None, channel: str | None, out: str, duration_s: float | None = None,
               summary_json: str | None = None) -> dict[str, Any]:
    link = CanLink(None, interface=interface, channel=channel)
    recorder = Recorder(out, {"run": {"role": "bus-logger", "transport": "can",
                                      "bus": json.dumps(link.config, default=str)}, "versions": versions()})
    link.tap = recorder.tap
    stop: list[str] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _f: stop.append(signal.Signals(signum).name))
    print(f"hil record: logging {link.config.get('interface')}/{link.config.get('channel')} to {out}",
          file=sys.stderr, flush=True)
    start = time.monotonic()
    try:
        while not stop and (duration_s is None or time.monotonic() - start < duration_s):
            link.recv(0.1)
    finally:
        link.close()
        recorder.close()
    summary = {"frames": link.counters.rx_units, "messages": link.counters.as_dict()["received"],
               "rejected": dict(link.counters.rejected), "recording": out,
               "stopped_by": stop[0] if stop else "duration"}
    if summary_json:
        with open(summary_json, "w", encoding="utf-8") as fh:
            json.dump(summary, fh, indent=2)
    print(f"hil record: {summary['frames']} frames, rejected {summary['rejected'] or 0}", file=sys.stderr)
    return summary
