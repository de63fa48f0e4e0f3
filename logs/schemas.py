"""JSON Schemas of the decoded channels, derived from the message dataclasses.

Foxglove (and any JSON Schema reader) can then plot every field of every channel.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from collections.abc import Sequence
from enum import IntEnum
from typing import Any, NamedTuple

from protocols.messages import MESSAGE_TYPES

_JSON_TYPES = {int: "integer", float: "number", bool: "boolean", str: "string"}


def _field_schema(tp: Any) -> dict[str, Any]:
    if isinstance(tp, type) and issubclass(tp, IntEnum):
        return {"type": "integer", "enum": [int(v) for v in tp],
                "description": ", ".join(f"{int(v)} {v.name}" for v in tp)}
    if tp in _JSON_TYPES:
        return {"type": _JSON_TYPES[tp]}
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    if args:
        out = _field_schema(args[0])
        if len(args) < len(typing.get_args(tp)):
            out = {**out, "type": [out["type"], "null"]}
        return out
    return {}


def dataclass_schema(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    props = {f.name: _field_schema(hints[f.name]) for f in dataclasses.fields(cls)}
    return {"title": cls.__name__, "type": "object", "properties": props, "required": list(props)}


MESSAGE_SCHEMAS: dict[str, dict[str, Any]] = {cls.__name__: dataclass_schema(cls) for cls in MESSAGE_TYPES}

EVENT_SCHEMA: dict[str, Any] = {
    "title": "Event",
    "type": "object",
    "properties": {
        "kind": {"type": "string",
                 "description": "e.g. rejected, watchdog_stale, late_command, failsafe_engaged, run_end"},
        "detail": {"type": "string"},
        "seq": {"type": ["integer", "null"], "description": "plant step the event belongs to, if any"},
        "reason": {"type": ["string", "null"]},
        "direction": {"type": ["string", "null"]},
    },
    "required": ["kind"],
}

STEP_SCHEMA: dict[str, Any] = {
    "title": "PlantStep",
    "type": "object",
    "properties": {
        "seq": {"type": "integer"},
        "sim_time_us": {"type": "integer"},
        "applied_rad": {"type": "array", "items": {"type": "number"},
                        "description": "delta_theta, delta_psi, delta_phi achieved at the end of the period "
                                       "(after failsafe, servo and limits)"},
        "commanded_rad": {"type": "array", "items": {"type": "number"},
                          "description": "the command the plant was given for the period (before the actuator)"},
        "rate_limited": {"type": "array", "items": {"type": "boolean"},
                         "description": "per channel: the servo's rate limit acted during the period"},
        "position_limited": {"type": "array", "items": {"type": "boolean"},
                             "description": "per channel: the position limit (swing limit) acted during the period"},
        "command_seq": {"type": ["integer", "null"], "description": "seq of the state the applied command answered"},
        "failsafe": {"type": "boolean"},
        "saturated": {"type": "boolean", "description": "any channel saturated, or a command flagged clipped"},
        "saturated_channels": {"type": "array", "items": {"type": "boolean"},
                               "description": "per channel: at the position limit, or commanded within one "
                                              "received step (CAN: the DBC's) of full scale"},
        "late_ns": {"type": ["integer", "null"], "description": "realtime: step time minus its deadline"},
        "actuations": {"type": "array", "description": "every command that took effect in the period: "
                       "[offset into the period (ns), seq of the state it answers (null: failsafe), actuation "
                       "delay from that state's sampling instant (ns, null: failsafe)]",
                       "items": {"type": "array", "items": {"type": ["integer", "null"]}}},
    },
    "required": ["seq", "sim_time_us", "applied_rad", "failsafe", "saturated"],
}


def schema_bytes(schema: dict[str, Any]) -> bytes:
    return json.dumps(schema, separators=(",", ":")).encode()


# A loop-break injection (hil margins --measure): what the plant added to the command it applied.
INJECTION_SCHEMA: dict[str, Any] = {
    "title": "Injection",
    "type": "object",
    "properties": {
        "seq": {"type": "integer", "description": "plant step (period) the injection was added in"},
        "injection_rad": {"type": "array", "items": {"type": "number"},
                          "description": "added to delta_theta, delta_psi, delta_phi before the actuator"},
    },
    "required": ["seq", "injection_rad"],
}

def true_state_document(seq: int, sim_time_us: int, state: tuple[float, ...] | list[float]) -> dict[str, Any]:
    """A /plant/true_state document: the VehicleState schema's fields for state (phi, psi,
    theta, w_x, w_y, w_z) of sample seq."""
    return dict(zip(MESSAGE_SCHEMAS["VehicleState"]["properties"], (seq, sim_time_us, *map(float, state), 0)))


class StepRecord(NamedTuple):
    """What the plant applied in one period: a /plant/step document's fields. A tuple crosses
    the pipe (logs/pipe_records.py packs it), and the recorder process builds the document."""

    seq: int
    sim_time_us: int
    applied_rad: Sequence[float]  # achieved deflections (theta, psi, phi)
    commanded_rad: Sequence[float]
    command_seq: int | None  # the state the command in effect answers (None: none yet)
    failsafe: bool
    saturated: bool
    rate_limited: Sequence[bool]
    position_limited: Sequence[bool]
    late_ns: int | None  # realtime: lateness of the step against its deadline
    actuations: Sequence[tuple[int, int | None, int | None]]  # logs.schemas.actuation entries
    saturated_channels: Sequence[bool]


STEP_FIELDS = StepRecord._fields


def step_document(values: tuple[Any, ...]) -> dict[str, Any]:
    """A /plant/step document from a StepRecord (or its plain tuple; sequences become lists)."""
    doc = dict(zip(STEP_FIELDS, values))
    for name in ("applied_rad", "commanded_rad", "rate_limited", "position_limited", "saturated_channels"):
        doc[name] = list(doc.get(name, (False, False, False)))
    doc["actuations"] = [list(a) for a in doc.get("actuations", ())]
    return doc


def step_nones(doc: dict[str, Any]) -> int:
    """How many of a /plant/step document's values are None, where a step has them: no command
    yet, no lateness (lockstep), an actuation with no state (json_codec.dumps counts its nulls)."""
    # A missing key is no None (counting one would let a NaN's null pass for it).
    return ((doc.get("command_seq", 0) is None) + (doc.get("late_ns", 0) is None)
            + sum(v is None for a in doc.get("actuations", ()) for v in a))


def actuation(seq: int, period_ns: int, offset_ns: int, state_seq: int | None) -> tuple[int, int | None, int | None]:
    """One entry of a step's `actuations`: the command answering `state_seq` took effect
    `offset_ns` into period `seq`; its actuation delay counts from that state's sampling instant."""
    return (offset_ns, state_seq, None if state_seq is None else (seq - state_seq) * period_ns + offset_ns)
