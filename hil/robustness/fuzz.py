"""`hil fuzz [--units N] [--json]`: every decoder against N mutated units, counting outcomes.

Units are built from valid ones by mutation (bit flips, truncation, extension, splicing,
random bytes) and by re-encoding with field values at and beyond their limits (NaN, inf,
full scale and just past it, out-of-enum modes) with a valid checksum, so the checks
behind the checksum are reached too. Each unit goes through the decoder and the value
checks a received message passes (protocols/validate.py), exactly as on receive but
without the link's safety net: an exception that escapes here is a bug (must be 0).
"""

from __future__ import annotations

import json
import math
import random
import time
from collections import Counter
from collections.abc import Callable, Iterator
from typing import Any

from protocols.can_codec import CanCodec, pack_frame, unpack_frame
from protocols.e2e import frame_crc
from protocols.link import Ignored, Rejection
from protocols.mavlink_codec import MavlinkCodec
from protocols.memory import decode_json, encode_json
from protocols.messages import (
    Counters,
    Guidance,
    Health,
    Heartbeat,
    Mode,
    Node,
    PlantAnnouncement,
    SwingCommand,
    VehicleState,
)
from protocols.validate import rejection_reason

FULL_SCALE_RAD = 0.2
EXTREMES = (0.0, -0.0, 1.0, -1.0, 1.0000001, -1.0000001, FULL_SCALE_RAD, math.pi, 2 * math.pi + 1e-9, 1e3, 1e300,
            -1e300, math.inf, -math.inf, math.nan)
# What a float32 field can hold: its largest finite values instead of 1e300.
F32_EXTREMES = (*(x for x in EXTREMES if not math.isfinite(x) or abs(x) < 3.4e38), 3.4e38, -3.4e38)
INT_EXTREMES = (0, -1, 1, 255, 256, 65535, 2**31 - 1, 2**32, 2**63 - 1, -(2**63))


def _sample_messages(k: int) -> list[Any]:
    return [VehicleState(k, k * 1000, 0.1, -0.2, 0.3, 1.0, -2.0, 3.0), SwingCommand(k, k * 1000, 0.1, -0.05, 0.2, 7),
            Guidance(1.0, 0.5, -0.5), Heartbeat(Node.PLANT, Mode.RUNNING, Health.OK),
            Heartbeat(Node.AUTOPILOT, Mode.WAITING, Health.DEGRADED), PlantAnnouncement(FULL_SCALE_RAD, 1000.0),
            Counters(Node.PLANT, 5, 6, 7)]


def _byte_mutation(rng: random.Random, unit: bytes, others: list[bytes]) -> bytes:
    kind = rng.randrange(6)
    b = bytearray(unit)
    if kind == 0 and b:  # flip one to three bits
        for _ in range(rng.randint(1, 3)):
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
        return bytes(b)
    if kind == 1:
        return bytes(b[:rng.randrange(len(b) + 1)])
    if kind == 2:
        return bytes(b) + rng.randbytes(rng.randint(1, 64))
    if kind == 3:
        other = rng.choice(others)
        return bytes(b[:rng.randrange(len(b) + 1)]) + other[rng.randrange(len(other) + 1):]
    if kind == 4:
        return rng.randbytes(rng.randint(0, 300))
    return bytes(b) * rng.randint(2, 3)  # repeated units in one read


class _Tally:
    def __init__(self) -> None:
        self.units = 0
        self.accepted = 0
        self.ignored = 0
        self.rejected: Counter[str] = Counter()
        self.escaped: Counter[str] = Counter()

    def judge(self, decode: Callable[[bytes], list[Any]], unit: Any, limit: float | None = None) -> None:
        self.units += 1
        try:
            items = decode(unit)
            for item in items:
                if isinstance(item, Rejection):
                    self.rejected[item.reason] += 1
                elif isinstance(item, Ignored):
                    self.ignored += 1
                else:
                    reason = rejection_reason(item, limit)
                    if reason is None:
                        self.accepted += 1
                    else:
                        self.rejected[reason] += 1
        except Exception as exc:  # the point of the exercise: count what gets out
            self.escaped[f"{type(exc).__name__}: {str(exc)[:80]}"] += 1

    def as_dict(self, seconds: float) -> dict[str, Any]:
        return {"units": self.units, "accepted": self.accepted, "ignored": self.ignored,
                "rejected": dict(self.rejected.most_common()), "rejected_total": sum(self.rejected.values()),
                "exceptions": sum(self.escaped.values()), "exception_kinds": dict(self.escaped),
                "seconds": seconds}


# -- MAVLink --------------------------------------------------------------------------------
def _mavlink_units(rng: random.Random, n: int) -> Iterator[bytes]:
    from pymavlink.dialects.v20 import common as m

    plant, ap = MavlinkCodec(Node.PLANT, attitude_every=1), MavlinkCodec(Node.AUTOPILOT)
    for c in (plant, ap):
        c.swing_full_scale_rad, c.rate_hz = FULL_SCALE_RAD, 1000.0

    def fresh(k: int) -> list[bytes]:  # encoded now: each sender's sequence advances
        return [u for msg in _sample_messages(k)
                for u in (ap if isinstance(msg, SwingCommand) or getattr(msg, "node", None) is Node.AUTOPILOT
                          else plant).encode(msg)]

    mav = m.MAVLink(None, srcSystem=2, srcComponent=1)
    for i in range(n):
        mav.seq = i % 256
        if rng.random() < 0.35:  # valid checksum, values at and beyond their limits
            x = rng.choice(F32_EXTREMES)
            pick = rng.randrange(5)
            if pick == 0:
                controls = [rng.choice(F32_EXTREMES) for _ in range(3)] + [0.0] * 12 + [rng.choice(F32_EXTREMES)]
                msg = m.MAVLink_hil_actuator_controls_message(rng.choice(INT_EXTREMES) % 2**64, controls, 0, 0)
            elif pick == 1:
                q = [rng.choice(F32_EXTREMES) for _ in range(4)]
                msg = m.MAVLink_hil_state_quaternion_message(i * 1000, q, x, x, x, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
            elif pick == 2:
                msg = m.MAVLink_set_attitude_target_message(0, 1, 1, 0, [x, x, 0.0, 1.0], 0, 0, 0, 0)
            elif pick == 3:
                msg = m.MAVLink_heartbeat_message(rng.randrange(256), 0, 0, rng.choice(INT_EXTREMES) % 2**32,
                                                  rng.randrange(256), 3)
            else:
                msg = m.MAVLink_debug_vect_message(b"HIL_CFG", 0, x, rng.choice(F32_EXTREMES), 0)
            yield bytes(msg.pack(mav))
        else:
            seeds = fresh(i)
            unit = rng.choice(seeds)
            yield unit if rng.random() < 0.3 else _byte_mutation(rng, unit, seeds)


def fuzz_mavlink(n: int, seed: int) -> _Tally:
    tally = _Tally()
    plant, ap = MavlinkCodec(Node.PLANT), MavlinkCodec(Node.AUTOPILOT)
    for c in (plant, ap):
        c.swing_full_scale_rad, c.rate_hz = FULL_SCALE_RAD, 1000.0
    rng = random.Random(seed)
    for i, unit in enumerate(_mavlink_units(rng, n)):
        codec = plant if i % 2 else ap
        tally.judge(codec.decode_datagram if rng.random() < 0.8 else codec.decode_stream, unit, FULL_SCALE_RAD)
    return tally


# -- CAN --------------------------------------------------------------------------------------
class _CanSenders:
    """A plant and an autopilot encoder whose alive counters advance as a live bus's do."""

    def __init__(self) -> None:
        self.plant, self.ap = CanCodec(Node.PLANT), CanCodec(Node.AUTOPILOT)
        for c in (self.plant, self.ap):
            c.swing_full_scale_rad, c.rate_hz = FULL_SCALE_RAD, 1000.0

    def samples(self, k: int) -> list[list[bytes]]:
        return [self.plant.encode(VehicleState(k, k * 1000, 0.1, -0.2, 0.3, 1.0, -2.0, 3.0)),
                self.ap.encode(SwingCommand(k, k * 1000, 0.1, -0.05, 0.2, 7))]

    def singles(self) -> list[bytes]:
        out = [u for msg in (Guidance(1.0, 0.5, -0.5), Heartbeat(Node.PLANT, Mode.RUNNING, Health.OK),
                             Counters(Node.PLANT, 5, 6, 7)) for u in self.plant.encode(msg)]
        return out + [u for msg in (Heartbeat(Node.AUTOPILOT, Mode.RUNNING, Health.OK),
                                    Counters(Node.AUTOPILOT, 1, 2, 3)) for u in self.ap.encode(msg)]


def _with_crc(raw: bytes) -> bytes:
    can_id, length, data = unpack_frame(raw)
    if length < 1 or len(data) < 8:
        return raw
    d = bytearray(data)
    d[0] = frame_crc(can_id & 0x7FF, bytes(d))
    return pack_frame(can_id, bytes(d))


def _can_frame_mutation(rng: random.Random, unit: bytes, seeds: list[bytes]) -> bytes:
    if len(unit) == 16 and rng.random() < 0.4:  # a well-formed frame, CRC right, raw signal values anywhere
        can_id, _, data = unpack_frame(unit)
        d = bytearray(data.ljust(8, b"\0"))
        for _ in range(rng.randint(1, 4)):
            d[rng.randrange(1, 8)] = rng.randrange(256)
        can_id = can_id if rng.random() < 0.8 else rng.choice((can_id | 0x80000000, can_id | 0x40000000,
                                                                can_id | 0x20000000, rng.randrange(0x800)))
        return _with_crc(pack_frame(can_id, bytes(d) if rng.random() < 0.9 else bytes(d[:rng.randrange(9)])))
    return _byte_mutation(rng, unit, seeds)


def fuzz_can_frames(n: int, seed: int) -> _Tally:
    tally = _Tally()
    rng = random.Random(seed)
    decoders = [CanCodec(Node.PLANT), CanCodec(Node.AUTOPILOT), CanCodec(None)]
    for c in decoders:
        c.swing_full_scale_rad, c.rate_hz = FULL_SCALE_RAD, 1000.0
    senders = _CanSenders()
    for i in range(n):
        fresh = senders.singles() + [u for sample in senders.samples(i) for u in sample]
        unit = rng.choice(fresh)
        if rng.random() < 0.7:
            unit = _can_frame_mutation(rng, unit, fresh)
        tally.judge(decoders[i % 3].decode, unit, FULL_SCALE_RAD)
    return tally


def fuzz_can_samples(n: int, seed: int) -> _Tally:
    """Multi-frame samples: frames of one state or command dropped, repeated, reordered,
    mixed with another sample's, or corrupted; each sample sequence is one unit."""
    tally = _Tally()
    rng = random.Random(seed)
    plant, ap = CanCodec(Node.PLANT), CanCodec(Node.AUTOPILOT)
    for c in (plant, ap):
        c.swing_full_scale_rad, c.rate_hz = FULL_SCALE_RAD, 1000.0
    senders = _CanSenders()
    for i in range(n):
        samples = senders.samples(i)
        which = rng.randrange(2)
        frames = list(samples[which])
        kind = rng.randrange(6)
        if kind == 0:
            frames.pop(rng.randrange(len(frames)))
        elif kind == 1:
            frames.insert(rng.randrange(len(frames) + 1), rng.choice(frames))
        elif kind == 2:
            rng.shuffle(frames)
        elif kind == 3:
            frames[rng.randrange(len(frames))] = rng.choice(senders.samples(i + rng.randint(1, 300))[which])
        elif kind == 4:
            j = rng.randrange(len(frames))
            frames[j] = _can_frame_mutation(rng, frames[j], frames)
        decoder = ap if which == 0 else plant  # kind 5: the sample as sent

        def decode(units: list[bytes], decoder: CanCodec = decoder) -> list[Any]:
            return [item for u in units for item in decoder.decode(u)]

        tally.judge(decode, frames, FULL_SCALE_RAD)
    return tally


# -- JSON: the in-memory link and the recording reader -----------------------------------------
def _json_mutation(rng: random.Random, doc: dict[str, Any]) -> bytes:
    doc = dict(doc)
    kind = rng.randrange(6)
    keys = list(doc)
    odd = rng.choice([None, True, "x", [], {}, 1e308 * 10, -1, 2**70, 0.5, "NaN", math.nan, math.inf])
    if kind == 0:
        doc[rng.choice(keys)] = odd
    elif kind == 1:
        doc.pop(rng.choice(keys))
    elif kind == 2:
        doc[rng.choice(["extra", "type", "seq", "node"])] = odd
    elif kind == 3:
        doc[rng.choice(keys)] = rng.choice(EXTREMES + INT_EXTREMES)
    raw = json.dumps(doc, allow_nan=True).encode()
    if kind >= 4:
        raw = _byte_mutation(rng, raw, [raw])
    return raw


def fuzz_memory_json(n: int, seed: int) -> _Tally:
    tally = _Tally()
    rng = random.Random(seed)
    seeds = [json.loads(encode_json(msg)) for msg in _sample_messages(3)]
    for _ in range(n):
        tally.judge(lambda raw: [decode_json(raw)], _json_mutation(rng, rng.choice(seeds)), FULL_SCALE_RAD)
    return tally


def fuzz_recording_json(n: int, seed: int) -> _Tally:
    """The review's column reader, fed mutated state, command and step documents in batches."""
    from logs.recording import COMMAND_FIELDS, STATE_FIELDS, STEP_COLUMNS, _Columns, _StepColumns

    tally = _Tally()
    rng = random.Random(seed)
    state = dict(zip(STATE_FIELDS, (1, 1000, 0.1, 0.2, 0.3, 1.0, 2.0, 3.0, 0)))
    command = dict(zip(COMMAND_FIELDS, (1, 1000, 0.1, 0.2, 0.3, 5, 0)))
    step = {"seq": 1, "sim_time_us": 1000, "applied_rad": [0.1, 0.2, 0.3], "command_seq": 1, "failsafe": False,
            "saturated": False, "late_ns": None}
    kinds = ((_Columns(STATE_FIELDS, "tx_ns"), state), (_Columns(COMMAND_FIELDS, "rx_ns"), command),
             (_StepColumns(STEP_COLUMNS, "log_time"), step))
    batch = 500
    for start in range(0, n, batch):
        cols, doc = kinds[(start // batch) % 3]
        size = min(batch, n - start)
        before_kept, before_rejected = len(cols.times), cols.rejected

        def feed(units: list[bytes], cols: Any = cols) -> list[Any]:
            for k, u in enumerate(units):
                cols.add(u, k)
            cols.flush()
            return []

        units = [_json_mutation(rng, doc) if rng.random() < 0.5 else json.dumps(doc).encode() for _ in range(size)]
        tally.judge(feed, units)
        tally.units += size - 1  # judge counted the batch as one unit
        tally.accepted += len(cols.times) - before_kept
        rejected = cols.rejected - before_rejected
        if rejected:
            tally.rejected["malformed_document"] += rejected
    return tally


DECODERS: dict[str, Callable[[int, int], _Tally]] = {
    "mavlink": fuzz_mavlink, "can_frame": fuzz_can_frames, "can_sample": fuzz_can_samples,
    "memory_json": fuzz_memory_json, "recording_json": fuzz_recording_json,
}


def run_fuzz(units: int, seed: int = 0) -> dict[str, dict[str, Any]]:
    out = {}
    for name, fuzz in DECODERS.items():
        t0 = time.perf_counter()
        tally = fuzz(units, seed)
        out[name] = tally.as_dict(time.perf_counter() - t0)
    return out


def format_fuzz(doc: dict[str, dict[str, Any]]) -> str:
    from logs.tables import format_table

    rows = []
    for name, d in doc.items():
        top = ", ".join(f"{k} {v}" for k, v in list(d["rejected"].items())[:4])
        rows.append([name, str(d["units"]), str(d["accepted"]), str(d["ignored"]), str(d["rejected_total"]),
                     top[:70], str(d["exceptions"]), f"{d['seconds']:.1f}"])
    return format_table(["decoder", "units", "accepted", "ignored", "rejected", "top reasons", "exceptions", "s"],
                        rows)
