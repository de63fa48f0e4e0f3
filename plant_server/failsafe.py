"""The plant's failsafe: a policy of the plant server kept apart from its sockets and clocks
(plant_server/server.py decides when, this what).

The failsafe engages when the watchdog gives up on the autopilot (no command for a state within
the timeout, lockstep; the newest command too old, realtime) and clears with the next valid
command. While engaged, the actuator is held at the last valid command ("hold") or centred
("neutral"); a command still queued to act (a modelled delay) answers a state the watchdog gave up
on, so the arbiter drops it and counts it late (plant_server/arbiter.py).
"""

from __future__ import annotations

from dataclasses import dataclass

from plant_server.vehicle import Command

FAILSAFE_POLICIES = ("hold", "neutral")


@dataclass
class Failsafe:
    """Whether the plant is in failsafe, what it then applies, and how often and how long."""

    policy: str = "hold"
    engaged: bool = False
    engagements: int = 0
    steps: int = 0  # periods flown in failsafe (and periods waiting, engaged, for a fresh command)
    last_valid: Command = (0.0, 0.0, 0.0)  # the last command that acted, before the failsafe's

    def __post_init__(self) -> None:
        if self.policy not in FAILSAFE_POLICIES:
            raise ValueError(f"failsafe must be one of {FAILSAFE_POLICIES}, got {self.policy!r}")

    @property
    def command(self) -> Command:
        return self.last_valid if self.policy == "hold" else (0.0, 0.0, 0.0)

    def engage(self) -> bool:
        """A period flown in failsafe; True when this one engages it."""
        self.steps += 1
        if self.engaged:
            return False
        self.engaged = True
        self.engagements += 1
        return True

    def idle(self) -> None:
        """A period with no new command: one more in failsafe if engaged (the failsafe's command holds)."""
        self.steps += self.engaged

    def clear(self) -> bool:
        """A valid command came; True when it clears an engaged failsafe."""
        was, self.engaged = self.engaged, False
        return was
