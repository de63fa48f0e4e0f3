"""MCAP recording of everything that crosses the link, in a process of its own.

The loop process only packs each record (a few microseconds; logs/pipe_records.py)
onto a pipe; a recorder process (`python -m logs.recorder`) turns them into MCAP. Writing, JSON
encoding and compression then take neither the loop's GIL nor its time. If the loop
process dies, even by SIGKILL, the pipe closes and the recorder still finishes the
file with its summary and indexes; if the recorder itself is killed, the file stays
readable up to the last chunk it flushed (every `flush_interval_s`, with fsync).

The loop never waits for the recorder: the pipe is non-blocking, and what it does not
take stays in a backlog in the loop process, written on later commits, whole records
only ever (a partial write leaves the rest of the record queued, never torn). A
backlog beyond MAX_BACKLOG_BYTES (about a minute of 1 kHz traffic) drops new records
whole and counts them (`dropped`, a `recorder_overflow` event once it drains). A
recorder that died sets `failed`; the plant then ends its run with a non-zero exit.
`close()` hands over the backlog and waits for the file, each within a timeout.
The recorder runs in its own session, so a Ctrl-C in the terminal never reaches it
before it ignores SIGINT.

Channels (log_time = send or receive time, CLOCK_MONOTONIC ns; see the "clock" metadata):
  /raw/tx, /raw/rx       every wire unit as it crossed the wire (message encoding
                          "mavlink2", "can_frame" or "json"; no schema)
  /tx/<Type>, /rx/<Type>  the decoded view of accepted messages, JSON with a JSON Schema
  /events                 rejections, watchdog, failsafe, deadline misses, ... (JSON)
  /plant/step             what the plant applied each period (JSON)
Metadata records: "clock", then whatever the caller gives ("scenario", "run", "versions").
"""

from __future__ import annotations

import contextlib
import os
import select
import struct
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

from mcap.writer import CompressionType, IndexType, Writer

from logs import json_codec, pipe_records
from logs.schemas import (
    EVENT_SCHEMA,
    INJECTION_SCHEMA,
    MESSAGE_SCHEMAS,
    STEP_SCHEMA,
    StepRecord,
    schema_bytes,
    step_document,
    step_nones,
)
from logs.topics import EVENT_TOPIC, INJECTION_TOPIC, STEP_TOPIC, TRUE_STATE_TOPIC, decoded_topic, raw_topic
from protocols.link import WireRecord

RAW_ENCODING = {"mavlink": "mavlink2", "can": "can_frame", "memory": "json"}
PROFILE = "launch-hil"
FRAME = struct.Struct("<I")
PIPE_BYTES = 1 << 20  # Linux F_SETPIPE_SZ: a second of 1 kHz traffic fits in the pipe
F_SETPIPE_SZ = 1031
MAX_BACKLOG_BYTES = 64 << 20
COMPACT_BYTES = 1 << 20
# Test and bench hook: the recorder process sleeps this long per batch (a slow disk).
SLOW_ENV = "HIL_RECORDER_TEST_DELAY_S"


def clock_metadata() -> dict[str, str]:
    mono, wall = time.monotonic_ns(), time.time_ns()
    return {
        "log_time": "CLOCK_MONOTONIC nanoseconds (time.monotonic_ns), shared by all processes on the host",
        "monotonic_ns_at_start": str(mono),
        "unix_ns_at_start": str(wall),
        "to_wall_time": "unix_ns = log_time - monotonic_ns_at_start + unix_ns_at_start",
    }


# Each chunk leaves an index entry in the writer until the file is finished, so the chunk count
# sets the recorder's memory growth: one chunk a flush, never cut earlier by size at 1 kHz (about
# 0.6 MiB a second of records). With per-channel message indexes an entry held 1.1 KiB (a dict of
# the rig's 14 channels' offsets: about 68 KiB a minute); without them 0.27 KiB (16 KiB a minute).
# Message indexes only let a reader skip chunks by topic without opening them: this project's
# reader goes front to back, and MCAP readers (the mcap library's, Foxglove) scan a chunk that
# has none, so the chunk index (time ranges, offsets) and the statistics stay and they go.
# A crash loses at most the last flush interval.
FLUSH_INTERVAL_S = 1.0
CHUNK_BYTES = 8 * 1024 * 1024
INDEX_TYPES = IndexType.ALL & ~IndexType.MESSAGE


def _glibc_trim() -> Any:
    import ctypes

    try:
        return ctypes.CDLL("libc.so.6").malloc_trim
    except (OSError, AttributeError):  # not glibc: nothing to trim
        return None


_MALLOC_TRIM = _glibc_trim() if sys.platform.startswith("linux") else None


def _release_free_heap() -> None:
    """Hand the heap pages freed since the last flush back to the kernel. The recorder frees a
    chunk's buffers every flush; without this glibc kept them, and the recorder's resident
    memory grew 271 KiB a minute at 1 kHz against 86 KiB with it (hil bench soak, docs/soak.md)."""
    if _MALLOC_TRIM is not None:
        _MALLOC_TRIM(0)


class OutputsUnavailable(RuntimeError):
    """The live view or the ground-station link could not be started."""


class Recorder:
    """The loop's end: cheap calls that hand records to the recorder process.

    Records collect in a buffer that `commit()` writes to the pipe in one system call;
    the loop calls it when it is about to wait anyway (after publishing a state), so
    the pipe write, and the recorder process waking up, fall into time the loop idles.
    """

    AUTO_COMMIT_BYTES = 64 * 1024
    AUTO_COMMIT_RECORDS = 256  # a caller that never commits still has its records packed and written

    def __init__(self, path: str | Path, metadata: dict[str, dict[str, str]] | None = None,
                 flush_interval_s: float = FLUSH_INTERVAL_S, max_backlog_bytes: int = MAX_BACKLOG_BYTES,
                 live: str | None = None, gcs: str | None = None, gcs_rate_hz: float = 25.0,
                 sched_fifo: int | None = None, cpu: int | None = None) -> None:
        """live: [HOST:]PORT of a Foxglove WebSocket view; gcs: a pymavlink connection string
        for a read-only ground-station stream. Both are served by the recorder process."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        extra = [*(["--live", live] if live else []), *(["--gcs", gcs, "--gcs-rate-hz", str(gcs_rate_hz)] if gcs
                                                       else [])]
        tuning = [*(["--sched-fifo", str(sched_fifo)] if sched_fifo else []), *(["--cpu", str(cpu)] if cpu is not None
                                                                               else [])]
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "logs.recorder", str(self.path), str(flush_interval_s), *extra, *tuning],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, bufsize=0, start_new_session=True)
        assert self._proc.stdin is not None
        self._pipe = self._proc.stdin
        self._fd = self._pipe.fileno()
        try:
            import fcntl

            fcntl.fcntl(self._fd, F_SETPIPE_SZ, PIPE_BYTES)
        except (ImportError, OSError):
            pass  # the default pipe size only means a backlog forms sooner on a slow disk
        os.set_blocking(self._fd, False)
        self.max_backlog_bytes = max_backlog_bytes
        self.written = 0  # records accepted for the file
        self.dropped = 0  # records refused because the backlog was full
        self.backlog_max_bytes = 0  # the most the pipe left with the loop process after a commit
        self.cpu_s: float | None = None  # the recorder process's CPU (user + system) serving the run, once closed
        self._dropped_reported = 0
        self.failed: str | None = None
        self._held: list[tuple[Callable[..., bytes], tuple[Any, ...]]] = []  # handed over, not yet packed
        self._buffer = bytearray()
        self._offset = 0  # bytes of _buffer already in the pipe
        self._closed = False
        self.outputs = self._await_outputs() if extra else ""
        self._send(("meta", {"clock": clock_metadata(), **(metadata or {})}))
        self.commit()

    def _await_outputs(self, timeout_s: float = 30.0) -> str:
        """The recorder process says on its first line whether its live outputs are up."""
        assert self._proc.stdout is not None
        ready, _, _ = select.select([self._proc.stdout], [], [], timeout_s)
        line = self._proc.stdout.readline().decode(errors="replace").strip() if ready else ""
        if not line.startswith("ready"):
            self._proc.kill()
            self._proc.wait(10)
            self._closed = True
            raise OutputsUnavailable(line.removeprefix("error ") or f"recorder outputs not up within {timeout_s:g} s")
        return line.removeprefix("ready").strip()
    @property
    def backlog_bytes(self) -> int:
        return len(self._buffer) - self._offset

    def _send(self, obj: object) -> None:
        self._hold(pipe_records.pickled, obj)

    def _hold(self, pack: Callable[..., bytes], *args: Any) -> None:
        """Keep a record to pack at the next commit, in order: the loop commits once it has
        sent its state, so packing runs while the autopilot computes, off the loop's path."""
        self._held.append((pack, args))
        if len(self._held) >= self.AUTO_COMMIT_RECORDS:
            self.commit()

    def _pack_held(self) -> None:
        held, self._held = self._held, []
        for pack, args in held:
            self._queue(pack(*args))

    def _queue(self, data: bytes) -> None:
        if self.failed is not None:
            return
        if self.backlog_bytes + len(data) > self.max_backlog_bytes:
            self.dropped += 1
            return
        self._buffer += FRAME.pack(len(data))
        self._buffer += data
        self.written += 1
        if self.backlog_bytes > self.AUTO_COMMIT_BYTES:
            self.commit()

    def commit(self) -> None:
        """Pack the records held since the last commit and hand the pipe what it takes now,
        without waiting."""
        if self._held:
            self._pack_held()
        if self._offset >= len(self._buffer) or self.failed is not None:
            return
        try:
            with memoryview(self._buffer) as view:
                n = os.write(self._fd, view[self._offset:])
        except BlockingIOError:
            n = 0
        except (BrokenPipeError, OSError) as exc:
            status = self._proc.poll()
            self.failed = (f"recorder process for {self.path} exited (status {status})" if status is not None
                           else f"cannot write to the recorder: {exc}")
            self._buffer.clear()
            self._offset = 0
            return
        self._offset += n
        self.backlog_max_bytes = max(self.backlog_max_bytes, len(self._buffer) - self._offset)
        if self._offset >= len(self._buffer):
            self._buffer.clear()
            self._offset = 0
            if self.dropped > self._dropped_reported:  # the backlog drained: say what it cost
                lost, self._dropped_reported = self.dropped - self._dropped_reported, self.dropped
                self.event(time.monotonic_ns(), "recorder_overflow", detail=f"{lost} records dropped")
        elif self._offset > COMPACT_BYTES and 2 * self._offset >= len(self._buffer):
            # Only once the written part is at least half: each compaction then moves no more
            # than was written since the last, where compacting every MiB moved the whole backlog
            # (tens of MiB, milliseconds in the loop) each time a starved recorder took one.
            del self._buffer[:self._offset]
            self._offset = 0

    def tap(self, record: WireRecord) -> None:
        self._hold(pipe_records.encode_wire, record)

    def event(self, time_ns: int, kind: str, **fields: Any) -> None:
        self._send(("j", EVENT_TOPIC, time_ns, {"kind": kind, **fields}))

    def step(self, time_ns: int, values: StepRecord) -> None:
        """What the plant applied this period."""
        self._hold(pipe_records.encode_step, time_ns, values)

    def true_state(self, time_ns: int, data: dict[str, Any]) -> None:
        self._send(("j", TRUE_STATE_TOPIC, time_ns, data))

    def injection(self, time_ns: int, seq: int, injection_rad: tuple[float, float, float]) -> None:
        self._send(("j", INJECTION_TOPIC, time_ns, {"seq": seq, "injection_rad": list(injection_rad)}))

    def close(self, timeout_s: float = 120.0) -> None:
        """Hand over the backlog and wait for the summary and indexes to be written.

        Never raises and never waits past timeout_s: a recorder that fails or hangs
        leaves `failed` set (and is killed, its file readable to its last chunk).
        """
        if self._closed:
            return
        self._closed = True
        deadline = time.monotonic() + timeout_s
        self.commit()  # packs what is held (a drained backlog may hold its overflow event)
        while (self.backlog_bytes or self._held) and self.failed is None:
            left = deadline - time.monotonic()
            if left <= 0:
                self.failed = f"recorder did not take the last {self.backlog_bytes} bytes within {timeout_s:g} s"
                break
            if self.backlog_bytes:
                select.select([], [self._fd], [], min(left, 0.5))
            self.commit()
        with contextlib.suppress(OSError):
            self._pipe.close()
        self._proc.stdin = None  # closed above; communicate() must not flush it
        try:
            out, _ = self._proc.communicate(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            self._proc.kill()
            out, _ = self._proc.communicate()
            self.failed = self.failed or f"recorder did not finish {self.path} within {timeout_s:g} s: killed"
        if self._proc.returncode != 0:
            self.failed = self.failed or f"recorder for {self.path} failed (status {self._proc.returncode})"
        elif self.failed is None:
            # Its last line: the messages it wrote and the CPU time it used.
            words = (out or b"").decode().split()
            if len(words) >= 2:
                self.written, self.cpu_s = int(words[-2]), float(words[-1])

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class McapSink:
    """The recorder process's end: records in, MCAP out."""

    def __init__(self, path: Path, flush_interval_s: float, live: Any = None, gcs: Any = None) -> None:
        self.live = live  # logs.live.LiveView, or None
        self.gcs = gcs  # protocols.gcs_stream.GcsStream, or None
        self._file = path.open("wb")
        self._writer = Writer(self._file, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD,
                              index_types=INDEX_TYPES)
        self._writer.start(profile=PROFILE, library="launch-hil recorder")
        self._channels: dict[tuple[str, str], int] = {}
        self._schemas: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self._fields = {name: list(schema["properties"]) for name, schema in MESSAGE_SCHEMAS.items()}
        self.flush_interval_s = flush_interval_s
        self.messages = 0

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
        self.messages += 1

    def wire(self, record: WireRecord) -> None:
        """Write a wire record directly, in-process (offline runs, generated recordings)."""
        self.handle(pipe_records.wire_tuple(record))

    def handle(self, rec: tuple[Any, ...]) -> None:
        kind = rec[0]
        if kind == "w":
            _, direction, time_ns, transport, units, items = rec
            raw_cid = self._channel(raw_topic(direction), RAW_ENCODING.get(transport, transport))
            for unit in units:
                self._add(raw_cid, time_ns, unit)
            for item in items:
                if item[0] == "r":
                    self.json(EVENT_TOPIC, time_ns, {"kind": "rejected", "reason": item[1], "detail": item[2],
                                                   "direction": direction, "raw_hex": units[0].hex() if units else ""})
                else:
                    name, values = item[1], item[2]
                    topic = decoded_topic(direction, name)
                    cid = self._channel(topic, "json", name, MESSAGE_SCHEMAS[name])
                    doc = dict(zip(self._fields[name], values))
                    data = json_codec.dumps(doc)
                    self._add(cid, time_ns, data)
                    if self.live is not None:
                        self.live.publish(topic, name, MESSAGE_SCHEMAS[name], data, time_ns)
                    if self.gcs is not None and name == "VehicleState" and direction == "tx":
                        self.gcs.on_state(*values[1:8])
        elif kind == "s":
            doc = step_document(rec[2])
            self.json(STEP_TOPIC, rec[1], doc, step_nones(doc))
        elif kind == "j":
            self.json(rec[1], rec[2], rec[3])
        elif kind == "meta":
            for name, data in rec[1].items():
                self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})
            self.flush()

    def json(self, topic: str, time_ns: int, data: dict[str, Any], nones: int | None = None) -> None:
        """nones: as json_codec.dumps takes it."""
        if topic == EVENT_TOPIC:
            schema, name = EVENT_SCHEMA, "Event"
        elif topic == TRUE_STATE_TOPIC:
            schema, name = MESSAGE_SCHEMAS["VehicleState"], "VehicleState"
        elif topic == INJECTION_TOPIC:
            schema, name = INJECTION_SCHEMA, "Injection"
        else:
            schema, name = STEP_SCHEMA, "PlantStep"
        cid = self._channel(topic, "json", name, schema)
        raw = json_codec.dumps(data, nones)
        self._add(cid, time_ns, raw)
        if self.live is not None:
            self.live.publish(topic, name, schema, raw, time_ns)
        if self.gcs is not None and topic == EVENT_TOPIC and data.get("kind") != "rejected":
            self.gcs.on_event(str(data.get("kind")), str(data.get("detail", "")))

    def flush(self) -> None:
        self._writer.flush()
        self._file.flush()
        os.fsync(self._file.fileno())
        _release_free_heap()

    def finish(self) -> None:
        if self.gcs is not None:
            self._writer.add_metadata("gcs", {k: str(v) for k, v in self.gcs.counters().items()})
        if self.live is not None:
            self._writer.add_metadata("live", {"published": str(self.live.published)})
        self._writer.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()


BATCH_S = 0.01  # wake at most 100 times a second: each wake-up takes a core from the loop
RECORDER_NICE = 10


def serve(path: Path, flush_interval_s: float, stream: IO[bytes], live: Any = None, gcs: Any = None) -> int:
    """Recorder process main loop: until the pipe closes (clean stop or a dead loop)."""
    import signal

    # The loop process owns the run; a Ctrl-C to the process group must not cut the file.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    sink = McapSink(path, flush_interval_s, live, gcs)
    slow_s = float(os.environ.get(SLOW_ENV, "0") or 0)
    next_flush = time.monotonic() + flush_interval_s
    fd = stream.fileno()
    pending = bytearray()
    eof = False
    # With a ground-station link, wake at least every 0.1 s for its heartbeat and input.
    wake_s = 0.1 if gcs is not None else None
    while not eof:
        wait = max(0.0, next_flush - time.monotonic())
        ready, _, _ = select.select([fd], [], [], wait if wake_s is None else min(wait, wake_s))
        if gcs is not None:
            gcs.poll()
        if ready:
            time.sleep(BATCH_S + slow_s)
            chunk = os.read(fd, PIPE_BYTES if not slow_s else 64 * 1024)
            eof = not chunk
            pending += chunk
            pos = 0
            while len(pending) - pos >= FRAME.size:
                (n,) = FRAME.unpack_from(pending, pos)
                if len(pending) - pos - FRAME.size < n:
                    break
                sink.handle(pipe_records.decode(pending[pos + FRAME.size: pos + FRAME.size + n]))
                pos += FRAME.size + n
            del pending[:pos]  # a partial record left at EOF is from a loop that died mid-write
        if time.monotonic() >= next_flush:
            sink.flush()
            next_flush = time.monotonic() + flush_interval_s
    sink.finish()
    return sink.messages


def main() -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m logs.recorder")
    p.add_argument("path", type=Path)
    p.add_argument("flush_interval_s", type=float)
    p.add_argument("--live", metavar="[HOST:]PORT")
    p.add_argument("--gcs", metavar="URL")
    p.add_argument("--gcs-rate-hz", type=float, default=25.0)
    p.add_argument("--sched-fifo", type=int)
    p.add_argument("--cpu", type=int)
    args = p.parse_args()
    if not args.sched_fifo:
        # Under default scheduling the loop's processes should win every contest for a core:
        # the recorder batches, and a few milliseconds' delay costs it nothing.
        with contextlib.suppress(OSError):
            os.nice(RECORDER_NICE)
    if args.sched_fifo or args.cpu is not None:
        from rig_support.process_tuning import tune_process

        for note in tune_process(args.sched_fifo, args.cpu, False):
            print(f"recorder: {note}", file=sys.stderr)
    live = gcs = None
    if args.live or args.gcs:
        try:
            if args.live:
                from logs.live import LiveView, parse_endpoint

                live = LiveView(*parse_endpoint(args.live))
            if args.gcs:
                from protocols.gcs_stream import GcsStream

                gcs = GcsStream(args.gcs, args.gcs_rate_hz)
        except (RuntimeError, ValueError) as exc:
            print(f"error {exc}", flush=True)
            return 2
        print(f"ready {'' if live is None else f'ws://{live.host}:{live.port}'}", flush=True)
    cpu_start_s = time.process_time()  # after the imports: what recording the run costs
    try:
        count = serve(args.path, args.flush_interval_s, sys.stdin.buffer, live, gcs)
    finally:
        if live is not None:
            live.close()
        if gcs is not None:
            gcs.close()
    try:
        # The loop process reports both: the count it says, and the CPU the recording took from
        # the machine's cores beside the loop (in lockstep the recorder competes with both ends).
        print(count, f"{time.process_time() - cpu_start_s:.6f}", flush=True)
    except BrokenPipeError:
        # The loop process is gone (killed): the file is finished all the same, and nobody is
        # left to tell. Point stdout at /dev/null so the interpreter's exit flush raises nothing.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0


if __name__ == "__main__":
    sys.exit(main())
