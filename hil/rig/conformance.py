"""`hil conformance`: a foreign autopilot flown through the wire contract, clause by clause.

The rig plays the plant over MAVLink on 127.0.0.1 (and a rogue plant on another port) and
checks what the build does, one row per clause: pass, or fail with what was seen. Nothing of the
build's code is needed, only its command line (hil/rig/foreign.py). Each clause says what the
contract (docs/wire-contract.md) asks; the Python autopilot passes every one, and the tests keep
one deliberately broken autopilot per clause that fails it.

Clauses are run in order on one process of the build: each leaves the build running on a
plant at rest with a zero reference for the next.
"""

from __future__ import annotations

import math
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hil.rig.foreign import ForeignAutopilot, start_autopilot
from protocols.mavlink_codec import MavlinkCodec
from protocols.messages import Guidance, Health, Heartbeat, Mode, Node, PlantAnnouncement, SwingCommand, VehicleState

RATE_HZ = 1000.0
FULL_SCALE_RAD = 400.0
LOCKSTEP_STATES = 1000
ANSWER_TIMEOUT_S = 1.0
QUIET_S = 0.3  # how long "no answer" is waited for
GIVE_UP_AFTER = 5  # unanswered states, none answered yet: the clause fails without waiting out the rest


@dataclass
class Clause:
    name: str
    passed: bool
    detail: str

    def as_dict(self) -> dict[str, Any]:
        return {"clause": self.name, "passed": self.passed, "detail": self.detail}


@dataclass
class Conformance:
    clauses: list[Clause] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return bool(self.clauses) and all(c.passed for c in self.clauses)

    def as_dict(self) -> dict[str, Any]:
        return {"passed": self.passed, "clauses": [c.as_dict() for c in self.clauses]}


@dataclass(frozen=True)
class Wire:
    """Where the rig's plant speaks: MAVLink on 127.0.0.1:port, or CAN on a SocketCAN channel."""

    transport: str = "mavlink"
    port: int = 14580
    can_interface: str | None = None
    can_channel: str | None = None

    def autopilot_link_args(self) -> list[str] | None:
        if self.transport == "mavlink":
            return None  # hil/rig/foreign.py's MAVLink flags for the port
        return ["--transport", "can", *(["--can-interface", self.can_interface] if self.can_interface else []),
                *(["--can-channel", self.can_channel] if self.can_channel else [])]


class _Plant:
    """The rig's side: a plant link, the states it sent, the answers it got."""

    def __init__(self, wire: Wire, signing_key: bytes | None = None, lockstep_states: int = LOCKSTEP_STATES) -> None:
        self.wire = wire
        self.lockstep_states = lockstep_states
        self.port = wire.port
        self.signing_key = signing_key
        self.link = self._open()
        self.seq = 0  # the next state to send
        self.last_latency_ns = 0

    @property
    def on_can(self) -> bool:
        return self.wire.transport == "can"

    def _open(self) -> Any:
        if self.on_can:
            from protocols.can_link import CanLink

            return CanLink(Node.PLANT, interface=self.wire.can_interface, channel=self.wire.can_channel)
        from protocols.mavlink_link import MavlinkLink

        return MavlinkLink(Node.PLANT, f"udpin:127.0.0.1:{self.port}", signing_key=self.signing_key)

    def step_rad(self, full_scale_rad: float) -> float:
        """The resolution a command at `full_scale_rad` arrives with: a float32 control of 1 on
        MAVLink, the DBC's 2^-10 rad on CAN."""
        return self.link.codec.deflection_step_rad if self.on_can else full_scale_rad * 2.0**-23

    def restart(self) -> None:
        """As a plant process that died and was started again: a new socket on the same port, its
        states from 0, no peer bound yet, and its packet sequence (CAN: alive counters) started
        behind the old one's, so that following it takes the receiver's resync whatever the count
        had reached (a process restarts its sequence anywhere: pymavlink's at 0)."""
        old = self.link
        old.close()
        self.link = self._open()
        self.seq = 0
        if self.on_can:
            self.link.codec.tx_counters = {i: c - 8 for i, c in old.codec.tx_counters.items()}
        else:
            self.link.codec.tx_sequence = old.codec.tx_sequence - 100

    def state(self, seq: int, theta_rad: float = 0.0) -> VehicleState:
        return VehicleState(seq, round(seq * 1e6 / RATE_HZ), 0.0, 0.0, theta_rad, 0.0, 0.0, 0.0)

    def answers(self, quiet_s: float, until_seq: int | None = None) -> list[tuple[SwingCommand, int]]:
        """(command, receive ns) received until `until_seq` is answered or `quiet_s` passes with none."""
        out = []
        deadline = time.monotonic() + quiet_s
        while (remaining := deadline - time.monotonic()) > 0:
            got = self.link.recv(remaining)
            if got is None:
                continue
            if isinstance(got.message, SwingCommand):
                out.append((got.message, got.rx_time_ns))
                if until_seq is not None and got.message.state_seq == until_seq:
                    break
        return out

    def exchange(self, seq: int, theta_rad: float = 0.0) -> SwingCommand | None:
        tx_ns = self.link.send(self.state(seq, theta_rad))
        for cmd, rx_ns in self.answers(ANSWER_TIMEOUT_S, seq):
            if cmd.state_seq == seq:
                self.last_latency_ns = rx_ns - tx_ns
                return cmd
        return None

    def raw(self, message: VehicleState) -> list[bytes]:
        self.link.sent_states.add(message)  # so its answer resolves
        return self.link.codec.encode(message)


def _heartbeat(build: ForeignAutopilot, plant: _Plant) -> Clause:
    from hil.rig.wire_replay import ReplayInputError, await_heartbeat

    try:
        await_heartbeat(plant.link, build)
    except ReplayInputError as exc:
        return Clause("heartbeats as an autopilot", False, str(exc))
    if plant.on_can:
        return Clause("heartbeats as an autopilot", True, "AP_STATUS heard")
    peer = plant.link.binding.peer
    return Clause("heartbeats as an autopilot", True, f"bound system {peer.system_id} component {peer.component_id} "
                  f"at {peer.address[0]}:{peer.address[1]}" if peer and peer.address else "bound")


def _rogue(_build: ForeignAutopilot, plant: _Plant) -> Clause:
    """A plant on another port heartbeats first and sends a state: no answer may come of it."""
    peer = plant.link.binding.peer
    if peer is None or peer.address is None:
        return Clause("binds to its plant only (not a rogue on another port)", False, "no autopilot address known")
    plant.link.announce(FULL_SCALE_RAD, RATE_HZ)  # so an answer to the rogue decodes here (as an unknown echo)
    codec = MavlinkCodec(Node.PLANT)
    codec.swing_full_scale_rad, codec.rate_hz = FULL_SCALE_RAD, RATE_HZ
    rogue_time_us = 987_654_000
    rejected_before = plant.link.counters.rejected["unknown_state_echo"]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        for m in (Heartbeat(Node.PLANT, Mode.RUNNING, Health.OK), PlantAnnouncement(FULL_SCALE_RAD, RATE_HZ),
                  Guidance(1.0, 0.0, 0.0), VehicleState(round(rogue_time_us * RATE_HZ / 1e6), rogue_time_us,
                                                        0.0, 0.0, 0.0, 0.0, 0.0, 0.0)):
            for unit in codec.encode(m):
                s.sendto(unit, peer.address)
        s.settimeout(QUIET_S)
        try:
            heard_back = len(s.recv(4096))
        except OSError:
            heard_back = 0
        plant.answers(QUIET_S)
    answered = plant.link.counters.rejected["unknown_state_echo"] - rejected_before
    ok = answered == 0 and heard_back == 0
    return Clause("binds to its plant only (not a rogue on another port)", ok,
                  "the rogue's state went unanswered" if ok else
                  f"answered the rogue's state ({answered} answers at the plant, {heard_back} bytes at the rogue)")


def _announce(plant: _Plant, full_scale_rad: float = FULL_SCALE_RAD) -> None:
    plant.link.announce(full_scale_rad, RATE_HZ)
    plant.link.send(Heartbeat(Node.PLANT, Mode.RUNNING, Health.OK))
    plant.link.send(PlantAnnouncement(full_scale_rad, RATE_HZ))
    plant.link.send(Guidance(0.0, 0.0, 0.0))


def _every_state(_build: ForeignAutopilot, plant: _Plant) -> Clause:
    n = plant.lockstep_states
    name = f"answers every state once, echoing its time ({n} at {RATE_HZ:g} Hz lockstep)"
    _announce(plant)
    latencies, missing, wrong = [], [], 0
    first = plant.seq
    for k in range(first, first + n):
        cmd = plant.exchange(k)
        if cmd is None:
            missing.append(k)
            if len(missing) >= GIVE_UP_AFTER and not latencies:
                break  # it is not answering at all: a second each would take a quarter of an hour
            continue
        latencies.append(plant.last_latency_ns)
        wrong += cmd.state_time_us != round(k * 1e6 / RATE_HZ)
    plant.seq = first + n
    extra = plant.answers(QUIET_S)  # anything answered twice arrives now at the latest
    lat = np.array(latencies) / 1e3 if latencies else np.array([math.inf])
    p50, p99, pmax = np.percentile(lat, 50), np.percentile(lat, 99), lat.max()
    period_us = 1e6 / RATE_HZ
    figure = f"latency p50 {p50:.0f} us, p99 {p99:.0f} us, max {pmax:.0f} us (period {period_us:.0f} us)"
    problems = []
    if missing:
        problems.append(f"{len(missing)} unanswered (first: state {missing[0]})")
    if extra:
        problems.append(f"{len(extra)} extra answers (first: to state {extra[0][0].state_seq})")
    if wrong:
        problems.append(f"{wrong} answers echo another time")
    if p50 > period_us:
        problems.append("the median answer takes longer than a period")
    return Clause(name, not problems, "; ".join([*problems, figure]) if problems else figure)


def _full_scale(_build: ForeignAutopilot, plant: _Plant) -> Clause:
    name = "honours the announced full scale and clips to it"
    small = 0.1
    _announce(plant, small)
    plant.link.send(Guidance(1.0, 0.0, 0.0))  # a 1 rad error: any sane law commands far beyond 0.1 rad
    rejected_before = plant.link.counters.rejected["out_of_range"]
    got = [plant.exchange(plant.seq + i) for i in range(3)]
    plant.seq += 3
    out_of_range = plant.link.counters.rejected["out_of_range"] - rejected_before
    _announce(plant)
    answers = [c for c in got if c is not None]
    if out_of_range:
        return Clause(name, False, f"{out_of_range} answers beyond the full scale ({small} rad): controls beyond +/-1")
    if not answers:
        return Clause(name, False, "no answer with a full scale of 0.1 rad")
    pitch = [c.delta_theta_rad for c in answers]
    # At the full scale to the wire's resolution (a float32 control of 1): clipped, not scaled down.
    ok = all(abs(abs(p) - small) <= plant.step_rad(small) for p in pitch)
    return Clause(name, ok, f"pitch {', '.join(f'{p:.6g}' for p in pitch)} rad at a full scale of {small} rad"
                  + ("" if ok else ": not clipped to the full scale"))


def _guidance_change(_build: ForeignAutopilot, plant: _Plant) -> Clause:
    name = "follows a guidance change from the state it names"
    k0 = plant.seq
    switch = k0 + 5
    got = {}
    if plant.on_can:  # PLANT_GUIDANCE carries no time: it applies from the next state read
        for k in range(k0, k0 + 8):
            if k == switch:
                plant.link.send(Guidance(0.5, 0.0, 0.0))
            got[k] = plant.exchange(k)
        plant.link.send(Guidance(0.0, 0.0, 0.0))
    else:
        plant.link.send(Guidance(0.5, 0.0, 0.0, round(switch * 1e6 / RATE_HZ)))  # ahead: applies from `switch`
        got = {k: plant.exchange(k) for k in range(k0, k0 + 8)}
        plant.link.send(Guidance(0.0, 0.0, 0.0, round((k0 + 8) * 1e6 / RATE_HZ)))
    plant.seq = k0 + 8
    if any(c is None for c in got.values()):
        return Clause(name, False, f"unanswered states {[k for k, c in got.items() if c is None]}")
    before, at = got[switch - 1].delta_theta_rad, got[switch].delta_theta_rad
    steady = got[switch - 2].delta_theta_rad == before
    ok = steady and at != before
    return Clause(name, ok, f"pitch command {got[switch - 2].delta_theta_rad:.6g}, {before:.6g} before state {switch}, "
                  f"{at:.6g} at it" + ("" if ok else (": changed before the state it applies from" if not steady
                                                      else ": did not change at it")))


def _lost_duplicated_reordered(_build: ForeignAutopilot, plant: _Plant) -> Clause:
    name = "survives lost, duplicated and reordered states"
    k = plant.seq
    for j in range(k, k + 3):  # settle on the zero reference
        plant.exchange(j)
    k += 3
    link = plant.link
    first = plant.raw(plant.state(k))
    lost = k + 1  # never sent
    dup = plant.raw(plant.state(k + 2))
    late = plant.raw(plant.state(k + 3))  # encoded first, sent after the next: older on the wire
    newer = plant.raw(plant.state(k + 4))
    for units in (first, dup, dup, newer, late):
        for u in units:
            link._write(u)
        time.sleep(0.002)
    last = k + 5
    link.send(plant.state(last))
    got = plant.answers(ANSWER_TIMEOUT_S + QUIET_S)
    plant.seq = last + 1
    seqs = [c.state_seq for c, _ in got]
    problems = [f"state {s} answered {seqs.count(s)} times" for s in sorted(set(seqs)) if seqs.count(s) > 1]
    problems += [f"state {s} unanswered" for s in (k, k + 2, k + 4, last) if s not in seqs]
    if lost in seqs:
        problems.append(f"answered state {lost}, which was never sent")
    return Clause(name, not problems, "; ".join(problems) or f"answered {sorted(set(seqs))} (state {lost} lost, "
                  f"{k + 2} sent twice, {k + 3} after {k + 4})")


def _malformed(_build: ForeignAutopilot, plant: _Plant) -> Clause:
    name = "malformed and foreign packets move no command"
    link = plant.link
    k = plant.seq
    good = plant.raw(plant.state(k))[0]
    bad_crc = bytearray(good)
    bad_crc[-3] ^= 0xFF
    nan_state = plant.raw(VehicleState(k + 1, round((k + 1) * 1e6 / RATE_HZ), math.nan, 0.0, 0.0, 0.0, 0.0, 0.0))[0]
    gcs = MavlinkCodec(Node.AUTOPILOT, system_id=255)
    foreign = gcs.encode(Heartbeat(Node.AUTOPILOT, Mode.RUNNING, Health.OK))[0]
    for unit in (b"\x00\x01garbage\xff" * 3, bytes(bad_crc), good[:10], nan_state, foreign):
        link._write(unit)
    got = plant.answers(QUIET_S)
    ok_after = plant.exchange(k + 2) is not None
    plant.seq = k + 3
    moved = [c.state_seq for c, _ in got]
    ok = not moved and ok_after
    return Clause(name, ok, "garbage, a bad CRC, a truncated packet, a NaN attitude and a foreign heartbeat: "
                  + ("no answer, and the next valid state answered" if ok else
                     f"answers to {moved}" if moved else "the next valid state went unanswered"))


def _malformed_can(_build: ForeignAutopilot, plant: _Plant) -> Clause:
    name = "malformed and foreign frames move no command"
    from protocols.can_codec import CanCodec, pack_frame

    link = plant.link
    k = plant.seq
    state = plant.raw(plant.state(k))  # its first frame's CRC broken below: the sample never completes
    bad_crc = bytearray(state[0])
    bad_crc[8] ^= 0xFF  # byte 0 of the data (after the 8-byte can_frame header)
    own_id = CanCodec(Node.AUTOPILOT)  # a frame of an id the autopilot sends itself, valid CRC
    own_id.swing_full_scale_rad = FULL_SCALE_RAD
    foreign = own_id.encode(SwingCommand(k, 0, 1.0, 0.0, 0.0))[0]
    for unit in (pack_frame(0x7FF, bytes(8)), pack_frame(0x100, bytes(7)), foreign, bytes(bad_crc), *state[1:]):
        link._write(unit)
    got = plant.answers(QUIET_S)
    ok_after = plant.exchange(k + 1) is not None
    plant.seq = k + 2
    moved = [c.state_seq for c, _ in got]
    ok = not moved and ok_after
    return Clause(name, ok, "an unknown id, a short frame, a frame of the autopilot's own id and a state whose "
                  "first frame fails its CRC: " + ("no answer, and the next valid state answered" if ok else
                                                   f"answers to {moved}" if moved else
                                                   "the next valid state went unanswered"))


def _restart(build: ForeignAutopilot, plant: _Plant) -> Clause:
    """The plant dies mid-run (no STOPPED) and a new one starts on the same port: heartbeats in
    WAITING, the announcement, the guidance, then states from 0; they must be answered."""
    name = "follows a plant restart"
    plant.restart()
    plant.link.announce(FULL_SCALE_RAD, RATE_HZ)  # CAN's status frame carries it with every heartbeat
    deadline = time.monotonic() + 5.0
    heard = False
    while time.monotonic() < deadline and not heard:
        got = plant.link.recv(0.2)  # the build heartbeats at 1 Hz: a MAVLink plant binds to it
        heard = got is not None and isinstance(got.message, Heartbeat)
    if not heard:
        return Clause(name, False, "no heartbeat from the build within 5 s of the restart")
    for _ in range(4):  # a restarted sender's packets count from 0: a receiver follows after a few
        plant.link.send(Heartbeat(Node.PLANT, Mode.WAITING, Health.OK))
        time.sleep(0.02)
    _announce(plant)
    got = [plant.exchange(k) for k in range(5)]
    plant.seq = 5
    answered = [k for k, c in enumerate(got) if c is not None]
    ok = answered[-3:] == [2, 3, 4] if answered else False
    return Clause(name, ok, f"states 0-4 of the new run: answered {answered}" + ("" if ok else
                  ": it did not take up the new plant's run"))


def _stops(build: ForeignAutopilot, plant: _Plant) -> Clause:
    name = "stops on the plant's STOPPED"
    for _ in range(3):
        plant.link.send(Heartbeat(Node.PLANT, Mode.STOPPED, Health.OK))
    deadline = time.monotonic() + 5.0
    said_stopped = False
    while time.monotonic() < deadline and build.process.poll() is None:
        got = plant.link.recv(0.1)
        if got is not None and isinstance(got.message, Heartbeat) and got.message.mode is Mode.STOPPED:
            said_stopped = True
    exited = build.process.poll() is not None
    ok = exited or said_stopped
    return Clause(name, ok, ("exited" if exited else "said STOPPED and kept running") if ok else
                  "neither exited nor said STOPPED within 5 s")


SIGNING_CLAUSE = "with a key, signs what it sends and refuses unsigned input"


def _signing(command: str, port: int) -> Clause:
    """A second process of the build, given a fresh key in HIL_MAVLINK_KEY (the contract's): its
    heartbeats and answers must be signed (the plant refuses anything else), and a state sent
    unsigned, in the signed stream's packet sequence, must go unanswered."""
    import os
    import secrets

    from protocols.mavlink_signing import KEY_ENV, key_from_text

    key_text = secrets.token_hex(32)
    plant = _Plant(Wire("mavlink", port), key_from_text(key_text))
    try:
        build = start_autopilot(command, port, {**os.environ, KEY_ENV: key_text})
    except Exception:
        plant.link.close()
        raise
    try:
        deadline = time.monotonic() + 10.0
        while plant.link.binding.peer is None:
            refused = {r: n for r, n in plant.link.counters.rejected.items() if n}
            if time.monotonic() > deadline or refused.get("unsigned", 0) + refused.get("bad_signature", 0) >= 2:
                return Clause(SIGNING_CLAUSE, False, "no signed heartbeat; refused at the plant: "
                              + (", ".join(f"{r} {n}" for r, n in refused.items()) or "nothing"))
            if build.process.poll() is not None:
                return Clause(SIGNING_CLAUSE, False, f"exited with status {build.process.returncode} given a key")
            plant.link.recv(0.1)
        _announce(plant)
        signed = [plant.exchange(k) is not None for k in range(3)]
        # The unsigned state continues the signed stream's packet sequence, so a build that refuses
        # it can only have refused it for want of a signature.
        codec = MavlinkCodec(Node.PLANT, attitude_every=0)
        codec.tx_sequence = plant.link.codec.tx_sequence
        plant.link.codec.tx_sequence += 1
        state = plant.state(3)
        plant.link.sent_states.add(state)
        plant.link._write(codec.encode(state)[0])
        unsigned_answered = bool(plant.answers(QUIET_S))
        after = plant.exchange(4) is not None
        problems = []
        if not all(signed):
            problems.append("signed states went unanswered")
        if unsigned_answered:
            problems.append("answered an unsigned state")
        if not after:
            problems.append("the next signed state went unanswered")
        return Clause(SIGNING_CLAUSE, not problems, "; ".join(problems) or
                      "signed heartbeats and answers; the unsigned state went unanswered, the next signed one "
                      "answered")
    finally:
        for _ in range(3):
            plant.link.send(Heartbeat(Node.PLANT, Mode.STOPPED, Health.OK))
        build.stop()
        plant.link.close()


CLAUSES: tuple[Callable[[ForeignAutopilot, _Plant], Clause], ...] = (
    _heartbeat, _rogue, _every_state, _full_scale, _guidance_change, _lost_duplicated_reordered, _malformed, _restart,
    _stops)


# On CAN the DBC names each frame's sender and nothing is signed: no binding by address, no
# signing clause; the malformed input is CAN's own.
CAN_CLAUSES: tuple[Callable[[ForeignAutopilot, _Plant], Clause], ...] = (
    _heartbeat, _every_state, _full_scale, _guidance_change, _lost_duplicated_reordered, _malformed_can, _restart,
    _stops)


def run_conformance(command: str, port: int, wire: Wire | None = None,
                    lockstep_states: int = LOCKSTEP_STATES, signing_clause: bool = True) -> Conformance:
    """Every clause on one process of the build (ForeignStartError if it does not start); the
    signing clause on a second one (MAVLink; `signing_clause` False leaves it out)."""
    wire = wire or Wire("mavlink", port)
    result = Conformance()
    plant = _Plant(wire, lockstep_states=lockstep_states)
    build = start_autopilot(command, port, link_args=wire.autopilot_link_args())
    try:
        for clause in CAN_CLAUSES if plant.on_can else CLAUSES:
            row = clause(build, plant)
            result.clauses.append(row)
            if clause is _heartbeat and not row.passed:
                break  # no autopilot to test
    finally:
        build.stop()
        plant.link.close()
    if signing_clause and not plant.on_can and result.clauses[-1:] and result.clauses[0].passed:
        result.clauses.append(_signing(command, port))
    return result


def format_conformance(r: Conformance) -> str:
    from logs.tables import format_table

    rows = [[c.name, "pass" if c.passed else "FAIL", c.detail] for c in r.clauses]
    verdict = "every clause passed" if r.passed else f"{sum(not c.passed for c in r.clauses)} clause(s) failed"
    return format_table(["clause", "result", "seen"], rows) + f"\n{verdict}"
