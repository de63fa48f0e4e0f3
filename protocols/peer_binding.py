"""Which MAVLink peer this end obeys: one bound (system id, component id, address).

A UDP port takes datagrams from anyone on the host, so the sender of a packet is not
its authority. The plant binds to the first autopilot whose HEARTBEAT arrives (any
MAV_TYPE but a ground station's, any system id but the plant's own), or only to the one
named by `--autopilot-sysid` / `--autopilot-address`; the autopilot binds to the first
plant heartbeat (MAV_TYPE_ROCKET) from the address it was told to talk to. From then on
every message from another sender is refused as `unexpected_sender`: counted, recorded,
never acted on. A heartbeat from the bound system and component at a new address
re-binds (an autopilot restarted on another UDP port), unless the address was fixed.

With signing on, the codec verifies signatures before this check, so the identity the
binding compares is one only the key holder can claim.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from protocols.link import Rejection
from protocols.messages import Heartbeat, Message

Address = tuple[str, int] | None  # None: a stream transport (serial, TCP), one peer by construction


@dataclass(frozen=True)
class Peer:
    system_id: int
    component_id: int
    address: Address

    def __str__(self) -> str:
        where = "" if self.address is None else f" at {self.address[0]}:{self.address[1]}"
        return f"system {self.system_id} component {self.component_id}{where}"


def parse_address(text: str) -> tuple[str, int | None]:
    """'HOST', 'HOST:PORT' or '[V6]:PORT' as given to --autopilot-address (HOST alone: any port of
    that host; a bare IPv6 address is always a host). Numeric addresses only, in their canonical
    spelling, as the socket reports the sender's."""
    import ipaddress

    def numeric(host: str) -> bool:
        try:
            ipaddress.ip_address(host)
        except ValueError:
            return False
        return True

    if numeric(text):
        return str(ipaddress.ip_address(text)), None
    host, sep, port = text.rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if not sep or not numeric(host) or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--autopilot-address wants HOST or HOST:PORT (an IP address), got {text!r}")
    return str(ipaddress.ip_address(host)), int(port)


@dataclass
class PeerBinding:
    """Decides per received message whether its sender is the bound peer."""

    own_system_id: int
    expect_system_id: int | None = None
    expect_address: tuple[str, int | None] | None = None  # port None: any port of that host
    peer: Peer | None = None
    rebinds: int = 0
    # Heartbeats that could not bind, for the "no autopilot" message: text -> count.
    ignored: Counter[str] = field(default_factory=Counter)
    signing_refusals: int = 0  # heartbeats refused by the signature check, before any binding

    def candidate_problem(self, sender: Peer, mav_type: int | None) -> str | None:
        """Why a heartbeat from `sender` cannot bind (None: it can)."""
        if sender.system_id == self.own_system_id:
            return f"system id {sender.system_id} is this node's own"
        if self.expect_system_id is not None and sender.system_id != self.expect_system_id:
            return f"expected system id {self.expect_system_id}"
        if self.expect_address is not None and sender.address is not None:
            host, port = self.expect_address
            if sender.address[0] != host:
                return f"expected host {host}"
            if port is not None and sender.address[1] != port:
                return f"expected address {host}:{port}"
        if mav_type is not None and mav_type in _NEVER_A_PEER:
            return f"MAV_TYPE {mav_type} ({_NEVER_A_PEER[mav_type]}) never commands the loop"
        return None

    def admit(self, sender: Peer, message: Message, mav_type: int | None = None) -> Rejection | None:
        """None if `message` from `sender` may be acted on; else the rejection."""
        bound = self.peer
        if bound is not None and sender == bound:
            return None
        if isinstance(message, Heartbeat):
            problem = self.candidate_problem(sender, mav_type)
            if problem is None:
                if bound is None:
                    self.peer = sender
                    return None
                if (sender.system_id, sender.component_id) == (bound.system_id, bound.component_id) \
                        and (self.expect_address is None or self.expect_address[1] is None):
                    self.peer = sender  # the same node restarted on a new port
                    self.rebinds += 1
                    return None
                problem = f"bound to {bound}"
            self.ignored[f"HEARTBEAT (MAV_TYPE {mav_type}) from {sender}: {problem}"] += 1
            return Rejection("unexpected_sender", f"HEARTBEAT from {sender}: {problem}")
        why = "no peer bound yet" if bound is None else f"bound to {bound}"
        return Rejection("unexpected_sender", f"{type(message).__name__} from {sender}: {why}")

    def refused_by_signing(self, sender: Peer, mav_type: int | None, reason: str) -> None:
        """A heartbeat the signature check refused ("unsigned", "bad_signature", "replay"):
        heard, so the timeout message must not say nothing was."""
        self.signing_refusals += 1
        self.ignored[f"HEARTBEAT (MAV_TYPE {mav_type}) from {sender}: refused as {reason}"] += 1

    def report(self) -> str:
        """What was heard and refused, most frequent first (for a timeout message)."""
        if not self.ignored:
            return "no heartbeat heard at all"
        heard = "; ".join(f"{text} (x{n})" for text, n in self.ignored.most_common(5))
        if self.signing_refusals:
            heard += ("; signing is on at this end (a key from $HIL_MAVLINK_KEY or --signing-key-file): give the "
                      "peer the same key, or run both ends unsigned (plant-server and autopilot --no-signing, "
                      "or unset HIL_MAVLINK_KEY; hil rehearse --no-signing)")
        return heard


# A ground station (MAVProxy, QGroundControl) heartbeats on the same port; binding it
# as the autopilot would hand it the loop.
_NEVER_A_PEER = {6: "a ground station"}
