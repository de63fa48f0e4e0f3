"""A ground station's side of the MAVLink parameter protocol, for `hil replay` (a recording's
parameter changes sent to the build at the states they acted from) and the tests: list, read
and set over UDP to an autopilot's `--gcs udpin:HOST:PORT`."""

from __future__ import annotations

import socket
import struct
import time

from pymavlink.dialects.v20 import common as mavlink2

from protocols.mavlink_codec import COMPONENT_ID, DEFAULT_SYSTEM_ID
from protocols.messages import Node

GCS_SYSTEM_ID = 255  # a ground station's, as MAVProxy's and QGroundControl's defaults
TARGET = (DEFAULT_SYSTEM_ID[Node.AUTOPILOT], COMPONENT_ID)


def float32(value: float) -> float:
    """The value as PARAM_SET carries it."""
    return struct.unpack("<f", struct.pack("<f", value))[0]


class ParameterClient:
    def __init__(self, host: str, port: int) -> None:
        self.address = (host, port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self._mav = mavlink2.MAVLink(None, srcSystem=GCS_SYSTEM_ID, srcComponent=mavlink2.MAV_COMP_ID_MISSIONPLANNER)
        self._parser = mavlink2.MAVLink(None)
        self._parser.robust_parsing = True

    def _send(self, msg: mavlink2.MAVLink_message) -> None:
        self.sock.sendto(msg.pack(self._mav), self.address)

    def _values(self, timeout_s: float) -> list[mavlink2.MAVLink_param_value_message]:
        """PARAM_VALUEs until timeout_s passes with none."""
        out = []
        self.sock.settimeout(timeout_s)
        while True:
            try:
                data, _ = self.sock.recvfrom(65535)
            except TimeoutError:
                return out
            out += [m for m in (self._parser.parse_buffer(data) or []) if m is not None and
                    m.get_type() == "PARAM_VALUE"]

    def set(self, name: str, value: float, timeout_s: float = 2.0) -> float | None:
        """PARAM_SET; the value echoed for `name` (the old one if refused), None if no echo."""
        self._send(mavlink2.MAVLink_param_set_message(*TARGET, name.encode(), value, mavlink2.MAV_PARAM_TYPE_REAL32))
        deadline = time.monotonic() + timeout_s
        while (remaining := deadline - time.monotonic()) > 0:
            for m in self._values(min(remaining, 0.2)):
                if m.param_id == name:
                    return float(m.param_value)
        return None

    def fetch(self, timeout_s: float = 1.0) -> dict[str, tuple[float, int, int]]:
        """PARAM_REQUEST_LIST: name -> (value, index, count)."""
        self._send(mavlink2.MAVLink_param_request_list_message(*TARGET))
        return {m.param_id: (float(m.param_value), m.param_index, m.param_count) for m in self._values(timeout_s)}

    def read(self, name: str = "", index: int = -1, timeout_s: float = 1.0) -> list[tuple[str, float, int]]:
        """PARAM_REQUEST_READ by index (>= 0) or by name: what came back."""
        self._send(mavlink2.MAVLink_param_request_read_message(*TARGET, name.encode(), index))
        return [(m.param_id, float(m.param_value), m.param_index) for m in self._values(timeout_s)]

    def close(self) -> None:
        self.sock.close()
