"""In-memory link pair for tests and single-process use; wire units are JSON documents.

Encoding to bytes (rather than passing objects) keeps the base class's raw-unit
accounting, recording and bad-input paths the same as on a real wire.
"""

from __future__ import annotations

import json
import threading
from collections import deque
from dataclasses import MISSING, asdict, fields

from protocols.link import Link, Rejection, Tap
from protocols.messages import MESSAGE_TYPES, Health, Message, Mode, Node

_TYPES = {t.__name__: t for t in MESSAGE_TYPES}
_ENUM_FIELDS = {"node": Node, "mode": Mode, "health": Health}
MAX_UNIT_BYTES = 4096
# Field types as JSON carries them: an int where the message has an int, any number
# (not a bool) where it has a float. Checked before construction, so a mistyped unit
# is a rejection here and not a TypeError later in the value checks.
_FIELD_KINDS = {t.__name__: {f.name: f.type for f in fields(t)} for t in MESSAGE_TYPES}
_REQUIRED = {t.__name__: [f.name for f in fields(t) if f.default is MISSING] for t in MESSAGE_TYPES}
_INTEGER_KINDS = {"int", *(e.__name__ for e in _ENUM_FIELDS.values())}


def _field_problem(name: str, doc: dict) -> str | None:
    kinds = _FIELD_KINDS[name]
    for key, value in doc.items():
        kind = kinds.get(key)
        if kind is None:
            return f"{name} has no field {key!r}"
        if isinstance(value, bool) or not isinstance(value, int if kind in _INTEGER_KINDS else (int, float)):
            return f"{name}.{key}: {type(value).__name__} {value!r} where {kind} is expected"
    missing = [k for k in _REQUIRED[name] if k not in doc]
    if missing:
        return f"{name} lacks {', '.join(missing)}"
    return None


def encode_json(message: Message) -> bytes:
    return json.dumps({"type": type(message).__name__, **asdict(message)}, separators=(",", ":")).encode()


def decode_json(raw: bytes) -> Message | Rejection:
    if len(raw) > MAX_UNIT_BYTES:
        return Rejection("oversized", f"{len(raw)} bytes")
    try:
        doc = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        return Rejection("malformed", str(exc))
    if not isinstance(doc, dict):
        return Rejection("malformed", "not an object")
    name = doc.pop("type", None)
    cls = _TYPES.get(name) if isinstance(name, str) else None
    if cls is None:
        return Rejection("unknown_type", repr(doc)[:80])
    problem = _field_problem(name, doc)
    if problem is not None:
        return Rejection("malformed", problem)
    try:
        for key, enum in _ENUM_FIELDS.items():
            if key in doc:
                doc[key] = enum(doc[key])
        return cls(**doc)
    except (TypeError, ValueError) as exc:
        return Rejection("malformed", str(exc))


class _Pipe:
    def __init__(self) -> None:
        self.items: deque[bytes] = deque()
        self.cond = threading.Condition()

    def put(self, raw: bytes) -> None:
        with self.cond:
            self.items.append(raw)
            self.cond.notify()

    def get(self, timeout_s: float) -> bytes | None:
        with self.cond:
            if not self.items:
                self.cond.wait(timeout_s)
            return self.items.popleft() if self.items else None


class MemoryLink(Link):
    transport = "memory"

    def __init__(self, role: Node, inbox: _Pipe, outbox: _Pipe, tap: Tap | None = None) -> None:
        super().__init__(role, tap)
        self._inbox, self._outbox = inbox, outbox

    @classmethod
    def pair(cls, tap_plant: Tap | None = None, tap_autopilot: Tap | None = None) -> tuple[MemoryLink, MemoryLink]:
        """(plant end, autopilot end), connected back to back."""
        a_to_b, b_to_a = _Pipe(), _Pipe()
        return cls(Node.PLANT, b_to_a, a_to_b, tap_plant), cls(Node.AUTOPILOT, a_to_b, b_to_a, tap_autopilot)

    def inject(self, raw: bytes) -> None:
        """Put raw bytes on this end's incoming wire, as a faulty or hostile peer would."""
        self._inbox.put(raw)

    def _encode(self, message: Message) -> list[bytes]:
        return [encode_json(message)]

    def _write(self, raw: bytes) -> None:
        self._outbox.put(raw)

    def _read(self, timeout_s: float) -> bytes | None:
        return self._inbox.get(timeout_s)

    def _decode(self, raw: bytes) -> list[Message | Rejection]:
        return [decode_json(raw)]
