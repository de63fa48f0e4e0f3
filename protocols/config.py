"""Choosing and opening a link from configuration (CLI flags or a config file)."""

from __future__ import annotations

import argparse
from dataclasses import dataclass

from protocols.link import Link, Tap
from protocols.mavlink_signing import load_key
from protocols.messages import Node
from rig_support.cli_types import positive_int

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
    # MAVLink, plant side: obey only this autopilot (else the first whose heartbeat arrives).
    peer_system_id: int | None = None
    peer_address: tuple[str, int | None] | None = None  # port None: any port of that host
    signing: bool = True  # False: unsigned whatever key the environment holds

    def __post_init__(self) -> None:
        if self.transport not in TRANSPORTS:
            raise ValueError(f"transport must be one of {TRANSPORTS}, got {self.transport!r}")


def add_link_arguments(p: argparse.ArgumentParser, default_url: str) -> None:
    """The link flags both processes take (they must mean the same on both ends)."""
    p.add_argument("--transport", choices=TRANSPORTS, default="mavlink")
    p.add_argument("--mavlink", metavar="URL", help=f"pymavlink connection string (default {default_url})")
    p.add_argument("--signing-key-file", metavar="FILE", help="MAVLink 2 signing key (else $HIL_MAVLINK_KEY)")
    p.add_argument("--allow-unsigned", action="store_true", help="with a key: accept (and count) unsigned packets")
    p.add_argument("--no-signing", action="store_true",
                   help="an unsigned MAVLink link: ignore $HIL_MAVLINK_KEY (for a peer that does not sign)")
    p.add_argument("--can-interface", help="python-can interface (default: python-can config, then socketcan)")
    p.add_argument("--can-channel", help="python-can channel (default: python-can config, then vcan0)")
    p.add_argument("--can-bitrate", type=positive_int)
    p.add_argument("--fault", action="append", default=[], metavar="DIR:KIND=VALUE",
                   help="link-layer fault on this end, e.g. rx:drop=0.1, tx:delay=2ms+-1ms, rx:stall=0.5@1 "
                   "(repeatable; see protocols/faults.py)")
    p.add_argument("--fault-seed", type=int, default=None, help="seed of the fault generator")


def link_config(args: argparse.Namespace) -> LinkConfig:
    if args.no_signing and args.signing_key_file:
        raise ValueError("--no-signing and --signing-key-file contradict each other: give one")
    return LinkConfig(args.transport, args.mavlink, args.signing_key_file, args.allow_unsigned,
                      args.can_interface, args.can_channel, args.can_bitrate, signing=not args.no_signing)


def open_link(role: Node | None, config: LinkConfig, tap: Tap | None = None) -> Link:
    """Open the configured link for `role` (None: listen-only monitor, CAN only)."""
    if config.transport == "mavlink":
        from protocols.mavlink_link import MavlinkLink

        if role is None:
            raise ValueError("a listen-only monitor is available on CAN only")
        key = load_key(config.signing_key_file) if config.signing else None
        return MavlinkLink(role, config.mavlink_url, tap=tap, signing_key=key,
                           require_signed=not config.allow_unsigned, peer_system_id=config.peer_system_id,
                           peer_address=config.peer_address)
    from protocols.can_link import CanLink

    return CanLink(role, tap=tap, interface=config.can_interface, channel=config.can_channel,
                   bitrate=config.can_bitrate)
