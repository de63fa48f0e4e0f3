"""The recording's JSON: orjson, with the stdlib wherever orjson would say something else.

orjson reads no NaN or Infinity token, and writes a non-finite float as null. A recorded value
that is not finite (a non-finite command the plant counted, a diverged state) is written as
`json.dumps(allow_nan=True)` writes it, never as null, so a reader gets back the float that was
recorded. orjson encodes the recorder's documents in a fraction of the stdlib's time and decodes
the review's in a third.
"""

from __future__ import annotations

import json
import math
from enum import Enum
from typing import Any

import orjson

# Subclasses (an OrderedDict, a str subclass) and dataclasses orjson would write its own way: it
# refuses them with these, and the stdlib writes (or refuses) them as it always did. (An enum
# orjson writes as its value, as the stdlib does.)
_OPTIONS = orjson.OPT_PASSTHROUGH_SUBCLASS | orjson.OPT_PASSTHROUGH_DATACLASS


def _has_non_finite(doc: Any) -> bool:
    # What orjson took holds only plain dicts, lists, tuples, scalars and enums (_OPTIONS), and a
    # float subclass (numpy's) it refuses outright: a NaN is a plain float or an enum's value.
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
        elif isinstance(value, Enum):
            stack.append(value.value)
    return False


def dumps(doc: Any, nones: int | None = None) -> bytes:
    """doc as JSON bytes, NaN and Infinity as the stdlib writes them. nones: how many None values
    the caller counted in doc, by `is None`; orjson's nulls are then counted instead of walking doc
    (a null more than that is a non-finite float, or the word inside a string: the stdlib writes
    the document, as the walk would)."""
    try:
        data = orjson.dumps(doc, option=_OPTIONS)
    except TypeError:  # orjson.JSONEncodeError: a type it refuses (a numpy scalar, an int key, ...)
        return json.dumps(doc, allow_nan=True).encode()
    # orjson writes a non-finite float as null: only a document with a null can hold one.
    nulls = data.count(b"null")
    if nulls and nulls != nones and _has_non_finite(doc):
        return json.dumps(doc, allow_nan=True).encode()
    return data


def loads(data: bytes | str) -> Any:
    """The value of JSON bytes, NaN and Infinity tokens included. An integer past 64 bits comes
    back a float (orjson's reading); a recording's integers are packed in 64 bits."""
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError:
        return json.loads(data)
