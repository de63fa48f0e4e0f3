"""Choosing and opening a link from configuration (CLI flags or a config file)."""

from __future__ import annotations

from dataclasses import dataclass

from protocols.link import Link, Tap
from protocols.mavlink_signing import load_key
from protocols.messages import Node

TRANSPORTS = ("mavlink", "can")


@dataclass(frozen=True)
class LinkConfig:
    transport: str = "mavlink"
    mavlink_url: str | None = None  # pymavlink connection string; None: the role's default
    signing_key_file: str | None = None  # else $HIL_MAVLINK_KEY; no key, no signing
    allow_unsigned: bool = False  # with a key: accept (but count) unsigned packets
    can_interface: str | None = None  # None: python-can config, then socketcan
    can_channel: str | None = None  # None: python-can config, then vcan0
    can_bitrate: int | None = None

    def __post_init__(self) -> None:
        if self.transport not in TRANSPORTS:
            raise ValueError(f"transport must be one of {TRANSPORTS}, got {self.transport!r}")


def open_link(role: Node | None, config: LinkConfig, tap: Tap | None = None) -> Link:
    """Open the configured link for `role` (None: listen-only monitor, CAN only)."""
    if config.transport == "mavlink":
        from protocols.mavlink_link import MavlinkLink

        if role is None:
            raise ValueError("a listen-only monitor is available on CAN only")
        key = load_key(config.signing_key_file)
        return MavlinkLink(role, config.mavlink_url, tap=tap, signing_key=key,
                           require_signed=not config.allow_unsigned)
    from protocols.can_link import CanLink

    return CanLink(role, tap=tap, interface=config.can_interface, channel=config.can_channel,
                   bitrate=config.can_bitrate)
