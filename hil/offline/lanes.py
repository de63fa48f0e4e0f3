"""The batch engine's lane loop: the offline closed loop (hil/offline/simulate.py) for many
cases, compiled, over the same kernels the plant and the autopilot run.

Per lane, first its countdown (the vehicle held, the controllers answering on the initial
attitude, their answers never acting); then per sample k, in the order of the scalar loop: the
true angles are kept for the
metrics; the sensors measure (`sense`, with the lane's pre-drawn standard normals); the
controller answers (`pd_law` / `fuzzy_law`, per channel); the command is guarded (a
non-finite channel holds its last value) and clipped to the swing limit; and the period is
flown (`period`) with the commands that take effect in it; at the end, the lane's step
metrics (`step_metric_numbers`). Random numbers are drawn outside,
per lane from its own seeds in the scalar run's order, so a lane is its case alone
(tests/test_batch_equals_scalar.py ties them to 1e-9).

This is the one module that imports both the plant's and the controllers' kernels.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from autopilot.filters import cascade
from autopilot.fuzzy import FuzzyState, fuzzy_law
from autopilot.pd import PDState, pd_law
from logs.step_metrics import step_metric_numbers
from plant_server.actuator import ServoNumbers, arrival_period, limits_of
from plant_server.disturbance import AxisNumbers, Disturbances, stationary_turbulence, turbulence_step
from plant_server.flex import modes_at, sensed
from plant_server.period import Arrivals, FlexState, Frame, ServoState, period
from plant_server.schedule import ScheduleTable
from plant_server.sensors import delayed, sense
from plant_server.vehicle import in_domain
from rig_support.axes import ANGLE_OF, PHI, PSI, THETA, channel_angles
from rig_support.jit import compiled, kernel
from rig_support.swing import guarded

PD, FUZZY = 0, 1


@kernel
def _row3(a: np.ndarray, i: int) -> tuple[float, float, float]:
    return (a[i, 0], a[i, 1], a[i, 2])


@kernel
def _servo(a: np.ndarray, i: int) -> ServoNumbers:
    return ServoNumbers(a[i, 0], a[i, 1], a[i, 2], a[i, 3], a[i, 4], a[i, 5])


@kernel
def _coefficients(a: np.ndarray, i: int) -> tuple[float, ...]:
    return (a[i, 0], a[i, 1], a[i, 2], a[i, 3], a[i, 4], a[i, 5], a[i, 6], a[i, 7], a[i, 8])


@kernel
def _axis(r: np.ndarray, j: int) -> AxisNumbers:
    return AxisNumbers(r[j, 0], r[j, 1], r[j, 2], r[j, 3], r[j, 4], r[j, 5], r[j, 6], r[j, 7], r[j, 8])


@kernel
def _disturbance(a: np.ndarray, i: int) -> Disturbances:
    """Lane i's disturbance: dist is (lanes, axis, AXIS_FIELDS)."""
    return (_axis(a[i], 0), _axis(a[i], 1), _axis(a[i], 2))


@kernel
def _measure(x: tuple[float, ...], t_s: float, sample: int, i: int, lane_modes: np.ndarray, times: np.ndarray,
             lane_schedule: np.ndarray, modes_now: np.ndarray, modal_state: np.ndarray, sensing: bool,
             bias: tuple[float, float, float], attitude: tuple[float, float, float], sensor_draws: np.ndarray,
             sn: tuple[float, float, float, float], integrated: bool, period_s: float, sensor_delay: int,
             measured: np.ndarray) -> tuple[tuple[float, ...], tuple[float, float, float], tuple[float, float, float]]:
    """What the autopilot receives for sample `sample` (the countdown's first): the sensor station's
    state at flight time t_s (the schedule's clock: its start time plus the periods flown) through
    the sensors and their delay; the sensors' next bias and attitude."""
    m = sensed(x, modes_at(t_s, lane_modes, times, lane_schedule, modes_now), modal_state)
    if sensing:
        m, bias, attitude = sense(m, bias, attitude, sensor_draws[i, sample], sn, integrated, period_s)
        if sensor_delay:
            m = delayed(measured, sample, sensor_delay, m)
    return m, bias, attitude


@kernel
def _filtered(m: tuple[float, ...], filtered: bool, lane_filters: np.ndarray,
              filter_state: np.ndarray) -> tuple[float, float, float]:
    """The channels' angles (pitch, yaw, roll) after their structural filters."""
    y0, y1, y2 = channel_angles(m)
    if filtered:
        y0 = cascade(lane_filters[0], filter_state[0], y0)
        y1 = cascade(lane_filters[1], filter_state[1], y1)
        y2 = cascade(lane_filters[2], filter_state[2], y2)
    return y0, y1, y2


@kernel
def _control(controller: int, pd: tuple[float, float, float, bool], ec: np.ndarray, rc: np.ndarray,
             table: np.ndarray, pd_states: tuple[PDState, PDState, PDState],
             fuzzy_states: tuple[FuzzyState, FuzzyState, FuzzyState], ref: tuple[float, float, float],
             y: tuple[float, float, float], period_s: float) -> tuple[tuple[float, float, float],
                                                                    tuple[PDState, PDState, PDState],
                                                                    tuple[FuzzyState, FuzzyState, FuzzyState]]:
    """The three channels' answers (pitch, yaw, roll) and the controllers' states after, each in
    its law's own shape (the one in use moves; the other stays as it was)."""
    if controller == PD:
        kp, kd, tau, on_measurement = pd
        u0, s0 = pd_law(kp, kd, tau, on_measurement, pd_states[0], ref[0], y[0], period_s)
        u1, s1 = pd_law(kp, kd, tau, on_measurement, pd_states[1], ref[1], y[1], period_s)
        u2, s2 = pd_law(kp, kd, tau, on_measurement, pd_states[2], ref[2], y[2], period_s)
        return (u0, u1, u2), (s0, s1, s2), fuzzy_states
    u0, f0 = fuzzy_law(ec, rc, table, fuzzy_states[0], ref[0], y[0], period_s)
    u1, f1 = fuzzy_law(ec, rc, table, fuzzy_states[1], ref[1], y[1], period_s)
    u2, f2 = fuzzy_law(ec, rc, table, fuzzy_states[2], ref[2], y[2], period_s)
    return (u0, u1, u2), pd_states, (f0, f1, f2)


class LaneModel(NamedTuple):
    """The lanes' vehicle, servo, schedule and structure: one row per lane, where they differ."""

    period_s: float
    substeps: int
    servo_kind: int  # SERVO_KINDS' index
    inertia: bool
    kinematic: bool
    coefficients: np.ndarray  # (lanes, COEFFICIENTS)
    servo: np.ndarray  # (lanes, ServoNumbers)
    start_time_s: np.ndarray  # (lanes,): each lane's flight time at its run's start
    times: np.ndarray  # the coefficient schedule (ScheduleTable), shared
    values: np.ndarray
    scheduled: np.ndarray
    modes: np.ndarray  # (lanes, modes, MODE_COLUMNS)
    mode_schedule: np.ndarray  # (lanes, times, modes, MODE_COLUMNS), or empty


class LaneDisturbance(NamedTuple):
    disturbed: np.ndarray  # (lanes,) bool
    numbers: np.ndarray  # (lanes, axis, AXIS_FIELDS)
    decay: np.ndarray  # (lanes, 3)
    rms: np.ndarray  # (lanes, 3)
    draws: np.ndarray  # (lanes, n, 3) standard normals of the turbulence (or (lanes, 1, 3) unread)


class LaneSensors(NamedTuple):
    enabled: bool
    integrated: bool
    delay_periods: int
    numbers: np.ndarray  # (lanes, sensor_numbers)
    bias0_rad_s: np.ndarray  # (lanes,)
    draws: np.ndarray  # (lanes, countdown + n, width) standard normals, in the scalar run's order
    countdowns: np.ndarray  # (lanes,) periods of the terminal count before T-0


class LaneTiming(NamedTuple):
    actuator_delay_periods: int
    timed: bool  # a modelled command delay: the commands acting in each period are listed
    counts: np.ndarray  # (lanes, n): commands acting in period k
    offsets_s: np.ndarray  # (lanes, n, most): their offsets into it
    seqs: np.ndarray  # (lanes, n, most): the states they answer


class LaneControl(NamedTuple):
    controller: int  # PD or FUZZY
    reference: np.ndarray  # (lanes, 3): pitch, yaw, roll
    pd_numbers: np.ndarray  # (lanes, PDGains.numbers)
    error_centers: np.ndarray  # (lanes, 7)
    rate_centers: np.ndarray  # (lanes, 7)
    table: np.ndarray  # TABLE I
    filters: np.ndarray  # (lanes, 3, sections, 5): per channel (pitch, yaw, roll)
    filtered: bool


class LaneScratch(NamedTuple):
    """Space a lane works in (a compiled driver allocates nothing)."""

    measured: np.ndarray  # the sensor delay's history
    answers: np.ndarray  # (n, 3)
    offsets: np.ndarray
    commands: np.ndarray
    modal_state: np.ndarray
    work: np.ndarray
    filter_state: np.ndarray
    modes_now: np.ndarray


class LaneOutputs(NamedTuple):
    metrics: np.ndarray  # (lanes, 3, METRIC_NAMES)
    peak: np.ndarray  # (lanes,)
    rate_periods: np.ndarray  # (lanes, 3)
    stop_periods: np.ndarray  # (lanes, 3)
    failed_at: np.ndarray  # (lanes,): the period it left the model's domain, or -1
    failed_psi: np.ndarray  # (lanes,)
    bend_start: int
    bend_width: int
    bending: np.ndarray  # (lanes, 2, windows)


@kernel
def fly_lane(i: int, n: int, t_s: np.ndarray, model: LaneModel, disturbance: LaneDisturbance,
             sensors: LaneSensors, timing: LaneTiming, control: LaneControl, scratch: LaneScratch,
             angles: np.ndarray, out: LaneOutputs) -> None:
    """Fly lane i for n samples (after its countdown), writing its row of `out`. `angles` is the
    lane's (n, 3) trajectory. out.bending[i]: per window of bend_width first differences from
    bend_start, the sum of the squared first differences of the sent less the true pitch and yaw
    angle (logs/structure_growth.py), when it has windows."""
    period_s, substeps, servo_kind, inertia, kinematic = (model.period_s, model.substeps, model.servo_kind,
                                                          model.inertia, model.kinematic)
    times, values, scheduled, start_time_s = model.times, model.values, model.scheduled, model.start_time_s
    disturbed, dist, decay, rms, turbulence_draws = (disturbance.disturbed, disturbance.numbers, disturbance.decay,
                                                     disturbance.rms, disturbance.draws)
    sensing, integrated, sensor_delay, sensor_numbers, bias0, sensor_draws = (
        sensors.enabled, sensors.integrated, sensors.delay_periods, sensors.numbers, sensors.bias0_rad_s,
        sensors.draws)
    actuator_delay, timed, act_n, act_offset, act_seq = (timing.actuator_delay_periods, timing.timed, timing.counts,
                                                         timing.offsets_s, timing.seqs)
    controller, table, filters, filtered = control.controller, control.table, control.filters, control.filtered
    measured, answers, offsets, commands = scratch.measured, scratch.answers, scratch.offsets, scratch.commands
    modal_state, work, filter_state, modes_now = scratch.modal_state, scratch.work, scratch.filter_state, \
        scratch.modes_now
    bending, bend_start, bend_width = out.bending, out.bend_start, out.bend_width
    sv = _servo(model.servo, i)
    lane_disturbed = disturbed[i]
    lane_modes = model.modes[i]
    lane_schedule = model.mode_schedule[i]  # (times, modes, columns), or none
    frame = Frame(period_s, substeps, servo_kind, sv, inertia, kinematic, _coefficients(model.coefficients, i),
                  start_time_s[i], ScheduleTable(times, values, scheduled), lane_disturbed, _disturbance(dist, i),
                  lane_modes, lane_schedule)
    flex = FlexState(modal_state, modes_now, work)
    dec, rm = _row3(decay, i), _row3(rms, i)
    turbulence = (0.0, 0.0, 0.0)
    if lane_disturbed and (rm[0] != 0.0 or rm[1] != 0.0 or rm[2] != 0.0):
        turbulence = stationary_turbulence(rm, _row3(turbulence_draws[i], 0))
        turbulent = True
    else:
        turbulent = False
    sn = (sensor_numbers[i, 0], sensor_numbers[i, 1], sensor_numbers[i, 2], sensor_numbers[i, 3])
    b0 = bias0[i]
    bias = (b0, b0, b0)
    ref = _row3(control.reference, i)  # pitch, yaw, roll
    row = control.pd_numbers[i]  # PDGains.numbers
    pd = (row[0], row[1], row[2], row[3] != 0.0)
    ec, rc = control.error_centers[i], control.rate_centers[i]
    limit = sv.limit_rad
    modal_state[:] = 0.0
    filter_state[:] = 0.0
    x = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    bend_windows = bending.shape[2]
    bend_pitch = bend_yaw = 0.0  # the last sample's sent less true angles
    attitude = (0.0, 0.0, 0.0)
    servo = ServoState((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    pd_states = (PDState(0.0, 0.0, 0.0), PDState(0.0, 0.0, 0.0), PDState(0.0, 0.0, 0.0))
    fuzzy_states = (FuzzyState(0.0), FuzzyState(0.0), FuzzyState(0.0))
    last = (0.0, 0.0, 0.0)
    cd = sensors.countdowns[i]
    held = channel_angles(x)
    for j in range(cd):
        # The terminal count, as hil simulate flies it: the vehicle held at run time 0, the
        # autopilot answering on the initial attitude; its answers never act.
        m, bias, attitude = _measure(x, start_time_s[i], j, i, lane_modes, times, lane_schedule, modes_now,
                                     modal_state, sensing, bias, attitude, sensor_draws, sn, integrated, period_s,
                                     sensor_delay, measured)
        _, pd_states, fuzzy_states = _control(controller, pd, ec, rc, table, pd_states, fuzzy_states, held,
                                              _filtered(m, filtered, filters[i], filter_state), period_s)
    rate0 = rate1 = rate2 = stop0 = stop1 = stop2 = 0
    top = 0.0
    for k in range(n):
        angles[k, PHI], angles[k, PSI], angles[k, THETA] = x[PHI], x[PSI], x[THETA]
        m, bias, attitude = _measure(x, start_time_s[i] + k * period_s, cd + k, i, lane_modes, times,
                                     lane_schedule, modes_now, modal_state, sensing, bias, attitude, sensor_draws, sn,
                                     integrated, period_s, sensor_delay, measured)
        if bend_windows:
            dp, dy = m[THETA] - x[THETA], m[PSI] - x[PSI]
            j = k - 1 - bend_start  # the first difference between samples k - 1 and k
            if k >= 1 and j >= 0 and j < bend_windows * bend_width:
                w = j // bend_width
                bending[i, 0, w] += (dp - bend_pitch) ** 2
                bending[i, 1, w] += (dy - bend_yaw) ** 2
            bend_pitch, bend_yaw = dp, dy
        u, pd_states, fuzzy_states = _control(controller, pd, ec, rc, table, pd_states, fuzzy_states, ref,
                                              _filtered(m, filtered, filters[i], filter_state), period_s)
        last = (guarded(u[0], last[0], limit)[0], guarded(u[1], last[1], limit)[0],
                guarded(u[2], last[2], limit)[0])
        answers[k, 0], answers[k, 1], answers[k, 2] = last[0], last[1], last[2]
        if k + 1 == n:
            break
        arrived = arrival_period(k, actuator_delay)
        count = 0
        if arrived >= 0:
            if timed:
                count = act_n[i, arrived]
                for j in range(count):
                    offsets[j] = act_offset[i, arrived, j]
                    s = act_seq[i, arrived, j]
                    commands[j, 0], commands[j, 1], commands[j, 2] = answers[s, 0], answers[s, 1], answers[s, 2]
            else:
                count = 1
                offsets[0] = 0.0
                commands[0, 0], commands[0, 1], commands[0, 2] = answers[arrived, 0], answers[arrived, 1], \
                    answers[arrived, 2]
        x, (position, velocity, acting), deflection, limited = period(
            x, servo, Arrivals(count, offsets, commands), k * period_s, turbulence, frame, flex)
        servo = ServoState(position, velocity, acting)
        if limited:
            rate, stop = limits_of(limited)
            rate0, rate1, rate2 = rate0 + rate[0], rate1 + rate[1], rate2 + rate[2]
            stop0, stop1, stop2 = stop0 + stop[0], stop1 + stop[1], stop2 + stop[2]
        top = max(top, abs(deflection[0]), abs(deflection[1]), abs(deflection[2]))
        if turbulent:
            turbulence = turbulence_step(turbulence, dec, rm, _row3(turbulence_draws[i], k + 1))
        if not in_domain(x):
            out.failed_at[i] = k
            out.failed_psi[i] = x[PSI]
            return
    out.peak[i] = top
    out.rate_periods[i, 0], out.rate_periods[i, 1], out.rate_periods[i, 2] = rate0, rate1, rate2
    out.stop_periods[i, 0], out.stop_periods[i, 1], out.stop_periods[i, 2] = stop0, stop1, stop2
    for ci in range(3):
        numbers = step_metric_numbers(t_s, angles[:, ANGLE_OF[ci]], ref[ci])
        for q in range(len(numbers)):
            out.metrics[i, ci, q] = numbers[q]


@compiled
def fly_lanes(n_lanes: int, n: int, t_s: np.ndarray, model: LaneModel, disturbance: LaneDisturbance,
              sensors: LaneSensors, timing: LaneTiming, control: LaneControl, scratch: LaneScratch,
              angles: np.ndarray, keep: bool, out: LaneOutputs) -> None:
    """Every lane of a block, one after the other (a lane's numbers stay in cache). With
    `keep`, angles is (n_lanes, n, 3) and keeps every trajectory; else (1, n, 3), reused."""
    for i in range(n_lanes):
        fly_lane(i, n, t_s, model, disturbance, sensors, timing, control, scratch, angles[i if keep else 0], out)
