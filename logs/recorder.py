"""MCAP recording of everything that crosses the link, off the loop's thread.

Channels (log_time = send or receive time, CLOCK_MONOTONIC ns; see the "clock" metadata):
  /raw/tx, /raw/rx       every wire unit as it crossed the wire (message encoding
                          "mavlink2", "can_frame" or "json"; no schema)
  /tx/<Type>, /rx/<Type>  the decoded view of accepted messages, JSON with a JSON Schema
  /events                 rejections, watchdog, failsafe, deadline misses, ... (JSON)
  /plant/step             what the plant applied each period (JSON)
Metadata records: "scenario" (the scenario as JSON), "run", "versions", "clock".

The loop only appends to a queue; a writer thread encodes, writes and, every
`flush_interval_s`, closes the open chunk and fsyncs, so a recording cut by SIGKILL
or power loss stays readable up to its last flushed chunk. close() drains the
queue and writes the summary and indexes.
"""

from __future__ import annotations

import json
import os
import queue
import threading
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from logs.schemas import EVENT_SCHEMA, MESSAGE_SCHEMAS, STEP_SCHEMA, schema_bytes
from protocols.link import Ignored, Rejection, WireRecord

RAW_ENCODING = {"mavlink": "mavlink2", "can": "can_frame", "memory": "json"}
PROFILE = "launch-hil"
_STOP = object()


def clock_metadata() -> dict[str, str]:
    mono, wall = time.monotonic_ns(), time.time_ns()
    return {
        "log_time": "CLOCK_MONOTONIC nanoseconds (time.monotonic_ns), shared by all processes on the host",
        "monotonic_ns_at_start": str(mono),
        "unix_ns_at_start": str(wall),
        "to_wall_time": "unix_ns = log_time - monotonic_ns_at_start + unix_ns_at_start",
    }


class Recorder:
    def __init__(self, path: str | Path, metadata: dict[str, dict[str, str]] | None = None,
                 flush_interval_s: float = 0.5, chunk_size: int = 512 * 1024) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("wb")
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="launch-hil recorder")
        for name, data in {"clock": clock_metadata(), **(metadata or {})}.items():
            self._writer.add_metadata(name, data)
        self._file.flush()
        self._channels: dict[tuple[str, str], int] = {}
        self._schemas: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self.flush_interval_s = flush_interval_s
        self.written = 0
        self.error: BaseException | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="mcap-recorder", daemon=True)
        self._thread.start()

    # -- called from the loop (cheap) ------------------------------------------------------
    def tap(self, record: WireRecord) -> None:
        self._queue.put(("wire", record))

    def event(self, time_ns: int, kind: str, **fields: Any) -> None:
        self._queue.put(("json", "/events", time_ns, {"kind": kind, **fields}))

    def step(self, time_ns: int, data: dict[str, Any]) -> None:
        self._queue.put(("json", "/plant/step", time_ns, data))

    # -- writer thread ---------------------------------------------------------------------
    def _channel(self, topic: str, encoding: str, schema_name: str | None = None,
                 schema: dict[str, Any] | None = None) -> int:
        key = (topic, encoding)
        cid = self._channels.get(key)
        if cid is None:
            sid = 0
            if schema_name is not None and schema is not None:
                sid = self._schemas.get(schema_name, 0)
                if not sid:
                    sid = self._writer.register_schema(schema_name, "jsonschema", schema_bytes(schema))
                    self._schemas[schema_name] = sid
            cid = self._writer.register_channel(topic, encoding, sid)
            self._channels[key] = cid
        return cid

    def _add(self, cid: int, time_ns: int, data: bytes) -> None:
        seq = self._sequence.get(cid, 0)
        self._sequence[cid] = seq + 1
        self._writer.add_message(cid, log_time=time_ns, data=data, publish_time=time_ns, sequence=seq)
        self.written += 1

    def _write_wire(self, rec: WireRecord) -> None:
        raw_cid = self._channel(f"/raw/{rec.direction}", RAW_ENCODING.get(rec.transport, rec.transport))
        for unit in rec.units:
            self._add(raw_cid, rec.time_ns, unit)
        for item in rec.decoded:
            if isinstance(item, Ignored):
                continue
            if isinstance(item, Rejection):
                self._write_json("/events", rec.time_ns, {
                    "kind": "rejected", "reason": item.reason, "detail": item.detail[:500],
                    "direction": rec.direction, "raw_hex": rec.units[0].hex() if rec.units else ""})
                continue
            name = type(item).__name__
            cid = self._channel(f"/{rec.direction}/{name}", "json", name, MESSAGE_SCHEMAS[name])
            # IntEnum fields encode as their integer values.
            self._add(cid, rec.time_ns, json.dumps(asdict(item), allow_nan=True).encode())

    def _write_json(self, topic: str, time_ns: int, data: dict[str, Any]) -> None:
        schema, name = (EVENT_SCHEMA, "Event") if topic == "/events" else (STEP_SCHEMA, "PlantStep")
        cid = self._channel(topic, "json", name, schema)
        self._add(cid, time_ns, json.dumps(data, allow_nan=True).encode())

    def _run(self) -> None:
        next_flush = time.monotonic() + self.flush_interval_s
        try:
            while True:
                timeout = max(0.0, next_flush - time.monotonic())
                try:
                    item = self._queue.get(timeout=timeout)
                except queue.Empty:
                    item = None
                if item is _STOP:
                    break
                if item is not None:
                    if item[0] == "wire":
                        self._write_wire(item[1])
                    else:
                        self._write_json(item[1], item[2], item[3])
                if time.monotonic() >= next_flush:
                    self._flush()
                    next_flush = time.monotonic() + self.flush_interval_s
        except BaseException as exc:  # never lose the reason a recording stopped
            self.error = exc

    def _flush(self) -> None:
        self._writer.flush()
        self._file.flush()
        os.fsync(self._file.fileno())

    def pending(self) -> int:
        return self._queue.qsize()

    def close(self) -> None:
        """Drain everything queued, write summary and indexes, close the file."""
        if self._closed:
            return
        self._closed = True
        self._queue.put(_STOP)
        self._thread.join()
        if self.error is None:
            self._writer.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        if self.error is not None:
            raise RuntimeError(f"recording {self.path} failed: {self.error!r}") from self.error

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
