"""The recording's JSON (logs/json_codec.py) against the stdlib's json, the reference: what it
writes, json.loads reads back as what json.dumps(allow_nan=True) would have written, NaN and
Infinity included (orjson alone would write them as null); and a recorder's file read with the
mcap library and the stdlib carries a non-finite command and step as they were."""

from __future__ import annotations

import json
import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from mcap.reader import make_reader

from logs import json_codec, pipe_records
from logs.recorder import McapSink
from logs.schemas import StepRecord, actuation
from protocols.link import WireRecord
from protocols.messages import SwingCommand


def documents(ints: st.SearchStrategy[int]) -> st.SearchStrategy[object]:
    scalars = st.none() | st.booleans() | ints | st.floats(width=64) | st.text(max_size=8)
    return st.recursive(scalars, lambda inner: st.lists(inner, max_size=4)
                        | st.dictionaries(st.text(max_size=6), inner, max_size=4), max_leaves=20)


def same(a: object, b: object) -> bool:
    """Equality with NaN equal to NaN (and floats compared by their bits' meaning)."""
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or a == b
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


@given(documents(st.integers(-(2**70), 2**70)))
def test_what_it_writes_the_stdlib_reads_as_what_the_stdlib_writes(doc):
    assert same(json.loads(json_codec.dumps(doc)), json.loads(json.dumps(doc, allow_nan=True)))


@given(documents(st.integers(-(2**63), 2**63 - 1)))  # a recording's integers are packed in 64 bits
def test_what_it_reads_back_is_what_the_stdlib_reads(doc):
    text = json.dumps(doc, allow_nan=True).encode()
    assert same(json_codec.loads(text), json.loads(text))
    assert same(json_codec.loads(json_codec.dumps(doc)), json.loads(text))


def _nones(value: object) -> int:
    if isinstance(value, dict):
        return sum(_nones(v) for v in value.values())
    if isinstance(value, list):
        return sum(_nones(v) for v in value)
    return value is None


@given(documents(st.integers(-(2**63), 2**63 - 1)), st.integers(0, 3))
def test_a_callers_count_of_its_nones_never_lets_a_non_finite_float_through(doc, fewer):
    """The caller's count of None values (exact, or short of it): NaN and Infinity still come out as
    the stdlib writes them."""
    expected = json.loads(json.dumps(doc, allow_nan=True))
    assert same(json.loads(json_codec.dumps(doc, max(0, _nones(doc) - fewer))), expected)


def test_non_finite_values_are_written_as_the_stdlib_writes_them_never_null():
    for value in (float("nan"), float("inf"), -float("inf")):
        doc = {"a": [1.0, {"b": value}], "c": None}
        assert json_codec.dumps(doc) == json.dumps(doc, allow_nan=True).encode()
        assert b"null" not in json_codec.dumps({"a": value})
    assert json_codec.dumps({"a": np.float64(0.5)}) == b'{"a": 0.5}'  # orjson refuses numpy: the stdlib's
    assert json_codec.loads(b'{"a": 1.5}') == {"a": 1.5}
    doc = json_codec.loads(json.dumps({"a": float("nan"), "b": [1, 2]}, allow_nan=True).encode())
    assert np.isnan(doc["a"]) and doc["b"] == [1, 2]


def test_a_steps_count_of_nones_is_its_own_even_for_a_step_cut_short():
    """A step with fewer fields than StepRecord (a pickled odd record) has no command_seq or
    late_ns: they are not Nones it holds, and its NaN is still written as NaN."""
    from logs.schemas import step_document, step_nones

    short = step_document((1, 2, (float("nan"), 0.0, 0.0)))
    assert step_nones(short) == 0
    assert math.isnan(json.loads(json_codec.dumps(short, step_nones(short)))["applied_rad"][0])
    full = step_document(StepRecord(1, 2, (0.0,) * 3, (0.0,) * 3, None, False, False, (False,) * 3,
                                    (False,) * 3, None, ((0, None, None),), (False,) * 3))
    assert step_nones(full) == 4


def test_what_orjson_would_write_its_own_way_is_written_as_the_stdlib_writes_it():
    """A dict subclass holding a NaN (orjson would write null inside it), an IntFlag, an int past
    64 bits, a float enum whose value is NaN: each as the stdlib writes it."""
    from collections import OrderedDict
    from enum import Enum, IntFlag

    class Bits(IntFlag):
        A = 1
        B = 2

    class Odd(float, Enum):
        NAN = float("nan")

    for doc in ({"values": OrderedDict(x=float("nan"))}, {"flags": Bits.A | Bits.B}, {"n": 2**80},
                {"odd": Odd.NAN}):
        assert same(json.loads(json_codec.dumps(doc)), json.loads(json.dumps(doc, allow_nan=True))), doc


def test_a_recorded_non_finite_command_and_step_read_back_as_they_were(tmp_path):
    path = tmp_path / "run.mcap"
    sink = McapSink(path, flush_interval_s=1.0)
    command = SwingCommand(7, 7000, float("nan"), float("inf"), 0.25)
    sink.handle(pipe_records.wire_tuple(WireRecord("rx", 1_000, "mavlink", (b"\xfd",), (command,))))
    step = StepRecord(7, 7000, (float("nan"), 0.0, 0.1), (0.0, -float("inf"), 0.1), None, True, False,
                      (False,) * 3, (False,) * 3, None, (actuation(7, 1_000_000, 0, None),), (False,) * 3)
    sink.handle(pipe_records.decode(pipe_records.encode_step(2_000, step)))
    # A step the packed layout cannot carry travels pickled, its odd values kept: a NaN lateness.
    odd = step._replace(seq=8, late_ns=float("nan"))
    packed = pipe_records.encode_step(3_000, odd)
    assert packed[0] == 0x80  # it did take the pickled path
    sink.handle(pipe_records.decode(packed))
    sink.finish()
    with path.open("rb") as f:
        messages = [(channel.topic, json.loads(message.data)) for _, channel, message in make_reader(f).iter_messages()
                    if channel.message_encoding == "json"]
    docs = dict(messages[:2])
    assert messages[2][0] == "/plant/step" and math.isnan(messages[2][1]["late_ns"])
    rx = docs["/rx/SwingCommand"]
    assert math.isnan(rx["delta_theta_rad"]) and rx["delta_psi_rad"] == math.inf and rx["delta_phi_rad"] == 0.25
    applied, commanded = docs["/plant/step"]["applied_rad"], docs["/plant/step"]["commanded_rad"]
    assert math.isnan(applied[0]) and applied[1:] == [0.0, 0.1]
    assert commanded == [0.0, -math.inf, 0.1] and docs["/plant/step"]["command_seq"] is None
