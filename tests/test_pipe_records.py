"""The loop-to-recorder pipe format: packed records decode to exactly the tuple the pickled
form carries, and whatever does not fit the packed layout still arrives (pickled)."""

from __future__ import annotations

import pickle

import pytest
from hypothesis import given
from hypothesis import strategies as st

from logs import pipe_records
from logs.schemas import STEP_FIELDS
from protocols.link import Ignored, Rejection, WireRecord
from protocols.messages import Health, Heartbeat, Mode, Node, SwingCommand, VehicleState

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
anyfloat = st.floats(width=64)  # NaN and infinities too: a rejected state is still recorded as it came
ints = st.integers(min_value=-(2**63), max_value=2**63 - 1)
units = st.lists(st.binary(min_size=0, max_size=300), min_size=1, max_size=3).map(tuple)


def reference(record: WireRecord) -> tuple:
    """What the recorder got before packing existed: the pickled tuple."""
    return pickle.loads(pickle.dumps(pipe_records.wire_tuple(record)))


def same(a: object, b: object) -> bool:
    """Equality that counts NaN equal to NaN (the packed form keeps NaN bit patterns as floats)."""
    return pickle.dumps(a) == pickle.dumps(b) or repr(a) == repr(b)


@given(st.sampled_from(["tx", "rx"]), st.sampled_from(["mavlink", "can", "memory"]), ints, units,
       st.builds(VehicleState, ints, ints, anyfloat, anyfloat, anyfloat, anyfloat, anyfloat, anyfloat, ints))
def test_a_packed_state_decodes_to_the_pickled_tuple(direction, transport, time_ns, raw, state):
    record = WireRecord(direction, time_ns, transport, raw, (state,))
    packed = pipe_records.encode_wire(record)
    assert packed[0] != 0x80  # it did take the packed path
    assert same(pipe_records.decode(packed), reference(record))


@given(st.sampled_from(["tx", "rx"]), ints, units,
       st.builds(SwingCommand, ints, ints, anyfloat, anyfloat, anyfloat, ints, ints))
def test_a_packed_command_decodes_to_the_pickled_tuple(direction, time_ns, raw, command):
    record = WireRecord(direction, time_ns, "mavlink", raw, (command,))
    assert same(pipe_records.decode(pipe_records.encode_wire(record)), reference(record))


@pytest.mark.parametrize("decoded", [
    (Rejection("bad_crc", "x" * 900),),  # detail cut to 500 characters, as always
    (Heartbeat(Node.PLANT, Mode.RUNNING, Health.OK),),
    (VehicleState(1, 1000, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), Heartbeat(Node.PLANT, Mode.RUNNING, Health.OK)),
    (Ignored("ATTITUDE"),),
    (VehicleState(1, 1000, 0.0, "not a float", 0.0, 0.0, 0.0, 0.0),),  # outside the layout: pickled
    (SwingCommand(2**70, 0, 0.0, 0.0, 0.0),),  # does not fit 64 bits: pickled
])
def test_what_is_not_packed_is_pickled_and_arrives_the_same(decoded):
    record = WireRecord("rx", 5, "mavlink", (b"\xfd\x01",), decoded)
    packed = pipe_records.encode_wire(record)
    assert packed[0] == 0x80
    assert pipe_records.decode(packed) == reference(record)


def test_a_unit_too_long_for_its_length_field_is_pickled_not_cut():
    record = WireRecord("tx", 5, "memory", (bytes(70_000),), (VehicleState(1, 1000, 0, 0, 0, 0, 0, 0),))
    assert pipe_records.decode(pipe_records.encode_wire(record))[4] == (bytes(70_000),)


triples = st.lists(st.booleans(), min_size=3, max_size=3)
vectors = st.tuples(finite, finite, finite)


act_ints = st.integers(min_value=-(2**63) + 1, max_value=2**63 - 1)  # -2**63 is the packed None
actuations = st.lists(st.tuples(act_ints, st.none() | act_ints, st.none() | act_ints), max_size=4).map(tuple)


@given(ints, ints, ints, vectors, vectors, st.none() | ints, st.booleans(), st.booleans(), triples, triples,
       st.none() | ints, actuations, triples)
def test_a_packed_step_decodes_to_its_values(time_ns, seq, t_us, applied, commanded, command_seq, failsafe,
                                             saturated, rate, position, late_ns, acts, channels):
    values = (seq, t_us, applied, commanded, command_seq, failsafe, saturated, rate, position, late_ns, acts,
              channels)
    assert len(values) == len(STEP_FIELDS)
    packed = pipe_records.encode_step(time_ns, values)
    assert packed[0] != 0x80
    assert pipe_records.decode(packed) == ("s", time_ns, values)


def test_a_step_outside_the_layout_is_pickled():
    values = (1, 1000, (1.0, 2.0), (0.0, 0.0, 0.0), None, False, False, [False] * 3, [False] * 3, None, (),
              [False] * 3)
    assert pipe_records.decode(pipe_records.encode_step(7, values)) == ("s", 7, values)


def test_an_actuation_holding_the_packed_none_value_is_pickled_not_misread():
    values = (1, 1000, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0), 1, False, False, [False] * 3, [False] * 3, None,
              ((-(2**63), 1, 5),), [False] * 3)
    packed = pipe_records.encode_step(7, values)
    assert packed[0] == 0x80 and pipe_records.decode(packed) == ("s", 7, values)
