"""The link base class through the in-memory adapter: counters, taps, checks, echoes."""

from __future__ import annotations

import math
import threading
import time

import pytest

from protocols.link import SPIN_BACKOFF_WAITS, Link, Rejection, WireRecord
from protocols.memory import MemoryLink, decode_json, encode_json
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

ALL = [
    VehicleState(1, 1000, 0.1, 0.2, 0.3, 1.0, 2.0, 3.0, 4),
    Guidance(1.0, 0.0, -0.5),
    SwingCommand(1, 1000, 1.0, 2.0, 3.0, 17, 2),
    Heartbeat(Node.PLANT, Mode.RUNNING, Health.DEGRADED),
    PlantAnnouncement(400.0, 1000.0),
    Counters(Node.AUTOPILOT, 1, 2, 3),
]


@pytest.mark.parametrize("message", ALL, ids=lambda m: type(m).__name__)
def test_json_round_trip_is_exact(message):
    assert decode_json(encode_json(message)) == message


def test_taps_see_every_unit_both_ways():
    plant_log: list[WireRecord] = []
    ap_log: list[WireRecord] = []
    plant, ap = MemoryLink.pair(plant_log.append, ap_log.append)
    t_sent = plant.send(ALL[0])
    got = ap.recv(1.0)
    assert got.message == ALL[0] and got.rx_time_ns >= t_sent
    assert [(r.direction, r.decoded) for r in plant_log] == [("tx", (ALL[0],))]
    assert [(r.direction, r.decoded) for r in ap_log] == [("rx", (ALL[0],))]
    assert plant_log[0].units == ap_log[0].units == (got.raw,)


def test_bad_units_are_counted_tapped_and_never_returned():
    log: list[WireRecord] = []
    _, ap = MemoryLink.pair(tap_autopilot=log.append)
    for raw in (b"\xff\xfe", b"[1,2]", b'{"type": "Nope"}', b"x" * 5000,
                b'{"type": "VehicleState", "seq": 1}',
                encode_json(VehicleState(2, 2000, math.nan, 0, 0, 0, 0, 0)),
                encode_json(VehicleState(3, 3000, 0, 0, 99.0, 0, 0, 0)),
                encode_json(Guidance(math.inf, 0, 0))):
        ap.inject(raw)
    assert ap.recv(0.2) is None
    assert ap.counters.rejected == {"malformed": 3, "unknown_type": 1, "oversized": 1, "non_finite": 2,
                                    "out_of_range": 1}
    assert len(log) == 8 and all(isinstance(r.decoded[0], Rejection) for r in log)
    assert ap.counters.received_total == 0


def test_plant_refuses_commands_answering_no_sent_state_and_beyond_full_scale():
    plant, ap = MemoryLink.pair()
    plant.max_abs_deflection_rad = 10.0
    plant.send(VehicleState(5, 5000, 0, 0, 0, 0, 0, 0))
    ap.send(SwingCommand(6, 6000, 1.0, 0, 0))  # no such state
    ap.send(SwingCommand(5, 5000, 11.0, 0, 0))  # beyond full scale
    ap.send(SwingCommand(5, 5000, 1.0, 0, 0))
    got = plant.recv(1.0)
    assert got.message.delta_theta_rad == 1.0
    assert plant.counters.rejected == {"unknown_state_echo": 1, "out_of_range": 1}


def test_decoder_exception_becomes_a_rejection():
    class Broken(MemoryLink):
        def _decode(self, raw):
            raise KeyError("boom")

    a, _ = MemoryLink.pair()
    broken = Broken(Node.AUTOPILOT, a._outbox, a._inbox)
    a.send(ALL[1])
    assert broken.recv(0.5) is None and broken.counters.rejected["decoder_error"] == 1


def test_recv_timeout_and_wakeup():
    plant, ap = MemoryLink.pair()
    t0 = time.monotonic()
    assert ap.recv(0.1) is None
    assert 0.09 <= time.monotonic() - t0 < 5.0  # it waited, and it did not wait forever
    threading.Timer(0.05, lambda: plant.send(ALL[1])).start()
    assert ap.recv(2.0).message == ALL[1]


def test_context_manager_closes_once():
    closed = []

    class Probe(MemoryLink):
        def _close(self):
            closed.append(True)

    a, _ = MemoryLink.pair()
    with Probe(Node.PLANT, a._inbox, a._outbox) as link:
        assert isinstance(link, Link)
    link.close()
    assert closed == [True]


class _ReadLog(MemoryLink):
    """Records the timeout of every read the base asks of it."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.read_timeouts: list[float] = []

    def _read(self, timeout_s):
        self.read_timeouts.append(timeout_s)
        return super()._read(timeout_s)


def test_a_spinning_recv_polls_without_blocking_then_blocks_for_the_rest_of_its_timeout():
    a, _ = MemoryLink.pair()
    link = _ReadLog(Node.AUTOPILOT, a._outbox, a._inbox)
    link.spin_s = 0.02
    t0 = time.monotonic()
    assert link.recv(0.2) is None
    waited = time.monotonic() - t0
    polls = [t for t in link.read_timeouts if t == 0.0]
    blocking = [t for t in link.read_timeouts if t > 0.0]
    assert len(polls) >= 2  # it polled, more than once
    assert link.read_timeouts[:len(polls)] == polls  # all the polls came first
    assert blocking and 0.0 < blocking[0] <= 0.2 - 0.02 + 1e-3  # then one wait for what was left
    assert 0.19 <= waited < 5.0  # the whole timeout, no less


def test_a_polling_window_that_ran_out_makes_the_next_receives_block_at_once():
    a, _ = MemoryLink.pair()
    link = _ReadLog(Node.AUTOPILOT, a._outbox, a._inbox)
    link.spin_s = 0.005
    assert link.recv(0.02) is None  # the window runs out: the peer is slower than polling pays for
    assert link.counters.polls_run_out == 1 and link.counters.as_dict()["polls_run_out"] == 1
    for _ in range(SPIN_BACKOFF_WAITS):
        link.read_timeouts.clear()
        assert link.recv(0.001) is None
        assert link.read_timeouts and 0.0 not in link.read_timeouts  # blocked at once
    link.read_timeouts.clear()
    assert link.recv(0.02) is None
    assert link.read_timeouts[0] == 0.0  # polling again


def test_a_wait_that_ends_inside_its_window_backs_off_and_a_receive_that_does_not_wait_never_counts():
    a, _ = MemoryLink.pair()
    link = _ReadLog(Node.AUTOPILOT, a._outbox, a._inbox)
    link.spin_s = 1.0
    assert link.recv(0.01) is None  # polled the whole (shorter) wait: nothing came
    assert link.counters.polls_run_out == 1
    for _ in range(3 * SPIN_BACKOFF_WAITS):  # polls that do not wait neither count nor use the back-off
        assert link.recv(0.0) is None
    assert link.counters.polls_run_out == 1
    link.read_timeouts.clear()
    assert link.recv(0.001) is None
    assert 0.0 not in link.read_timeouts  # still backing off


def test_a_spinning_recv_returns_what_arrives_while_it_polls_and_a_zero_spin_never_polls():
    plant, _ = MemoryLink.pair()
    link = _ReadLog(Node.AUTOPILOT, plant._outbox, plant._inbox)
    link.spin_s = 5.0  # longer than the message takes to come
    threading.Timer(0.05, lambda: plant.send(ALL[1])).start()
    assert link.recv(10.0).message == ALL[1]
    assert set(link.read_timeouts) == {0.0}  # it never blocked
    link.spin_s = 0.0
    link.read_timeouts.clear()
    assert link.recv(0.05) is None
    assert link.read_timeouts and link.read_timeouts[0] > 0.0  # blocked at once
    link.read_timeouts.clear()
    link.spin_s = 1.0
    assert link.recv(0.0) is None and link.read_timeouts == [0.0]  # a poll stays one read
