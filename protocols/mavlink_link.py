"""MAVLink adapter: pymavlink connection strings for transport, MavlinkCodec for bytes.

On UDP this adapter reads and writes the socket itself rather than through pymavlink:
it needs each datagram's source address for the peer binding (protocols/peer_binding.py),
and pymavlink's `udpin` sends every packet to every address that ever wrote to the port,
where the plant's states must go to the bound autopilot only.
"""

from __future__ import annotations

import contextlib
import errno
import operator
import select
import socket

from pymavlink import mavutil

from protocols.link import Ignored, Link, Rejection, Tap
from protocols.mavlink_codec import MavlinkCodec
from protocols.messages import Message, Node, PlantAnnouncement, SwingCommand
from protocols.peer_binding import Address, PeerBinding
from protocols.validate import rejection_reason

DEFAULT_URL = {Node.PLANT: "udpin:127.0.0.1:14560", Node.AUTOPILOT: "udpout:127.0.0.1:14560"}
READ_BYTES = 65535
# A SwingCommand's fields after state_seq, which the wire does not carry (resolved from the echo).
_ECHOED = operator.attrgetter(*SwingCommand.__slots__[1:])


def refuse_a_held_port(url: str) -> None:
    """pymavlink's udpin binds with SO_REUSEADDR, so two plants on one port would both
    listen and share the autopilots' commands. A probe bound without it fails where any
    other socket holds the port: that port is not ours."""
    kind, _, address = url.partition(":")
    if kind not in ("udpin", "udp"):
        return
    host, _, port = address.rpartition(":")
    try:
        number = int(port)
    except ValueError:
        return  # pymavlink says what is wrong with the URL
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.bind((host or "0.0.0.0", number))
    except OSError as exc:
        if exc.errno == errno.EADDRINUSE:
            raise ValueError(f"UDP port {number} on {host or '*'} is held by another process (another rig?): "
                             "give another port (hil rehearse --port N, plant-server --mavlink udpin:HOST:N)") from None
    finally:
        probe.close()


class MavlinkLink(Link):
    transport = "mavlink"

    def __init__(self, role: Node, url: str | None = None, *, tap: Tap | None = None,
                 signing_key: bytes | None = None, require_signed: bool = True,
                 system_id: int | None = None, attitude_every: int = 20,
                 peer_system_id: int | None = None, peer_address: tuple[str, int | None] | None = None) -> None:
        super().__init__(role, tap)
        self.url = DEFAULT_URL[role] if url is None else url
        self.codec = MavlinkCodec(role, system_id, signing_key=signing_key, require_signed=require_signed,
                                  attitude_every=attitude_every)
        refuse_a_held_port(self.url)
        try:
            self.conn = mavutil.mavlink_connection(self.url, source_system=self.codec.system_id,
                                                   autoreconnect=False, robust_parsing=True)
        except Exception as exc:  # pymavlink raises a zoo of types for bad URLs
            raise ValueError(f"cannot open MAVLink connection {self.url!r}: {exc}") from exc
        self._datagram = isinstance(self.conn, mavutil.mavudp)
        self._server = self._datagram and self.conn.udp_server
        self._socket: socket.socket | None = self.conn.port if self._datagram else None
        # udpout: states come from, and commands go to, the resolved destination only.
        self._destination: tuple[str, int] | None = None
        if self._datagram and not self._server and not self.conn.broadcast:
            host, port = self.conn.destination_addr
            self._destination = (socket.gethostbyname(host), port)
            if peer_address is None:
                peer_address = self._destination
        self.binding = PeerBinding(self.codec.system_id, peer_system_id, peer_address)
        self.codec.binding = self.binding
        self.unsent_no_peer = 0  # units the plant had for an autopilot before one was bound
        self._rx_address: Address = None

    def announce(self, full_scale_rad: float, rate_hz: float) -> None:
        super().announce(full_scale_rad, rate_hz)
        self.codec.swing_full_scale_rad = full_scale_rad  # scales HIL_ACTUATOR_CONTROLS
        self.codec.rate_hz = rate_hz

    def _encode(self, message: Message) -> list[bytes]:
        return self.codec.encode(message)

    def _write(self, raw: bytes) -> None:
        if self._destination is not None:  # udpout, as pymavlink's write does it, minus its per-call checks
            with contextlib.suppress(OSError):
                self._socket.sendto(raw, self._destination)
            return
        if not self._server:
            self.conn.write(raw)
            return
        peer = self.binding.peer
        if peer is None or peer.address is None:
            self.unsent_no_peer += 1
            return
        # As pymavlink: a full buffer or a vanished peer loses the datagram; the watchdogs see it.
        with contextlib.suppress(OSError):
            self._socket.sendto(raw, peer.address)

    def _read(self, timeout_s: float) -> bytes | None:
        fd = self.conn.fd
        if fd is not None:
            ready, _, _ = select.select([fd], [], [], timeout_s)
            if not ready:
                return None
        if self._socket is None:
            data = self.conn.recv(READ_BYTES)
            return bytes(data) if data else None
        try:
            data, address = self._socket.recvfrom(READ_BYTES)
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED):
                return None
            raise
        self._rx_address = (address[0], address[1])
        return data or None

    def unbound_report(self) -> str:
        return self.binding.report()

    def _decode(self, raw: bytes) -> list[Message | Rejection | Ignored]:
        self.codec.rx_address = self._rx_address
        items = self.codec.decode_datagram(raw) if self._datagram else self.codec.decode_stream(raw)
        self.counters.take_peer_events(self.codec.peer_events)
        out: list[Message | Rejection | Ignored] = []
        for item in items:
            if isinstance(item, PlantAnnouncement) and self.role is Node.AUTOPILOT \
                    and rejection_reason(item) is None:
                self.codec.swing_full_scale_rad = item.swing_full_scale_rad
                self.codec.rate_hz = item.rate_hz
            elif isinstance(item, SwingCommand):
                found = self.sent_states.by_time(item.state_time_us)
                item = SwingCommand(found[0], *_ECHOED(item)) if found else Rejection("unknown_state_echo", repr(item))
            out.append(item)
        return out

    def _close(self) -> None:
        self.conn.close()
