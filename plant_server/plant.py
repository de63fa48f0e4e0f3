"""The plant core: vehicle state, sim time, actuators, sensors, disturbances and the
coefficient schedule. Stepping only, no I/O, no clocks.

A period is flown piecewise when commands take effect inside it (`step_timed`): before
each command's offset the one already in effect acts, after it the new one, each piece with
`substeps` RK4 steps of its own length; the servo's rate limit and dead band act per piece,
while the sensors measure and the turbulence advances once per period.

The offline simulator and the plant server both drive one of these, one control
period at a time, so what is tested offline is what runs against the autopilot.

The period itself is one kernel (plant_server/period.py) that the batch engine's lanes fly
too; this class is its shell: the guard against non-finite commands, the transport delay's
arrivals (a ring of periods), the counts of limited periods, the sensors' and turbulence's
random numbers.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from plant_server.actuator import ActuatorConfig, Servos, SwingLimiter
from plant_server.disturbance import NO_DISTURBANCE, Disturbance, DisturbanceConfig
from plant_server.flex import NO_MODE_SCHEDULE, NO_STRUCTURE, Structure, modes_at, sensed
from plant_server.period import FlexState, Frame, fly_period
from plant_server.schedule import NO_SCHEDULE, CoefficientSchedule
from plant_server.sensors import SensorConfig, Sensors
from plant_server.vehicle import (
    ZERO_STATE,
    Command,
    ModelDomainError,
    State,
    VehicleModel,
    check_domain,
    coefficients_of,
)


def is_paper(actuator: ActuatorConfig, disturbance: DisturbanceConfig, schedule: CoefficientSchedule | None) -> bool:
    """Every realism effect off: the paper's loop (a clipped command held over the period)."""
    return actuator.is_paper and not disturbance.active and schedule is None


@dataclass
class Plant:
    model: VehicleModel
    rate_hz: float
    # The servo, its position limit (the swing limit of every run, the paper's ideal actuator's
    # too) included: the one place the limit is said.
    actuator: ActuatorConfig = field(default_factory=ActuatorConfig)
    substeps: int = 1
    state: State = ZERO_STATE
    step_index: int = 0
    sensors: SensorConfig = field(default_factory=SensorConfig)
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    schedule: CoefficientSchedule | None = None
    structure: Structure = NO_STRUCTURE  # bending modes and slosh (plant_server/flex.py)

    def __post_init__(self) -> None:
        if not self.rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {self.rate_hz!r}")
        if self.substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {self.substeps!r}")
        self.limiter = SwingLimiter(self.actuator.swing_limit_rad)
        self.period_s = 1.0 / self.rate_hz
        self.applied: Command = (0.0, 0.0, 0.0)  # achieved deflection at the end of the last period
        self.commanded: Command = (0.0, 0.0, 0.0)  # the command in effect at the end of the last period
        self._acting: Command = (0.0, 0.0, 0.0)  # after the guard and the transport delay: what the servo follows
        self.paper = is_paper(self.actuator, self.disturbance, self.schedule)
        self.servos = Servos(self.actuator)
        self._finite = SwingLimiter(math.inf)  # the general path's guard against NaN and inf
        self._disturbance = Disturbance(self.disturbance, self.rate_hz) if self.disturbance.active else None
        self._sensors = Sensors(self.sensors, self.rate_hz, self.state) if self.sensors.enabled else None
        # What the period kernel takes, fixed for the run.
        self._coefficients = coefficients_of(self.model)
        self._schedule = NO_SCHEDULE if self.schedule is None else self.schedule.table
        self._start_time_s = 0.0 if self.schedule is None else self.schedule.start_time_s
        self._modes = self.structure.numbers
        entries = {} if self.schedule is None else self.schedule.mode_values
        self._mode_schedule = self.structure.scheduled(len(self.schedule.time_s), entries) if entries \
            else NO_MODE_SCHEDULE
        self._frame = Frame(self.period_s, self.substeps, self.servos.kind, self.servos.numbers,
                            self.model.coupling.inertia, self.model.coupling.kinematic, self._coefficients,
                            self._start_time_s, self._schedule, self._disturbance is not None,
                            NO_DISTURBANCE if self._disturbance is None else self._disturbance.numbers,
                            self._modes, self._mode_schedule)
        self._modes_now = np.zeros_like(self._modes)
        self._modal_state = np.zeros(2 * len(self._modes))  # per mode: displacement, its rate
        self._flex = FlexState(self._modal_state, self._modes_now, np.zeros((5, len(self._modal_state))))
        self._offsets = np.zeros(4)
        self._commands = np.zeros((4, 3))
        # Compile (or load from the cache) now, not in the first period of a paced loop (on a
        # copy of the structure's states: the period moves them in place). Later periods call
        # what was compiled directly (rig_support/jit.py), for the arguments as they will be: the
        # state and the servo's as the kernel returns them (a state set from outside is a tuple,
        # which the entry converts or refuses), the arrays this plant's own, never replaced by
        # another dtype or shape (`modal_state` is read only). Should the kernel's outputs differ
        # in type from the warm-up's inputs, nothing was compiled for them and numba dispatches.
        self.state = tuple(float(v) for v in self.state)
        warm_up = self._arguments(self.state, 0, 0.0)
        warm_up = (*warm_up[:-1], self._flex._replace(q=self._modal_state.copy()))
        state, servo, _, _ = fly_period(*warm_up)
        self._period = fly_period.specialised(state, servo, *warm_up[2:])

    @property
    def swing_limit_rad(self) -> float:
        return self.actuator.swing_limit_rad

    @property
    def modal_state(self) -> np.ndarray:
        """The structure's states (per mode: displacement, its rate), moved in place each period."""
        return self._modal_state

    def _arguments(self, state: State, n_commands: int, t_s: float) -> tuple:
        sv = self.servos
        dist = self._disturbance
        turbulence = (0.0, 0.0, 0.0) if dist is None else dist.turbulence
        # The servos' state and the arrivals as plain tuples of ServoState's and Arrivals' fields
        # (plant_server/period.py: cheaper than named ones, each period).
        return (state, (sv.position_rad, sv.velocity_rad_s, self._acting), (n_commands, self._offsets, self._commands),
                t_s, turbulence, self._frame, self._flex)

    @property
    def time_s(self) -> float:
        # Derived from the index so time never drifts by accumulated rounding.
        return self.step_index * self.period_s

    @property
    def saturation_counts(self) -> dict[str, int]:
        """Periods each channel spent at its position limit (the paper's loop: clipped commands)."""
        return dict(self.limiter.saturation_counts if self.paper else self.servos.position_limited_periods)

    @property
    def rate_limit_counts(self) -> dict[str, int]:
        return dict(self.servos.rate_limited_periods)

    @property
    def non_finite_counts(self) -> dict[str, int]:
        return dict((self.limiter if self.paper else self._finite).non_finite_counts)

    @property
    def limits_active(self) -> tuple[list[bool], list[bool]]:
        """(rate limited, position limited) per channel during the last period."""
        return self.servos.rate_limited, self.servos.position_limited

    def preview(self, command: Command) -> Command:
        """What the plant's guard would make of `command`, counting nothing and keeping its state
        (the offline loop's last answer, which never acts)."""
        return (self.limiter if self.paper else self._finite).peek(command)

    def measure(self) -> State:
        """What the autopilot receives for the current sample (call once per sample)."""
        at_sensor = self.state
        if len(self._modes):  # a rigid plant's sample pays for no structure
            modes = modes_at(self._start_time_s + self.time_s, self._modes, self._schedule.time_s,
                             self._mode_schedule, self._modes_now)
            at_sensor = sensed(self.state, modes, self.modal_state)
        return at_sensor if self._sensors is None else self._sensors.measure(at_sensor)

    def step(self, command: Command) -> State:
        """Apply `command` for one control period and return the new (true) state."""
        return self.step_timed(((0.0, command),))

    def step_timed(self, actuations: Sequence[tuple[float, Command]]) -> State:
        """Fly one control period in which each (offset_s, command) takes effect at its offset
        (ascending, within [0, period)); before the first, the command already in effect acts."""
        if actuations:
            self.commanded = actuations[-1][1]
        guard = self.limiter if self.paper else self._finite
        due = self.servos.delayed(self.step_index, [(offset, guard(command)) for offset, command in actuations])
        n = len(due)
        if n > len(self._offsets):
            self._offsets, self._commands = np.zeros(n), np.zeros((n, 3))
        for j, (offset, command) in enumerate(due):
            self._offsets[j] = offset
            self._commands[j] = command
        sv = self.servos
        try:
            state, servo, applied, limited = self._period(*self._arguments(self.state, n, self.time_s))
            sv.position_rad, sv.velocity_rad_s, self._acting = servo
            sv.end_period(limited)
            if self._disturbance is not None:
                self._disturbance.advance()
            check_domain(state)
        except ModelDomainError as exc:
            self._domain_error(exc)
        self.state = state
        self.applied = applied
        self.step_index += 1
        return self.state

    def _domain_error(self, exc: ModelDomainError) -> None:
        s = self.state
        raise ModelDomainError(
            f"{exc}, in the period from t = {self.time_s:.4f} s (step {self.step_index}) with state "
            f"phi/psi/theta {s[0]:.4f}/{s[1]:.4f}/{s[2]:.4f} rad, w_x/w_y/w_z {s[3]:.4f}/{s[4]:.4f}/{s[5]:.4f} "
            f"rad/s, swing {self.applied[0]:.4g}/{self.applied[1]:.4g}/{self.applied[2]:.4g} rad") from None
