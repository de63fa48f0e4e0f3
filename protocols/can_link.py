"""CAN adapter: a python-can bus for transport, CanCodec for frames.

Bus configuration follows python-can: explicit arguments win, then python-can's own
sources (can.rc, $CAN_INTERFACE / $CAN_CHANNEL / $CAN_BITRATE, ~/.canrc and the other
config files), then this rig's defaults, socketcan on vcan0.
"""

from __future__ import annotations

import errno
import os
import struct
from collections import deque
from dataclasses import replace
from typing import Any

import can

from protocols.can_codec import (
    CAN_EFF_FLAG,
    CAN_ERR_FLAG,
    CAN_RTR_FLAG,
    SEQ_MODULUS,
    CanCodec,
    pack_frame,
    unpack_frame,
)
from protocols.link import Ignored, Link, Rejection, Tap
from protocols.messages import Message, Node, SwingCommand

DEFAULT_INTERFACE = "socketcan"
DEFAULT_CHANNEL = "vcan0"


def bus_config(interface: str | None = None, channel: str | None = None, bitrate: int | None = None,
               **extra: Any) -> dict[str, Any]:
    given = {k: v for k, v in (("interface", interface), ("channel", channel), ("bitrate", bitrate)) if v is not None}
    given |= extra
    try:
        config = dict(can.util.load_config(config=given))
    except can.exceptions.CanInterfaceNotImplementedError as exc:
        if "interface" in given or os.environ.get("CAN_INTERFACE"):
            raise ValueError(str(exc)) from None
        # Nothing anywhere names an interface: python-can refuses, this rig defaults.
        config = dict(can.util.load_config(config={"interface": DEFAULT_INTERFACE, **given}))
    if config.get("channel") is None and config.get("interface") == DEFAULT_INTERFACE:
        config["channel"] = DEFAULT_CHANNEL  # other interfaces keep python-can's own default
    return config


NO_SOCKETCAN = ("this kernel has no SocketCAN (AF_CAN): run the rig in the project's VM (tools/vcan-vm CMD ...), "
                "on a machine whose kernel has CAN (then: modprobe vcan), or over another python-can interface "
                "(--can-interface pcan, kvaser, slcan, ...)")


def refuse_missing_socketcan(interface: str | None) -> None:
    """Raise ValueError(NO_SOCKETCAN) where SocketCAN is asked for and the kernel has none."""
    import socket

    if bus_config(interface).get("interface") != "socketcan":
        return
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except AttributeError:
        raise ValueError(NO_SOCKETCAN) from None
    except OSError as exc:
        if exc.errno == errno.EAFNOSUPPORT:
            raise ValueError(NO_SOCKETCAN) from None


def vcan0_available(channel: str = "vcan0") -> bool:
    """True where a SocketCAN interface of that name exists (and this process may bind it)."""
    import socket

    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
            s.bind((channel,))
        return True
    except (OSError, AttributeError):
        return False


def frame_of(msg: can.Message) -> bytes:
    """A python-can message as a SocketCAN can_frame image."""
    can_id = msg.arbitration_id
    if msg.is_extended_id:
        can_id |= CAN_EFF_FLAG
    if msg.is_remote_frame:
        can_id |= CAN_RTR_FLAG
    if msg.is_error_frame:
        can_id |= CAN_ERR_FLAG
    return pack_frame(can_id, bytes(msg.data)[:8])


class OwnFrames:
    """The frames this node wrote recently, so that a bus which loops them back (python-can's
    udp_multicast, which cannot turn that off) does not count them as another sender's.

    Matched on the whole frame (id and data) and claimed once each, so a rogue that copies
    our id with other data is still counted as unexpected."""

    def __init__(self, capacity: int = 1024) -> None:
        self._frames: deque[bytes] = deque(maxlen=capacity)

    def wrote(self, frame: bytes) -> None:
        self._frames.append(frame)

    def claim(self, frame: bytes) -> bool:
        """True (once) when frame is one this node wrote and has not yet seen come back (they come
        back in order, so the search from the oldest usually stops at once)."""
        try:
            self._frames.remove(frame)
        except ValueError:
            return False
        return True


# python-can interfaces that hand a node its own frames back and cannot be told not to.
ECHOING_INTERFACES = frozenset({"udp_multicast"})


class CanLink(Link):
    transport = "can"
    guidance_carries_time = False  # PLANT_GUIDANCE has no room for it: sent in order instead

    def __init__(self, role: Node | None, *, tap: Tap | None = None, interface: str | None = None,
                 channel: str | None = None, bitrate: int | None = None, bus: can.BusABC | None = None,
                 **bus_kwargs: Any) -> None:
        super().__init__(role, tap)
        self.monitor = role is None
        self.codec = CanCodec(role)
        self.config = bus_config(interface, channel, bitrate, **bus_kwargs) if bus is None else {}
        try:
            self.bus = bus if bus is not None else can.Bus(**self.config)
        except OSError as exc:
            if exc.errno == errno.EAFNOSUPPORT:
                raise ValueError(NO_SOCKETCAN) from exc
            raise ValueError(f"cannot open CAN bus {self.config}: {exc}") from exc
        except (can.CanError, ValueError, ImportError) as exc:
            raise ValueError(f"cannot open CAN bus {self.config}: {exc}") from exc
        interface = self.config.get("interface") or getattr(self.bus, "interface", None)
        self.own_frames = OwnFrames() if interface in ECHOING_INTERFACES else None

    def announce(self, full_scale_rad: float, rate_hz: float) -> None:
        # PLANT_STATUS carries the full scale as a float32: enforce what the autopilot is told.
        full_scale_rad = float(struct.unpack("<f", struct.pack("<f", full_scale_rad))[0])
        super().announce(full_scale_rad, rate_hz)
        self.codec.swing_full_scale_rad = full_scale_rad  # sent in PLANT_STATUS
        self.deflection_step_rad = self.codec.deflection_step_rad
        self.codec.rate_hz = rate_hz

    def _encode(self, message: Message) -> list[bytes]:
        if self.monitor:
            raise RuntimeError("a bus monitor does not send")
        return self.codec.encode(message)

    def _write(self, raw: bytes) -> None:
        can_id, _, data = unpack_frame(raw)
        if self.own_frames is not None:
            self.own_frames.wrote(raw)
        self.bus.send(can.Message(arbitration_id=can_id & 0x1FFFFFFF, data=data,
                                  is_extended_id=bool(can_id & CAN_EFF_FLAG)))

    def _read(self, timeout_s: float) -> bytes | None:
        msg = self.bus.recv(timeout_s)
        return None if msg is None else frame_of(msg)

    def _decode(self, raw: bytes) -> list[Message | Rejection | Ignored]:
        if self.own_frames is not None and self.own_frames.claim(raw):
            return [Ignored("own_echo")]
        items = self.codec.decode(raw)
        self.counters.take_peer_events(self.codec.peer_events)
        out: list[Message | Rejection | Ignored] = []
        for item in items:
            if isinstance(item, SwingCommand):
                found = self.resolve_echo(item.state_seq, None, SEQ_MODULUS)
                item = replace(item, state_seq=found[0], state_time_us=found[1]) if found else \
                    Rejection("unknown_state_echo", repr(item))
            out.append(item)
        return out

    def _close(self) -> None:
        self.bus.shutdown()
