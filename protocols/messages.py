"""Transport-neutral messages between the plant and the autopilot, in SI units.

These are the contract. The MAVLink and CAN mappings (`mavlink_codec.py`,
`can_codec.py`, `hil.dbc`) say how each travels; nothing else should need to know.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum, IntFlag


class Node(IntEnum):
    PLANT = 1
    AUTOPILOT = 2

    @property
    def peer(self) -> Node:
        return Node.AUTOPILOT if self is Node.PLANT else Node.PLANT


class Mode(IntEnum):
    INIT = 0
    WAITING = 1  # up, waiting for its peer
    RUNNING = 2
    FAILSAFE = 3  # peer traffic stale: failsafe applied
    STOPPED = 4


class Health(IntEnum):
    OK = 0
    DEGRADED = 1
    FAULT = 2


class StateFlags(IntFlag):
    NONE = 0
    FAILSAFE = 1  # the plant is applying its failsafe command
    SATURATED = 2  # an actuator was at its limit during the last period
    LOCKSTEP = 4  # the plant waits for the command answering this state
    CLIPPED = 8  # a value did not fit the wire's range and was clipped (CAN)


class CommandFlags(IntFlag):
    NONE = 0
    FAILSAFE = 1  # the autopilot's attitude input is stale; this is its failsafe output
    CLIPPED = 2  # a deflection was clipped to the announced full scale


@dataclass(frozen=True, slots=True)
class VehicleState:
    """Sample `seq` of the vehicle, published by the plant at the loop rate."""

    seq: int
    sim_time_us: int
    phi_rad: float
    psi_rad: float
    theta_rad: float
    w_x_rad_s: float
    w_y_rad_s: float
    w_z_rad_s: float
    flags: int = 0

    @property
    def angles_rad(self) -> tuple[float, float, float]:
        """(pitch theta, yaw psi, roll phi): the autopilot's channel order."""
        return (self.theta_rad, self.psi_rad, self.phi_rad)


@dataclass(frozen=True, slots=True)
class Guidance:
    """Reference angles the autopilot tracks (sent before the first state, then repeated).

    `from_time_us`: the first state it applies to is the first whose `sim_time_us` is at
    least this (0: at once). The plant sends the flight's step this way ahead of T-0 while the
    countdown's guidance (the initial attitude) is in effect; an autopilot tracks, for each
    state, the guidance with the latest `from_time_us` not after the state's time.
    """

    pitch_rad: float
    yaw_rad: float
    roll_rad: float
    from_time_us: int = 0

    def as_tuple(self) -> tuple[float, float, float]:
        return (self.pitch_rad, self.yaw_rad, self.roll_rad)


@dataclass(frozen=True, slots=True)
class SwingCommand:
    """Swing angles answering the state (`state_seq`, `state_time_us`)."""

    state_seq: int
    state_time_us: int
    delta_theta_rad: float
    delta_psi_rad: float
    delta_phi_rad: float
    compute_time_us: int = 0  # the autopilot's own computation time for this answer
    flags: int = 0

    @property
    def deltas_rad(self) -> tuple[float, float, float]:
        return (self.delta_theta_rad, self.delta_psi_rad, self.delta_phi_rad)


@dataclass(frozen=True, slots=True)
class Heartbeat:
    node: Node
    mode: Mode
    health: Health


@dataclass(frozen=True, slots=True)
class PlantAnnouncement:
    """What the plant tells the autopilot about the loop: command full scale and rate."""

    swing_full_scale_rad: float
    rate_hz: float


@dataclass(frozen=True, slots=True)
class Counters:
    """A node's own link counters, sent with its heartbeat (wrapping at 16 bits on the wire)."""

    node: Node
    tx_count: int
    rx_count: int
    rejected_count: int


@dataclass(frozen=True, slots=True)
class ParameterValue:
    """One of the autopilot's parameters as it reports them to the plant (autopilot/parameters.py):
    the whole list when a run is announced, then each change a ground station made, just before
    the first answer it acts on. Only an autopilot with a ground-station link (--gcs) sends them."""

    name: str
    value: float
    index: int
    count: int


Message = VehicleState | Guidance | SwingCommand | Heartbeat | PlantAnnouncement | Counters | ParameterValue
MESSAGE_TYPES: tuple[type, ...] = (VehicleState, Guidance, SwingCommand, Heartbeat, PlantAnnouncement, Counters,
                                   ParameterValue)
