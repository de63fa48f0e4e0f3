"""The MAVLink parameter protocol on a ground-station link of the autopilot's own (`--gcs URL`).

As QGroundControl and MAVProxy use it: PARAM_REQUEST_LIST is answered with every PARAM_VALUE
(param_count, param_index); PARAM_REQUEST_READ by index or by name; every PARAM_SET of a known
name is echoed with the value now in force, so a refused one comes back with the old value. A
PARAM_SET or PARAM_REQUEST_READ for a name this autopilot does not have gets no answer (the
protocol has no message for it; the ground station times out) and is counted. Values travel as
float32 (MAV_PARAM_TYPE_REAL32) and are kept as the float32 the ground station sent.

The autopilot heartbeats here as on its plant link, so a ground station detects it. The link is
unsigned: MAVProxy's default, and a ground station is not in the loop. It never blocks: the
node drains it between states (`poll`), and an accepted change acts from the next state.
"""

from __future__ import annotations

import contextlib
import socket
import time
from dataclasses import dataclass
from typing import TextIO

from pymavlink.dialects.v20 import common as mavlink2

from autopilot.attitude import AutopilotConfig
from autopilot.parameters import ParameterError, ParameterSet
from protocols.mavlink_codec import COMPONENT_ID, DEFAULT_SYSTEM_ID
from protocols.messages import Mode, Node

SYSTEM_ID = DEFAULT_SYSTEM_ID[Node.AUTOPILOT]
_STATUS = {Mode.INIT: mavlink2.MAV_STATE_BOOT, Mode.WAITING: mavlink2.MAV_STATE_STANDBY,
           Mode.RUNNING: mavlink2.MAV_STATE_ACTIVE, Mode.FAILSAFE: mavlink2.MAV_STATE_CRITICAL,
           Mode.STOPPED: mavlink2.MAV_STATE_POWEROFF}


@dataclass(frozen=True)
class ParameterChange:
    name: str
    index: int
    old: float
    new: float
    config: AutopilotConfig  # the configuration with it in force


def _address(url: str) -> tuple[str, int]:
    kind, _, rest = url.partition(":")
    host, _, port = rest.rpartition(":")
    if kind != "udpin" or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--gcs: expected udpin:HOST:PORT, got {url!r}")
    return host, int(port)


class ParameterServer:
    def __init__(self, url: str, parameters: ParameterSet, log: TextIO | None = None) -> None:
        self.url = url
        self.parameters = parameters
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind(_address(url))
        except OSError as exc:
            self.sock.close()
            raise ValueError(f"--gcs: cannot listen on {url}: {exc.strerror}") from None
        self.sock.setblocking(False)
        self._mav = mavlink2.MAVLink(None, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
        self._parser = mavlink2.MAVLink(None)
        self._parser.robust_parsing = True
        self._peer: tuple[str, int] | None = None
        self._next_heartbeat = 0.0
        self.rate_hz: float | None = None  # filters are checked at the plant's rate once announced
        self.accepted = 0
        self.refused = 0
        self.log = log

    def _send(self, msg: mavlink2.MAVLink_message) -> None:
        if self._peer is None:
            return
        with contextlib.suppress(OSError):  # a vanished ground station loses the datagram
            self.sock.sendto(msg.pack(self._mav), self._peer)

    def _value(self, index: int) -> None:
        name = self.parameters.names[index]
        self._send(mavlink2.MAVLink_param_value_message(
            name.encode(), self.parameters.values[name], mavlink2.MAV_PARAM_TYPE_REAL32, len(self.parameters.names),
            index))

    def heartbeat(self, mode: Mode) -> None:
        now = time.monotonic()
        if now < self._next_heartbeat:
            return
        self._next_heartbeat = now + 1.0
        self._send(mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_GENERIC,
            mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink2.MAV_MODE_FLAG_HIL_ENABLED, int(mode), _STATUS[mode],
            3))

    def poll(self) -> list[ParameterChange]:
        """Answer everything waiting; the changes accepted, in order."""
        changes: list[ParameterChange] = []
        while True:
            try:
                data, address = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return changes
            except OSError:
                return changes
            self._peer = address  # as pymavlink's udpin: answer whoever spoke last
            try:
                messages = self._parser.parse_buffer(data) or []
            except mavlink2.MAVError:
                messages = []
            for m in messages:
                change = self._on(m)
                if change is not None:
                    changes.append(change)

    def _for_us(self, m: mavlink2.MAVLink_message) -> bool:
        return m.target_system in (0, SYSTEM_ID) and m.target_component in (0, COMPONENT_ID)

    def _say(self, text: str) -> None:
        if self.log is not None:
            print(f"autopilot: {text}", file=self.log, flush=True)

    def _on(self, m: mavlink2.MAVLink_message) -> ParameterChange | None:
        kind = m.get_type()
        if kind == "PARAM_REQUEST_LIST" and self._for_us(m):
            for i in range(len(self.parameters.names)):
                self._value(i)
        elif kind == "PARAM_REQUEST_READ" and self._for_us(m):
            index = m.param_index if m.param_index >= 0 else self.parameters.index(m.param_id)
            if index is None or index >= len(self.parameters.names):
                self.refused += 1
            else:
                self._value(index)
        elif kind == "PARAM_SET" and self._for_us(m):
            index = self.parameters.index(m.param_id)
            if index is None:
                self.refused += 1
                self._say(f"PARAM_SET {m.param_id} refused: no such parameter")
                return None
            old = self.parameters.values[m.param_id]
            try:
                config = self.parameters.set(m.param_id, float(m.param_value), self.rate_hz)
            except ParameterError as exc:
                self.refused += 1
                self._say(f"PARAM_SET refused: {exc}")
                self._value(index)  # the old value: the protocol's way of saying no
                return None
            self.accepted += 1
            self._value(index)
            return ParameterChange(m.param_id, index, old, self.parameters.values[m.param_id], config)
        return None

    def close(self) -> None:
        self.sock.close()
