"""The records the loop hands the recorder process, as bytes on the pipe.

Each record is the tuple `McapSink.handle` takes. The loop-rate kinds (a state sent, a
command received, the plant's step) travel packed with `struct`, which costs the loop
about a third of pickling the same tuple; everything else, and any record whose values do
not fit the packed layout, is pickled. A pickle starts with its PROTO opcode (0x80), which
no packed kind uses, so the first byte tells them apart.

Packed wire record: kind, direction, transport, unit count, time_ns, the message's fields,
then each unit as a 2-byte length and its bytes. Packed step: kind, time_ns, the
logs.schemas.StepRecord values, with None and the boolean triples folded into flag bits,
then the actuation count and each actuation as three int64 (None as the minimum int64).
"""

from __future__ import annotations

import operator
import pickle
import struct
from typing import Any

from protocols.link import Rejection, WireRecord
from protocols.messages import MESSAGE_TYPES, SwingCommand, VehicleState

_PICKLE = 0x80
_DIRECTIONS = ("tx", "rx")
_TRANSPORTS = ("mavlink", "can", "memory")
_WIRE_HEADER = struct.Struct("<BBBBq")
_UNIT_LEN = struct.Struct("<H")
# Per packed message kind: its type and the layout of its fields (VehicleState.__slots__ /
# SwingCommand.__slots__ in order).
_MESSAGE_LAYOUTS: dict[int, tuple[type, struct.Struct]] = {
    ord("S"): (VehicleState, struct.Struct("<qq6dq")),
    ord("C"): (SwingCommand, struct.Struct("<qq3dqq")),
}
_FIELD_GETTERS = {cls: operator.attrgetter(*cls.__slots__) for cls in MESSAGE_TYPES}
_KIND_OF_TYPE = {cls: (kind, layout, _FIELD_GETTERS[cls]) for kind, (cls, layout) in _MESSAGE_LAYOUTS.items()}
_STEP = ord("P")
_STEP_LAYOUT = struct.Struct("<Bqqq6dqHqB")  # kind, time_ns, seq, sim_time_us, applied, commanded, command_seq,
#                                               flags, late_ns, actuation count
_ACTUATION = struct.Struct("<qqq")  # offset_ns, state_seq, delay_ns
_NONE = -(2**63)
_FAILSAFE, _SATURATED, _HAS_COMMAND, _HAS_LATE = 1, 2, 4, 8
_RATE_SHIFT, _POSITION_SHIFT, _SATURATED_SHIFT = 4, 7, 10


def _items(record: WireRecord) -> tuple[tuple[Any, ...], ...]:
    out = []
    for item in record.decoded:
        getter = _FIELD_GETTERS.get(type(item))
        if getter is not None:
            out.append(("m", type(item).__name__, getter(item)))
        elif isinstance(item, Rejection):
            out.append(("r", item.reason, item.detail[:500]))
    return tuple(out)


def wire_tuple(record: WireRecord) -> tuple[Any, ...]:
    """The tuple form of a wire record (what `McapSink.handle` takes)."""
    return ("w", record.direction, record.time_ns, record.transport, record.units, _items(record))


def pickled(obj: object) -> bytes:
    return pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)


def encode_wire(record: WireRecord) -> bytes:
    decoded = record.decoded
    if len(decoded) == 1:
        packed = _KIND_OF_TYPE.get(type(decoded[0]))
        if packed is not None and record.transport in _TRANSPORTS and len(record.units) < 256:
            kind, layout, fields = packed
            try:
                parts = [_WIRE_HEADER.pack(kind, _DIRECTIONS.index(record.direction),
                                           _TRANSPORTS.index(record.transport), len(record.units), record.time_ns),
                         layout.pack(*fields(decoded[0]))]
                for unit in record.units:
                    parts.append(_UNIT_LEN.pack(len(unit)))
                    parts.append(unit)
                return b"".join(parts)
            except (struct.error, ValueError, TypeError):
                pass  # a value outside the layout (a test's odd type): pickled below, never lost
    return pickled(wire_tuple(record))


def encode_step(time_ns: int, values: tuple[Any, ...]) -> bytes:
    (seq, sim_time_us, applied, commanded, command_seq, failsafe, saturated, rate, position, late_ns, acts,
     channels) = values
    flags = ((_FAILSAFE if failsafe else 0) | (_SATURATED if saturated else 0)
             | (_HAS_COMMAND if command_seq is not None else 0) | (_HAS_LATE if late_ns is not None else 0))
    try:
        for i in range(3):
            flags |= (bool(rate[i]) << (_RATE_SHIFT + i)) | (bool(position[i]) << (_POSITION_SHIFT + i)) \
                | (bool(channels[i]) << (_SATURATED_SHIFT + i))
        head = _STEP_LAYOUT.pack(_STEP, time_ns, seq, sim_time_us, *applied, *commanded,
                                 0 if command_seq is None else command_seq, flags, 0 if late_ns is None else late_ns,
                                 len(acts))
        if not acts:
            return head
        return head + b"".join(_ACTUATION.pack(*(_NONE if v is None else _not_none(v) for v in a)) for a in acts)
    except (struct.error, IndexError, TypeError, ValueError):
        return pickled(("s", time_ns, values))


def _not_none(value: int) -> int:
    if value == _NONE:  # the packed form's None: such a step is pickled instead
        raise ValueError(value)
    return value


def decode(payload: bytes | bytearray | memoryview) -> tuple[Any, ...]:
    """The record tuple of one pipe record."""
    kind = payload[0]
    if kind == _PICKLE:
        return pickle.loads(payload)
    if kind == _STEP:
        (_, time_ns, seq, t_us, a0, a1, a2, c0, c1, c2, command_seq, flags, late_ns,
         n_acts) = _STEP_LAYOUT.unpack_from(payload)
        rate = [bool(flags >> (_RATE_SHIFT + i) & 1) for i in range(3)]
        position = [bool(flags >> (_POSITION_SHIFT + i) & 1) for i in range(3)]
        channels = [bool(flags >> (_SATURATED_SHIFT + i) & 1) for i in range(3)]
        acts = tuple(tuple(None if v == _NONE else v for v in
                           _ACTUATION.unpack_from(payload, _STEP_LAYOUT.size + i * _ACTUATION.size))
                     for i in range(n_acts))
        return ("s", time_ns, (seq, t_us, (a0, a1, a2), (c0, c1, c2),
                               command_seq if flags & _HAS_COMMAND else None, bool(flags & _FAILSAFE),
                               bool(flags & _SATURATED), rate, position, late_ns if flags & _HAS_LATE else None,
                               acts, channels))
    cls, layout = _MESSAGE_LAYOUTS[kind]
    _, direction, transport, n_units, time_ns = _WIRE_HEADER.unpack_from(payload)
    values = layout.unpack_from(payload, _WIRE_HEADER.size)
    pos = _WIRE_HEADER.size + layout.size
    units = []
    for _ in range(n_units):
        (n,) = _UNIT_LEN.unpack_from(payload, pos)
        pos += _UNIT_LEN.size
        units.append(bytes(payload[pos:pos + n]))
        pos += n
    return ("w", _DIRECTIONS[direction], time_ns, _TRANSPORTS[transport], tuple(units),
            (("m", cls.__name__, values),))
