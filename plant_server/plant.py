"""The plant core: vehicle state, sim time, actuators, sensors, disturbances and the
coefficient schedule. Stepping only, no I/O, no clocks.

A period is flown piecewise when commands take effect inside it (`step_timed`): before
each command's offset the one already in effect acts, after it the new one, each piece with
`substeps` RK4 steps of its own length; the servo's rate limit and dead band act per piece,
while the sensors measure and the turbulence advances once per period.

The offline simulator and the plant server both drive one of these, one control
period at a time, so what is tested offline is what runs against the autopilot.

With every realism effect off (the paper presets) a step is exactly the frozen model's
`advance` under the clipped command. Otherwise each RK4 stage sees the coefficients and
disturbances of its own instant, and a dynamic servo's states are integrated with the
vehicle's, so the nozzle moves within the period.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

from plant_server.actuator import ActuatorConfig, Servos, SwingLimiter
from plant_server.disturbance import Disturbance, DisturbanceConfig
from plant_server.schedule import CoefficientSchedule
from plant_server.sensors import SensorConfig, Sensors
from plant_server.vehicle import (
    ZERO_STATE,
    Command,
    ModelDomainError,
    Rhs,
    State,
    VehicleModel,
    advance,
    check_domain,
    rk4_step_staged,
)


def is_paper(actuator: ActuatorConfig, disturbance: DisturbanceConfig, schedule: CoefficientSchedule | None) -> bool:
    """Every realism effect off: a step is the frozen model's `advance` under the clipped command."""
    return actuator.is_paper and not disturbance.active and schedule is None


@dataclass
class Plant:
    model: VehicleModel
    rate_hz: float
    swing_limit_rad: float
    substeps: int = 1
    state: State = ZERO_STATE
    step_index: int = 0
    actuator: ActuatorConfig | None = None  # None: ideal, at swing_limit_rad
    sensors: SensorConfig = field(default_factory=SensorConfig)
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    schedule: CoefficientSchedule | None = None

    def __post_init__(self) -> None:
        if not self.rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {self.rate_hz!r}")
        if self.substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {self.substeps!r}")
        if self.actuator is None:
            self.actuator = ActuatorConfig(swing_limit_rad=self.swing_limit_rad)
        self.limiter = SwingLimiter(self.actuator.swing_limit_rad)
        self.period_s = 1.0 / self.rate_hz
        self.applied: Command = (0.0, 0.0, 0.0)  # achieved deflection at the end of the last period
        self.commanded: Command = (0.0, 0.0, 0.0)  # the command in effect at the end of the last period
        self._acting: Command = (0.0, 0.0, 0.0)  # after the guard and the delay queue: what the servo follows
        self.paper = is_paper(self.actuator, self.disturbance, self.schedule)
        self.servos = Servos(self.actuator)
        self._finite = SwingLimiter(math.inf)  # the general path's guard against NaN and inf
        self._disturbance = Disturbance(self.disturbance, self.rate_hz) if self.disturbance.active else None
        self._sensors = Sensors(self.sensors, self.rate_hz, self.state) if self.sensors.enabled else None

    @property
    def time_s(self) -> float:
        # Derived from the index so time never drifts by accumulated rounding.
        return self.step_index * self.period_s

    @property
    def saturation_counts(self) -> dict[str, int]:
        """Periods each channel spent at its position limit."""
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
        if self.paper:
            lim = self.limiter.limit_rad
            return [False] * 3, [abs(a) >= lim for a in self.applied]
        return list(self.servos.rate_limited), list(self.servos.position_limited)

    def measure(self) -> State:
        """What the autopilot receives for the current sample (call once per sample)."""
        return self.state if self._sensors is None else self._sensors.measure(self.state)

    def step(self, command: Command) -> State:
        """Apply `command` for one control period and return the new (true) state."""
        self.commanded = command
        try:
            if self.paper:
                self.applied = self._acting = self.limiter(command)
                self.state = advance(self.model, self.state, self.applied, self.period_s, self.substeps)
            else:
                self._step_general(((0.0, command),))
        except ModelDomainError as exc:
            self._domain_error(exc)
        self.step_index += 1
        return self.state

    def step_timed(self, actuations: Sequence[tuple[float, Command]]) -> State:
        """Fly one control period in which each (offset_s, command) takes effect at its offset
        (ascending, within [0, period)); before the first, the command already in effect acts.
        `step(c)` is `step_timed([(0.0, c)])`, bit for bit."""
        if len(actuations) == 1 and actuations[0][0] <= 0.0:
            return self.step(actuations[0][1])
        if actuations:
            self.commanded = actuations[-1][1]
        try:
            if self.paper:
                self._step_paper_pieces(actuations)
            else:
                self._step_general(actuations)
        except ModelDomainError as exc:
            self._domain_error(exc)
        self.step_index += 1
        return self.state

    def _pieces(self, acting: Command,
                actuations: Sequence[tuple[float, Command]]) -> list[tuple[float, float, Command]]:
        """(start_s, length_s, command) of each stretch of the period with one command acting."""
        period = self.period_s
        out = []
        start, command = 0.0, acting
        for offset, new in actuations:
            offset = min(period, max(0.0, offset))
            if offset > start:
                out.append((start, offset - start, command))
                start = offset
            command = new
        if period > start:
            out.append((start, period - start, command))
        return out

    def _step_paper_pieces(self, actuations: Sequence[tuple[float, Command]]) -> None:
        state = self.state
        limited = [(offset, self.limiter(command)) for offset, command in actuations]
        for _, length, command in self._pieces(self._acting, limited):
            state = advance(self.model, state, command, length, self.substeps)
        if limited:
            self._acting = limited[-1][1]
        self.state = state
        self.applied = self._acting

    def _domain_error(self, exc: ModelDomainError) -> None:
        s = self.state
        raise ModelDomainError(
            f"{exc}, in the period from t = {self.time_s:.4f} s (step {self.step_index}) with state "
            f"phi/psi/theta {s[0]:.4f}/{s[1]:.4f}/{s[2]:.4f} rad, w_x/w_y/w_z {s[3]:.4f}/{s[4]:.4f}/{s[5]:.4f} "
            f"rad/s, swing {self.applied[0]:.4g}/{self.applied[1]:.4g}/{self.applied[2]:.4g} rad") from None

    # -- the general path -----------------------------------------------------------------
    def _args_at(self, t_s: float) -> tuple[float, ...]:
        """The rhs's extra arguments at run time t: coefficients, then accelerations."""
        p = self.model.params
        coeffs = (p.pitch_stiffness_per_s2, p.pitch_damping_per_s, p.pitch_control_per_s2, p.roll_damping_per_s,
                  p.roll_control_per_s2) if self.schedule is None else self.schedule.coefficients(p, t_s)
        acc = (0.0, 0.0, 0.0) if self._disturbance is None else self._disturbance.body_accelerations(t_s)
        return coeffs + acc

    def _step_general(self, actuations: Sequence[tuple[float, Command]]) -> None:
        rhs = self.model.rhs
        servos = self.servos
        due = servos.delayed([(offset, self._finite(command)) for offset, command in actuations])
        servos.begin_period()
        t = self.time_s
        state = self.state
        deflection = self.applied
        ideal = self.actuator.servo == "ideal"
        if not ideal:
            pos, vel = list(servos.position_rad), list(servos.velocity_rad_s)
        for start, length, cmd in self._pieces(self._acting, due):
            h = length / self.substeps
            t_piece = t + start
            if ideal:
                deflection = servos.ideal_step(cmd, length)
                for i in range(self.substeps):
                    t0 = t_piece + i * h
                    state = rk4_step_staged(rhs, state, deflection, h, self._args_at(t0),
                                            self._args_at(t0 + 0.5 * h), self._args_at(t0 + h))
            else:
                for i in range(self.substeps):
                    state, pos, vel = _rk4_with_servos(rhs, servos, t_piece + i * h, state, pos, vel, cmd, h,
                                                       self._args_at)
        if due:
            self._acting = due[-1][1]
        if not ideal:
            servos.position_rad, servos.velocity_rad_s = pos, vel
            deflection = servos.achieved(pos)
        servos.end_period()
        if self._disturbance is not None:
            self._disturbance.advance()
        check_domain(state)
        self.state = state
        self.applied = deflection


def _rk4_with_servos(rhs: Rhs, servos: Servos, t: float, x: State, pos: list[float], vel: list[float],
                     cmd: Command, h: float, args_at: object) -> tuple[State, list[float], list[float]]:
    """One RK4 step of the vehicle and the servos together (12 states)."""

    def f(tk: float, xk: tuple[float, ...], pk: tuple[float, ...], vk: tuple[float, ...]):
        dx = rhs(xk, servos.achieved(pk), *args_at(tk))  # type: ignore[operator]
        dp, dv = servos.derivative(pk, vk, cmd)
        return dx, dp, dv

    def shift(a: tuple[float, ...] | list[float], k: tuple[float, ...] | list[float], s: float) -> tuple[float, ...]:
        return tuple(ai + s * ki for ai, ki in zip(a, k))

    h2 = 0.5 * h
    k1 = f(t, x, tuple(pos), tuple(vel))
    k2 = f(t + h2, shift(x, k1[0], h2), shift(pos, k1[1], h2), shift(vel, k1[2], h2))
    k3 = f(t + h2, shift(x, k2[0], h2), shift(pos, k2[1], h2), shift(vel, k2[2], h2))
    k4 = f(t + h, shift(x, k3[0], h), shift(pos, k3[1], h), shift(vel, k3[2], h))
    h6 = h / 6.0

    def combine(a: tuple[float, ...] | list[float], j: int) -> list[float]:
        return [ai + h6 * (p + 2.0 * (q + r) + s) for ai, p, q, r, s in zip(a, k1[j], k2[j], k3[j], k4[j])]

    new_x = combine(x, 0)
    new_pos, new_vel = combine(pos, 1), combine(vel, 2)
    servos.constrain(new_pos, new_vel)
    return (new_x[0], new_x[1], new_x[2], new_x[3], new_x[4], new_x[5]), new_pos, new_vel
