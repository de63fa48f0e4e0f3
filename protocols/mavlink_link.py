"""MAVLink adapter: pymavlink connection strings for transport, MavlinkCodec for bytes."""

from __future__ import annotations

import select
from dataclasses import replace

from pymavlink import mavutil

from protocols.link import Ignored, Link, Rejection, Tap
from protocols.mavlink_codec import MavlinkCodec
from protocols.messages import Message, Node, PlantAnnouncement, SwingCommand
from protocols.validate import rejection_reason

DEFAULT_URL = {Node.PLANT: "udpin:127.0.0.1:14560", Node.AUTOPILOT: "udpout:127.0.0.1:14560"}
READ_BYTES = 65535


class MavlinkLink(Link):
    transport = "mavlink"

    def __init__(self, role: Node, url: str | None = None, *, tap: Tap | None = None,
                 signing_key: bytes | None = None, require_signed: bool = True,
                 system_id: int | None = None, attitude_every: int = 20) -> None:
        super().__init__(role, tap)
        self.url = DEFAULT_URL[role] if url is None else url
        self.codec = MavlinkCodec(role, system_id, signing_key=signing_key, require_signed=require_signed,
                                  attitude_every=attitude_every)
        try:
            self.conn = mavutil.mavlink_connection(self.url, source_system=self.codec.system_id,
                                                   autoreconnect=False, robust_parsing=True)
        except Exception as exc:  # pymavlink raises a zoo of types for bad URLs
            raise ValueError(f"cannot open MAVLink connection {self.url!r}: {exc}") from exc
        self._datagram = isinstance(self.conn, mavutil.mavudp)

    def announce(self, full_scale_rad: float, rate_hz: float) -> None:
        super().announce(full_scale_rad, rate_hz)
        self.codec.swing_full_scale_rad = full_scale_rad  # scales HIL_ACTUATOR_CONTROLS
        self.codec.rate_hz = rate_hz

    def _encode(self, message: Message) -> list[bytes]:
        return self.codec.encode(message)

    def _write(self, raw: bytes) -> None:
        self.conn.write(raw)

    def _read(self, timeout_s: float) -> bytes | None:
        fd = self.conn.fd
        if fd is not None:
            ready, _, _ = select.select([fd], [], [], timeout_s)
            if not ready:
                return None
        data = self.conn.recv(READ_BYTES)
        return bytes(data) if data else None

    def _decode(self, raw: bytes) -> list[Message | Rejection | Ignored]:
        items = self.codec.decode_datagram(raw) if self._datagram else self.codec.decode_stream(raw)
        self.counters.take_peer_events(self.codec.peer_events)
        out: list[Message | Rejection | Ignored] = []
        for item in items:
            if isinstance(item, PlantAnnouncement) and self.role is Node.AUTOPILOT \
                    and rejection_reason(item) is None:
                self.codec.swing_full_scale_rad = item.swing_full_scale_rad
                self.codec.rate_hz = item.rate_hz
            elif isinstance(item, SwingCommand):
                found = self.resolve_echo(None, item.state_time_us)
                item = replace(item, state_seq=found[0]) if found else Rejection("unknown_state_echo", repr(item))
            out.append(item)
        return out

    def _close(self) -> None:
        self.conn.close()
