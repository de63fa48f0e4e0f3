"""The plant core: vehicle state, sim time, actuator limits. Stepping only, no I/O.

The offline simulator and the plant server both drive one of these, one control
period at a time, so what is tested offline is what runs against the autopilot.
"""

from __future__ import annotations

from dataclasses import dataclass

from plant_server.actuator import SwingLimiter
from plant_server.vehicle import ZERO_STATE, Command, ModelDomainError, State, VehicleModel, advance


@dataclass
class Plant:
    model: VehicleModel
    rate_hz: float
    swing_limit_rad: float
    substeps: int = 1
    state: State = ZERO_STATE
    step_index: int = 0

    def __post_init__(self) -> None:
        if not self.rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {self.rate_hz!r}")
        if self.substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {self.substeps!r}")
        self.limiter = SwingLimiter(self.swing_limit_rad)
        self.period_s = 1.0 / self.rate_hz
        self.applied: Command = (0.0, 0.0, 0.0)

    @property
    def time_s(self) -> float:
        # Derived from the index so time never drifts by accumulated rounding.
        return self.step_index * self.period_s

    def step(self, command: Command) -> State:
        """Apply `command` (saturated) for one control period and return the new state."""
        self.applied = self.limiter(command)
        try:
            self.state = advance(self.model, self.state, self.applied, self.period_s, self.substeps)
        except ModelDomainError as exc:
            s = self.state
            raise ModelDomainError(
                f"{exc}, in the period from t = {self.time_s:.4f} s (step {self.step_index}) with state "
                f"phi/psi/theta {s[0]:.4f}/{s[1]:.4f}/{s[2]:.4f} rad, w_x/w_y/w_z {s[3]:.4f}/{s[4]:.4f}/{s[5]:.4f} "
                f"rad/s, swing {self.applied[0]:.4g}/{self.applied[1]:.4g}/{self.applied[2]:.4g} rad") from None
        self.step_index += 1
        return self.state
