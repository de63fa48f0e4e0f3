"""The recording's JSON: orjson, with the stdlib for the NaN and Infinity tokens orjson refuses.

A recorded value that is not finite (a non-finite command the plant counted, a diverged state)
is written as the token `json.dumps(allow_nan=True)` writes, never as orjson's null, so a reader
gets back the float that was recorded. orjson encodes the recorder's documents in about a tenth
of the stdlib's time and decodes the review's in a third.
"""

from __future__ import annotations

import json
import math
from typing import Any

import orjson


def _has_non_finite(doc: Any) -> bool:
    # Only a float itself can be one: orjson refuses float subclasses (numpy's) outright.
    stack = [doc]
    while stack:
        value = stack.pop()
        kind = type(value)
        if kind is float:
            if not math.isfinite(value):
                return True
        elif kind is dict:
            stack.extend(value.values())
        elif kind is list or kind is tuple:
            stack.extend(value)
    return False


def dumps(doc: Any, floats: list[float] | None = None) -> bytes:
    """doc as JSON bytes (NaN and Infinity as the stdlib writes them). floats: every float doc
    holds, where the caller knows them; their sum is checked instead of walking doc."""
    try:
        data = orjson.dumps(doc)
    except TypeError:  # orjson.JSONEncodeError: a type it refuses (a numpy scalar, an int key)
        return json.dumps(doc, allow_nan=True).encode()
    # orjson writes a non-finite float as null: only a document with a null can hold one. A sum
    # is not finite if one of its terms is not (it can overflow too: the stdlib then writes it).
    if b"null" in data and _may_hold_non_finite(doc, floats):
        return json.dumps(doc, allow_nan=True).encode()
    return data


def _may_hold_non_finite(doc: Any, floats: list[float] | None) -> bool:
    if floats is not None:
        try:
            return not math.isfinite(sum(floats))
        except TypeError:  # not numbers after all: walk the document
            pass
    return _has_non_finite(doc)


def loads(data: bytes | str) -> Any:
    """The value of JSON bytes, NaN and Infinity tokens included."""
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError:
        return json.loads(data)
