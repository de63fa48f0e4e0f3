"""The plant core (plant_server/plant.py) for B cases at once, as numpy arrays.

The scalar model with a leading batch axis: state (B, 6), deflections (B, 3), and per-lane
coefficients, couplings' earth rates, actuator, sensor and disturbance parameters. Lanes of
one batch share what changes the shape of the computation (servo kind, which couplings are
on, rate, substeps, delays, attitude source); the campaign runner groups cases by that.
Arithmetic follows the scalar code operation for operation, and each lane's random numbers
come from its own Generator seeded as the scalar run seeds it, in the same order, so a lane
equals `hil simulate` of its case (tests/test_batch_equals_scalar.py, to 1e-9 rad).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from plant_server.disturbance import AXES
from plant_server.plant import is_paper
from plant_server.scenario import Scenario
from plant_server.schedule import SCHEDULED
from plant_server.vehicle import MAX_ABS_PSI_RAD, earth_rate_launch_frame

NOISE_CHUNK = 512  # samples of random numbers drawn per lane at a time


def structure_of(s: Scenario) -> tuple:
    """What lanes of one batch must share."""
    c, a, z = s.coupling, s.actuator, s.sensors
    return (c.inertia, c.kinematic, c.earth_rotation and c.kinematic, s.rate_hz, s.steps, s.physics_substeps,
            a.servo, a.delay_periods, z.enabled, z.attitude if z.enabled else None, z.delay_periods if z.enabled else 0,
            None if s.schedule is None else (s.schedule.time_s, tuple(sorted(s.schedule.values.items()))))


def _col(values: list[float]) -> np.ndarray:
    return np.array(values, dtype=float)


class _LaneNoise:
    """Per lane, the standard normals its scalar run would draw, `width` per sample when
    `enabled`, handed out a sample at a time from chunks."""

    def __init__(self, seeds: list[int], widths: list[int], leading: list[int] | None = None) -> None:
        self.rngs = [np.random.default_rng(s) for s in seeds]
        self.widths = widths
        self.max_width = max(widths) if widths else 0
        self.buffers: list[np.ndarray] = [np.empty((0, w)) for w in widths]
        self.pos = [0] * len(seeds)
        self.leading = [None if not n else rng.standard_normal(n) for rng, n in zip(self.rngs, leading or [])]

    def next(self) -> np.ndarray:
        """(B, max_width): this sample's draws, zero where a lane draws fewer."""
        out = np.zeros((len(self.rngs), self.max_width))
        for i, w in enumerate(self.widths):
            if not w:
                continue
            if self.pos[i] >= len(self.buffers[i]):
                self.buffers[i] = self.rngs[i].standard_normal((NOISE_CHUNK, w))
                self.pos[i] = 0
            out[i, :w] = self.buffers[i][self.pos[i]]
            self.pos[i] += 1
        return out


class BatchPlant:
    def __init__(self, scenarios: list[Scenario]) -> None:
        first = scenarios[0]
        if any(structure_of(s) != structure_of(first) for s in scenarios):
            raise ValueError("the lanes of a batch must share their structure (see structure_of)")
        self.n_lanes = b = len(scenarios)
        self.rate_hz, self.substeps = first.rate_hz, first.physics_substeps
        self.period_s = 1.0 / self.rate_hz
        c = first.coupling
        self.inertia, self.kinematic = c.inertia, c.kinematic
        self.earth = c.kinematic and c.earth_rotation
        v = [s.vehicle for s in scenarios]
        self.a0 = _col([p.pitch_stiffness_per_s2 for p in v])
        self.a1 = _col([p.pitch_damping_per_s for p in v])
        self.bb = _col([p.pitch_control_per_s2 for p in v])
        self.r1 = _col([p.roll_damping_per_s for p in v])
        self.rb = _col([p.roll_control_per_s2 for p in v])
        self.k = _col([1.0 - p.ix_over_ic for p in v])
        er = [earth_rate_launch_frame(s.coupling.launch_azimuth_rad, s.coupling.launch_latitude_rad) if self.earth
              else (0.0, 0.0, 0.0) for s in scenarios]
        self.ex, self.ey, self.ez = (_col([e[i] for e in er]) for i in range(3))
        self.schedule = first.schedule
        self.start_time = _col([s.schedule.start_time_s if s.schedule else 0.0 for s in scenarios])
        # actuator
        a = [s.actuator_config for s in scenarios]
        self.servo = first.actuator.servo
        self.limit = _col([x.swing_limit_rad for x in a])
        self.tau = _col([x.servo_time_constant_s for x in a])
        self.wn = _col([x.servo_natural_frequency_rad_s for x in a])
        self.zeta = _col([x.servo_damping_ratio for x in a])
        self.rate_limit = _col([math.inf if x.rate_limit_rad_s is None else x.rate_limit_rad_s for x in a])
        self.dead_band = _col([x.dead_band_rad for x in a])
        self.paper = np.array([is_paper(x, s.disturbance, s.schedule) for x, s in zip(a, scenarios)])
        # Internally component-major, (3, B) and (6, B): every row is contiguous.
        self.delayed: deque[np.ndarray] = deque([np.zeros((3, b))] * first.actuator.delay_periods)
        self.position = np.zeros((3, b))
        self.velocity = np.zeros((3, b))
        self.previous_applied = np.zeros((3, b))
        self.acting = np.zeros((3, b))  # the command in effect (after the guard and the delay queue)
        # disturbances: per lane and axis (pitch, yaw, roll) parameters
        d = [s.disturbance for s in scenarios]

        def axis_param(name: str) -> np.ndarray:  # (3, B): pitch, yaw, roll
            return np.array([[getattr(getattr(x, axis), name) for x in d] for axis in AXES], dtype=float)

        self.dist = {name: axis_param(name) for name in (
            "step_rad_s2", "step_time_s", "ramp_rad_s3", "ramp_start_s", "gust_amplitude_rad_s2", "gust_start_s",
            "gust_duration_s", "turbulence_rms_rad_s2", "turbulence_time_constant_s")}
        self.disturbed = np.array([x.active for x in d])
        turbulent = [x.active and any(getattr(x, axis).turbulence_rms_rad_s2 for axis in AXES) for x in d]
        self.turbulent = any(turbulent)
        self.turb_decay = np.exp(-1.0 / (self.rate_hz * self.dist["turbulence_time_constant_s"]))
        self.turbulence = np.zeros((3, b))  # (pitch, yaw, roll)
        if self.turbulent:
            self._turb_noise = _LaneNoise([x.seed for x in d], [3 if t else 0 for t in turbulent],
                                          leading=[3 if t else 0 for t in turbulent])
            for i, first_draw in enumerate(self._turb_noise.leading):
                if first_draw is not None:
                    self.turbulence[:, i] = self.dist["turbulence_rms_rad_s2"][:, i] * first_draw
        # sensors
        z = [s.sensors for s in scenarios]
        self.sensing = first.sensors.enabled
        self.attitude_source = first.sensors.attitude
        if self.sensing:
            self.white_sd = _col([x.gyro_noise_density_rad_s_per_rthz * math.sqrt(self.rate_hz) for x in z])
            self.walk_sd = _col([x.gyro_bias_walk_rad_s_per_rts * math.sqrt(self.period_s) for x in z])
            self.quant = _col([x.rate_quantization_rad_s for x in z])
            self.att_noise = _col([x.attitude_noise_rad for x in z])
            self.bias = np.array([[x.gyro_bias_rad_s for x in z]] * 3, dtype=float)
            self.attitude = np.zeros((3, b))
            self._draws = [(3 if x.gyro_noise_density_rad_s_per_rthz * math.sqrt(self.rate_hz) else 0,
                            3 if x.gyro_bias_walk_rad_s_per_rts * math.sqrt(self.period_s) else 0,
                            3 if (x.attitude != "integrated" and x.attitude_noise_rad) else 0) for x in z]
            self._sensor_noise = _LaneNoise([x.seed for x in z], [sum(w) for w in self._draws])
            self.sensor_delay: deque[np.ndarray] = deque()
            self.sensor_delay_periods = first.sensors.delay_periods
        self.x = np.zeros((6, b))
        self.step_index = 0
        self.failed = np.zeros(b, dtype=bool)
        self.errors: list[str | None] = [None] * b
        self.rate_limits = np.zeros((3, b), dtype=bool)
        self.position_limits = np.zeros((3, b), dtype=bool)
        self.applied_rows = np.zeros((3, b))

    # (B, ...) views for the loop around the plant
    @property
    def state(self) -> np.ndarray:
        return self.x.T

    @property
    def applied(self) -> np.ndarray:
        return self.applied_rows.T

    @property
    def rate_limited(self) -> np.ndarray:
        return self.rate_limits.T

    @property
    def position_limited(self) -> np.ndarray:
        return self.position_limits.T

    # -- the vehicle ---------------------------------------------------------------------------
    def _coefficients(self, t_s: float) -> tuple[np.ndarray, ...]:
        out = [self.a0, self.a1, self.bb, self.r1, self.rb]
        if self.schedule is not None:
            tf = self.start_time + t_s
            times = np.asarray(self.schedule.time_s)
            i = np.searchsorted(times, tf, side="right")
            for k, name in enumerate(SCHEDULED):
                column = self.schedule.values.get(name)
                if column is None:
                    continue
                col = np.asarray(column, dtype=float)
                inner = np.clip(i, 1, len(times) - 1)
                t0, t1 = times[inner - 1], times[inner]
                w = (tf - t0) / (t1 - t0)
                value = col[inner - 1] + w * (col[inner] - col[inner - 1])
                out[k] = np.where(i == 0, col[0], np.where(i == len(times), col[-1], value))
        return tuple(out)

    def _accelerations(self, t_s: float) -> np.ndarray | None:
        """(3, B) about (x, y, z) = (roll, yaw, pitch), as Disturbance.body_accelerations."""
        if not self.disturbed.any():
            return None
        d = self.dist
        det = np.zeros((3, self.n_lanes))
        det = det + np.where((d["step_rad_s2"] != 0) & (t_s >= d["step_time_s"]), d["step_rad_s2"], 0.0)
        det = det + np.where((d["ramp_rad_s3"] != 0) & (t_s >= d["ramp_start_s"]),
                             d["ramp_rad_s3"] * (t_s - d["ramp_start_s"]), 0.0)
        amp, start, dur = d["gust_amplitude_rad_s2"], d["gust_start_s"], d["gust_duration_s"]
        inside = (amp != 0) & (dur != 0) & (start <= t_s) & (t_s <= start + dur)
        with np.errstate(divide="ignore", invalid="ignore"):
            gust = 0.5 * amp * (1.0 - np.cos(2.0 * math.pi * (t_s - start) / dur))
        det = det + np.where(inside, gust, 0.0)
        total = det + self.turbulence  # (pitch, yaw, roll)
        total = np.where(self.disturbed, total, 0.0)
        return total[::-1]  # to (x roll, y yaw, z pitch)

    def _args(self, t_s: float) -> tuple:
        return (*self._coefficients(t_s), self._accelerations(t_s))

    def rhs(self, x: np.ndarray, u: np.ndarray, a0: np.ndarray, a1: np.ndarray, b: np.ndarray, r1: np.ndarray,
            rb: np.ndarray, acc: np.ndarray | None) -> np.ndarray:
        """(6, B) d state / dt for state x (6, B) under deflections u (3, B)."""
        phi, psi, theta, wx, wy, wz = x
        d_theta, d_psi, d_phi = u
        if acc is None:  # + 0.0, as the scalar rhs adds its zero default
            dwx = -r1 * wx + rb * d_phi + 0.0
            dwy = -a0 * psi - a1 * wy + b * d_psi + 0.0
            dwz = -a0 * theta - a1 * wz + b * d_theta + 0.0
        else:
            dwx = -r1 * wx + rb * d_phi + acc[0]
            dwy = -a0 * psi - a1 * wy + b * d_psi + acc[1]
            dwz = -a0 * theta - a1 * wz + b * d_theta + acc[2]
        if self.inertia:
            k = self.k
            dwy = dwy + k * wx * wz
            dwz = dwz - k * wx * wy
        if not self.kinematic:
            return np.stack((wx, wy, wz, dwx, dwy, dwz))
        sf, cf = np.sin(phi), np.cos(phi)
        if self.earth:
            ex, ey, ez = self.ex, self.ey, self.ez
            sp, cp = np.sin(psi), np.cos(psi)
            st, ct = np.sin(theta), np.cos(theta)
            wx = wx - (cp * ct * ex + cp * st * ey - sp * ez)
            wy = wy - ((sf * sp * ct - cf * st) * ex + (sf * sp * st + cf * ct) * ey + sf * cp * ez)
            wz = wz - ((cf * sp * ct + sf * st) * ex + (cf * sp * st - sf * ct) * ey + cf * cp * ez)
        along = wy * sf + wz * cf
        return np.stack((wx + np.tan(psi) * along, wy * cf - wz * sf, along / np.cos(psi), dwx, dwy, dwz))

    # -- the actuator ---------------------------------------------------------------------------
    def _dead_band(self, error: np.ndarray) -> np.ndarray:
        band = self.dead_band
        banded = np.where(error > band, error - band, np.where(error < -band, error + band, 0.0))
        return np.where(band <= 0.0, error, banded)

    def _ideal(self, command: np.ndarray, length_s: float | np.ndarray | None = None,
               live: np.ndarray | bool = True) -> np.ndarray:
        """`live` False: a zero-length piece, which the scalar plant skips (no move, no flag)."""
        now = self.position
        pos = np.where(self.dead_band <= 0.0, command, now + self._dead_band(command - now))
        with np.errstate(invalid="ignore"):  # no rate limit (inf) over a zero-length piece: no move either way
            most = self.rate_limit * (self.period_s if length_s is None else length_s)
        over = np.abs(pos - now) > most
        pos = np.where(over, now + np.copysign(most, pos - now), pos)
        self.rate_limits |= over & live
        stop = np.abs(pos) >= self.limit
        pos = np.where(stop, np.copysign(self.limit, pos), pos)
        self.position_limits |= stop & live
        pos = np.where(live, pos, now)
        self.position = pos
        return pos

    def _servo_derivative(self, pos: np.ndarray, vel: np.ndarray, cmd: np.ndarray,
                          live: np.ndarray | bool = True) -> tuple[np.ndarray, np.ndarray]:
        error = self._dead_band(cmd - pos)
        if self.servo == "first_order":
            rate = error / self.tau
            d_vel = np.zeros_like(vel)
        else:
            rate = vel
            d_vel = self.wn * self.wn * error - 2.0 * self.zeta * self.wn * vel
        over = np.abs(rate) > self.rate_limit
        rate = np.where(over, np.copysign(self.rate_limit, rate), rate)
        self.rate_limits |= over & live
        stop = ((pos >= self.limit) & (rate > 0.0)) | ((pos <= -self.limit) & (rate < 0.0))
        rate = np.where(stop, 0.0, rate)
        self.position_limits |= stop & live
        return rate, d_vel

    def _constrain(self, pos: np.ndarray, vel: np.ndarray,
                   live: np.ndarray | bool = True) -> tuple[np.ndarray, np.ndarray]:
        stop = np.abs(pos) >= self.limit
        pos = np.where(stop, np.copysign(self.limit, pos), pos)
        self.position_limits |= stop & live
        vel = np.where(stop & (vel * pos > 0.0), 0.0, vel)
        vel = np.where(np.abs(vel) > self.rate_limit, np.copysign(self.rate_limit, vel), vel)
        return pos, vel

    def _achieved(self, pos: np.ndarray) -> np.ndarray:
        return np.minimum(self.limit, np.maximum(-self.limit, pos))

    # -- sensors ---------------------------------------------------------------------------------
    def measure(self) -> np.ndarray:
        """(B, 6) what each lane's autopilot receives (call once per sample)."""
        if not self.sensing:
            return self.state
        true = self.x
        noise = self._sensor_noise.next()
        white = np.zeros((3, self.n_lanes))
        walk = np.zeros((3, self.n_lanes))
        att = np.zeros((3, self.n_lanes))
        for i, (w, s, a) in enumerate(self._draws):
            o = 0
            if w:
                white[:, i] = noise[i, o:o + 3]
                o += 3
            if s:
                walk[:, i] = noise[i, o:o + 3]
                o += 3
            if a:
                att[:, i] = noise[i, o:o + 3]
        gyro = true[3:] + self.bias + white * self.white_sd
        gyro = np.where(self.quant > 0.0, np.round(gyro / np.where(self.quant > 0, self.quant, 1.0)) * self.quant,
                        gyro)
        self.bias = self.bias + walk * self.walk_sd
        if self.attitude_source == "integrated":
            angles = self.attitude.copy()
            phi, psi = self.attitude[0], self.attitude[1]
            sf, cf = np.sin(phi), np.cos(phi)
            along = gyro[1] * sf + gyro[2] * cf
            rates = np.stack((gyro[0] + np.tan(psi) * along, gyro[1] * cf - gyro[2] * sf, along / np.cos(psi)))
            self.attitude = self.attitude + self.period_s * rates
        else:
            angles = np.where(self.att_noise > 0.0, true[:3] + att * self.att_noise, true[:3])
        measured = np.concatenate((angles, gyro)).T
        if not self.sensor_delay_periods:
            return measured
        if not self.sensor_delay:
            self.sensor_delay.extend([measured] * self.sensor_delay_periods)
        self.sensor_delay.append(measured)
        return self.sensor_delay.popleft()

    # -- one period ------------------------------------------------------------------------------
    def _guard(self, command: np.ndarray) -> np.ndarray:
        """(3, B) commands: non-finite ones hold the last deflection; clamped off the paper path."""
        command = np.where(np.isfinite(command), command, self.previous_applied)
        if not self.paper.all():
            command = np.where(self.paper, command, np.minimum(self.limit, np.maximum(-self.limit, command)))
        return command

    def step(self, command_b3: np.ndarray) -> None:
        """Apply each lane's command (B, 3) for one period (non-finite commands hold the last)."""
        command = self._guard(command_b3.T)
        if self.delayed:
            self.delayed.append(command)
            command = self.delayed.popleft()
        self.acting = command
        self._begin_period()
        h = self.period_s / self.substeps
        t = self.step_index * self.period_s
        x = self.x
        if self.servo == "ideal":
            u = self._ideal(command)
            for i in range(self.substeps):
                t0 = t + i * h
                x = self._rk4(x, u, h, self._args(t0), self._args(t0 + 0.5 * h), self._args(t0 + h))
        else:
            pos, vel = self.position, self.velocity
            for i in range(self.substeps):
                x, pos, vel = self._rk4_servo(t + i * h, x, pos, vel, command, h)
            self.position, self.velocity = pos, vel
            u = self._achieved(pos)
        self._end_period(t, x, u)

    def step_timed(self, actuations: list[list[tuple[float, np.ndarray]]]) -> None:
        """Each lane's (offset_s, command (3,)) taking effect in this period, as Plant.step_timed:
        piece p of every lane is integrated at once, each lane with its own piece length (a
        lane with fewer pieces flies zero-length ones, which change nothing)."""
        b = self.n_lanes
        n_pieces = max((len(a) for a in actuations), default=0)
        period = self.period_s
        bounds = np.full((n_pieces + 2, b), period)
        bounds[0] = 0.0
        commands = np.zeros((n_pieces + 1, 3, b))
        for i, lane in enumerate(actuations):
            for p, (offset, command) in enumerate(lane):
                bounds[p + 1, i] = offset
                commands[p + 1, :, i] = command
        for p in range(1, n_pieces + 1):  # the guard and the clamp, piece by piece, as the scalar
            commands[p] = self._guard(commands[p])
        counts = [len(a) for a in actuations]
        if self.delayed:
            self.delayed.append((bounds, commands, counts))
            queued = self.delayed.popleft()
            if isinstance(queued, np.ndarray):  # from before the first period: nothing arrived
                bounds, commands, counts = np.array([[0.0] * b, [period] * b]), np.zeros((1, 3, b)), [0] * b
            else:
                bounds, commands, counts = queued
            n_pieces = len(commands) - 1
        bounds = np.minimum(period, np.maximum(0.0, bounds))
        bounds = np.maximum.accumulate(bounds, axis=0)
        commands[0] = self.acting
        for i, n in enumerate(counts):  # past a lane's last actuation its command stays in effect
            commands[n + 1:, :, i] = commands[n, :, i]
        self.acting = commands[-1].copy()
        self._begin_period()
        t = self.step_index * period
        x = self.x
        pos, vel = self.position, self.velocity
        u = self.applied_rows
        for p in range(n_pieces + 1):
            length = bounds[p + 1] - bounds[p]
            live = length > 0.0
            h = length / self.substeps
            t_piece = t + bounds[p]
            if self.servo == "ideal":
                u = self._ideal(commands[p], length, live)
                for i in range(self.substeps):
                    t0 = t_piece + i * h
                    x = self._rk4(x, u, h, self._args(t0), self._args(t0 + 0.5 * h), self._args(t0 + h))
            else:
                for i in range(self.substeps):
                    x, pos, vel = self._rk4_servo(t_piece + i * h, x, pos, vel, commands[p], h, live)
        if self.servo != "ideal":
            self.position, self.velocity = pos, vel
            u = self._achieved(pos)
        self._end_period(t, x, u)

    def _begin_period(self) -> None:
        self.rate_limits = np.zeros((3, self.n_lanes), dtype=bool)
        self.position_limits = np.zeros((3, self.n_lanes), dtype=bool)

    def _end_period(self, t: float, x: np.ndarray, u: np.ndarray) -> None:
        if self.turbulent:
            e = self._turb_noise.next()[:, :3].T
            rms = self.dist["turbulence_rms_rad_s2"]
            d = self.turb_decay
            self.turbulence = d * self.turbulence + np.sqrt(1.0 - d * d) * rms * e
        bad = ~np.isfinite(x).all(axis=0) | (np.abs(x[1]) > MAX_ABS_PSI_RAD)
        if bad.any():
            for i in np.nonzero(bad & ~self.failed)[0]:
                self.errors[i] = (f"left the model's domain in the period from t = {t:.4f} s "
                                  f"(step {self.step_index}): psi {x[1, i]:.3f} rad")
            self.failed |= bad
        if self.failed.any():
            x = np.where(self.failed, self.x, x)  # a failed lane stays where it was
        self.x = x
        self.applied_rows = u
        self.previous_applied = u
        self.step_index += 1

    def _rk4(self, x: np.ndarray, u: np.ndarray, h: float, start: tuple, middle: tuple, end: tuple) -> np.ndarray:
        h2 = 0.5 * h
        a = self.rhs(x, u, *start)
        b = self.rhs(x + h2 * a, u, *middle)
        c = self.rhs(x + h2 * b, u, *middle)
        d = self.rhs(x + h * c, u, *end)
        h6 = h / 6.0
        return x + h6 * (a + 2.0 * (b + c) + d)

    def _rk4_servo(self, t: float | np.ndarray, x: np.ndarray, pos: np.ndarray, vel: np.ndarray, cmd: np.ndarray,
                   h: float | np.ndarray, live: np.ndarray | bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        def f(tk: float | np.ndarray, xk: np.ndarray, pk: np.ndarray, vk: np.ndarray) -> tuple[np.ndarray, ...]:
            dx = self.rhs(xk, self._achieved(pk), *self._args(tk))
            dp, dv = self._servo_derivative(pk, vk, cmd, live)
            return dx, dp, dv

        h2 = 0.5 * h
        k1 = f(t, x, pos, vel)
        k2 = f(t + h2, x + h2 * k1[0], pos + h2 * k1[1], vel + h2 * k1[2])
        k3 = f(t + h2, x + h2 * k2[0], pos + h2 * k2[1], vel + h2 * k2[2])
        k4 = f(t + h, x + h * k3[0], pos + h * k3[1], vel + h * k3[2])
        h6 = h / 6.0

        def combine(a: np.ndarray, j: int) -> np.ndarray:
            return a + h6 * (k1[j] + 2.0 * (k2[j] + k3[j]) + k4[j])

        new_pos, new_vel = self._constrain(combine(pos, 1), combine(vel, 2), live)
        return combine(x, 0), new_pos, new_vel
