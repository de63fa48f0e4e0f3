"""`hil simulate` for B cases at once: each case a lane of the compiled lane loop
(hil/offline/lanes.py), over the kernels the plant and the autopilot run; metrics per lane.

This module is the lane loop's shell: it lays the lanes' numbers out as arrays, draws each
lane's random numbers from its own seeds in the scalar run's order (sensors, turbulence, the
modelled command delay), hands the loop blocks of lanes, and turns its outputs into rows.
Memory is bounded in the number of cases, not in the run's length: a block's random numbers are
drawn when it flies (one block of BLOCK_LANES at a time), the step metrics are computed in the
loop, lane by lane, and the true angles (n x B x 3 floats) are kept only when asked. A block's
draws hold every sample of its run: with sensors (up to 9 draws a sample) and turbulence (3),
about 18 + 6 MB per second of flight at 1 kHz, so a 60 s run needs some 1.5 GB.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from autopilot.attitude import AutopilotConfig
from autopilot.filters import IDENTITY
from autopilot.fuzzy import TABLE_I
from hil.offline.lanes import (
    FUZZY,
    PD,
    LaneControl,
    LaneDisturbance,
    LaneModel,
    LaneOutputs,
    LaneScratch,
    LaneSensors,
    LaneTiming,
    fly_lanes,
)
from logs.step_metrics import METRIC_NAMES
from logs.structure_growth import fitted_rate_per_s, windows
from plant_server.actuator import SERVO_KINDS, servo_numbers
from plant_server.command_timing import ModelledTiming
from plant_server.disturbance import NO_DISTURBANCE
from plant_server.flex import MODE_CHANNELS, MODE_COLUMNS
from plant_server.scenario import Scenario
from plant_server.schedule import NO_SCHEDULE
from plant_server.sensors import draw_widths, sensor_numbers
from plant_server.vehicle import coefficients_of
from rig_support.axes import CHANNELS

BLOCK_LANES = 256  # lanes per call of the compiled loop (their random numbers are drawn together)


# The scenario keys (dotted, as campaigns name them; a trailing dot: a whole table) that
# structure_of reads. Cases that disperse none of them share their base's structure
# (tests/test_campaign.py changes every other dispersible key and checks it).
STRUCTURAL_KEYS = ("coupling.inertia", "coupling.kinematic", "coupling.earth_rotation", "run.rate_hz",
                   "run.duration_s", "run.physics_substeps", "actuator.servo", "actuator.delay_periods", "sensors.",
                   "vehicle.schedule.")


def is_structural(key: str) -> bool:
    return any(key == k or (k.endswith(".") and key.startswith(k)) for k in STRUCTURAL_KEYS)


def structure_of(s: Scenario) -> tuple:
    """What lanes of one batch must share (shapes and branches of the compiled loop)."""
    c, a, z = s.coupling, s.actuator, s.sensors
    return (c.inertia, c.kinematic, c.earth_rotation and c.kinematic, s.rate_hz, s.steps, s.physics_substeps,
            a.servo, a.delay_periods, z.enabled, z.attitude if z.enabled else None, z.delay_periods if z.enabled else 0,
            None if s.schedule is None else (s.schedule.time_s, tuple(sorted(s.schedule.values.items())),
                                             tuple(sorted(s.schedule.mode_values))),
            tuple((m.channel, type(m).__name__) for m in (*s.structure.bending, *s.structure.slosh)))


@dataclass
class BatchRun:
    metrics: list[dict[str, Any]]  # per lane: "<channel>.<metric>", swing.peak_rad, limits, failed, error
    angles: np.ndarray | None = None  # (n, B, 3) phi, psi, theta when keep_trajectories


def _modelled_timing(s: Scenario, n: int) -> tuple[list[int], list[list[float]], list[list[int]]]:
    """Per period: how many commands act in it, their offsets and the states they answer.
    Which command acts when does not depend on its value, so the scalar loop's own queue and
    draws give it here, before the flight."""
    timing = ModelledTiming(s.command_delay, 1.0 / s.rate_hz)
    counts, offsets, seqs = [], [], []
    for k in range(n - 1):
        timing.answer(k, (0.0, 0.0, 0.0))
        due = timing.due(k)
        counts.append(len(due))
        offsets.append([a.offset_s for a in due])
        seqs.append([a.state_seq for a in due])
    return counts, offsets, seqs


def simulate_batch(scenarios: list[Scenario], configs: list[AutopilotConfig],
                   keep_trajectories: bool = False) -> BatchRun:
    kinds = {c.controller for c in configs}
    if len(kinds) != 1:
        raise ValueError("the lanes of a batch fly one controller kind")
    first = scenarios[0]
    if any(structure_of(s) != structure_of(first) for s in scenarios):
        raise ValueError("the lanes of a batch must share their structure (see structure_of)")
    controller = PD if kinds.pop() == "pd" else FUZZY
    b = len(scenarios)
    n = first.steps + 1
    dt = 1.0 / first.rate_hz
    t = np.arange(n) * dt
    angles = np.zeros((b if keep_trajectories else 1, n, 3))
    metrics = np.full((b, len(CHANNELS), len(METRIC_NAMES)), np.nan)
    peak = np.zeros(b)
    rate_periods = np.zeros((b, 3), dtype=np.int64)
    stop_periods = np.zeros((b, 3), dtype=np.int64)
    failed_at = np.full(b, -1, dtype=np.int64)
    failed_psi = np.zeros(b)
    bent = first.structure.bent_channels
    bend_start, bend_width, bend_windows = windows(n, first.rate_hz) if bent else (0, 1, 0)
    bending = np.zeros((b, 2, bend_windows))
    for lo in range(0, b, BLOCK_LANES):
        hi = min(b, lo + BLOCK_LANES)
        _fly_block(scenarios[lo:hi], configs[lo:hi], controller, n, t,
                   angles[lo:hi] if keep_trajectories else angles, keep_trajectories, metrics[lo:hi], peak[lo:hi],
                   rate_periods[lo:hi], stop_periods[lo:hi], failed_at[lo:hi], failed_psi[lo:hi], bend_start,
                   bend_width, bending[lo:hi])
    rows = []
    for i in range(b):
        failed = failed_at[i] >= 0
        error = None
        if failed:
            k = int(failed_at[i])
            error = (f"left the model's domain in the period from t = {k * dt:.4f} s (step {k}): "
                     f"psi {failed_psi[i]:.3f} rad")
        row: dict[str, Any] = {"failed": bool(failed), "error": error}
        for ci, ch in enumerate(CHANNELS):
            for name, value in zip(METRIC_NAMES, metrics[i, ci].tolist()):
                row[f"{ch}.{name}"] = None if failed or math.isnan(value) else value
            # A failed lane stopped before it wrote its counts: none, as its other metrics.
            row[f"{ch}.rate_limit_s"] = None if failed else float(rate_periods[i, ci]) * dt
            row[f"{ch}.position_limit_s"] = None if failed else float(stop_periods[i, ci]) * dt
        row["swing.peak_rad"] = None if failed else float(peak[i])
        for ci, ch in enumerate(MODE_CHANNELS):
            if ch in bent:
                row[f"{ch}.bending_growth_per_s"] = None if failed else fitted_rate_per_s(bending[i, ci], first.rate_hz)
        rows.append(row)
    return BatchRun(rows, angles.transpose(1, 0, 2) if keep_trajectories else None)


def _fly_block(scenarios: list[Scenario], configs: list[AutopilotConfig], controller: int, n: int,
               t_s: np.ndarray, angles: np.ndarray, keep: bool, metrics: np.ndarray, *outputs: np.ndarray) -> None:
    first = scenarios[0]
    b = len(scenarios)
    rate_hz = first.rate_hz
    period_s = 1.0 / rate_hz
    coefficients = np.array([coefficients_of(s.model) for s in scenarios])
    servo = np.array([servo_numbers(s.actuator) for s in scenarios])
    schedule = NO_SCHEDULE if first.schedule is None else first.schedule.table
    start_time = np.array([s.schedule.start_time_s if s.schedule else 0.0 for s in scenarios])
    disturbed = np.array([s.disturbance.active for s in scenarios])
    dist = np.array([s.disturbance.numbers if s.disturbance.active else NO_DISTURBANCE for s in scenarios])
    decay = np.array([s.disturbance.decay(rate_hz) for s in scenarios])
    rms = np.array([s.disturbance.rms for s in scenarios])
    # The lane loop reads a lane's draws only when it is turbulent: without one, no n x b x 3 block.
    turbulent = [s.disturbance.active and s.disturbance.turbulent for s in scenarios]
    turbulence_draws = np.zeros((b, n if any(turbulent) else 1, 3))
    for i, s in enumerate(scenarios):
        if turbulent[i]:
            turbulence_draws[i] = np.random.default_rng(s.disturbance.seed).standard_normal((n, 3))
    z = first.sensors
    sensing = z.enabled
    sensors = np.array([sensor_numbers(s.sensors, rate_hz) for s in scenarios])
    bias0 = np.array([s.sensors.gyro_bias_rad_s for s in scenarios])
    widths = [sum(draw_widths(s.sensors, rate_hz)) if sensing else 0 for s in scenarios]
    # The countdown's samples come first, drawn from the same stream (hil simulate's order).
    countdowns = np.array([s.countdown_periods("offline") for s in scenarios], dtype=np.int64)
    samples = n + int(countdowns.max(initial=0))
    sensor_draws = np.zeros((b, samples, max(widths, default=0)))
    for i, (s, w) in enumerate(zip(scenarios, widths)):
        if w:
            sensor_draws[i, :n + countdowns[i], :w] = np.random.default_rng(s.sensors.seed).standard_normal(
                (n + countdowns[i], w))
    timed = any(s.command_delay.active for s in scenarios)
    if timed:
        plans = [_modelled_timing(s, n) for s in scenarios]
        width = max((c for p in plans for c in p[0]), default=1)
        act_n = np.zeros((b, n), dtype=np.int64)
        act_offset = np.zeros((b, n, max(1, width)))
        act_seq = np.zeros((b, n, max(1, width)), dtype=np.int64)
        for i, (counts, offsets, seqs) in enumerate(plans):
            for k, count in enumerate(counts):
                act_n[i, k] = count
                act_offset[i, k, :count] = offsets[k]
                act_seq[i, k, :count] = seqs[k]
    else:
        act_n, act_offset, act_seq = np.zeros((b, 0), dtype=np.int64), np.zeros((b, 0, 0)), np.zeros(
            (b, 0, 0), dtype=np.int64)
    reference = np.array([s.command.as_tuple() for s in scenarios], dtype=float)
    pd_numbers = np.array([c.pd_gains.numbers for c in configs], dtype=float)
    error_centers = np.array([c.fuzzy_layout.error_centers_rad for c in configs], dtype=float)
    rate_centers = np.array([c.fuzzy_layout.error_rate_centers_rad_s for c in configs], dtype=float)
    table = np.array(TABLE_I, dtype=float)
    modes = np.array([s.structure.numbers for s in scenarios]).reshape(b, -1, len(MODE_COLUMNS))
    # Lanes share their schedule's times and which mode entries it carries (structure_of).
    entries = [{} if s.schedule is None else s.schedule.mode_values for s in scenarios]
    mode_schedule = np.array([s.structure.scheduled(len(s.schedule.time_s), e) for s, e in zip(scenarios, entries)]) \
        if entries[0] else np.zeros((b, 0, modes.shape[1], len(MODE_COLUMNS)))
    modes_now = np.zeros(modes.shape[1:])
    designs = [cfg.filters.design(rate_hz) for cfg in configs]
    filtered = any(cfg.filters.active for cfg in configs)
    filters = np.tile(np.array(IDENTITY), (b, 3, max(d.shape[1] for d in designs), 1))
    for i, d in enumerate(designs):
        filters[i, :, :d.shape[1]] = d
    # The loop's scratch space (a compiled driver allocates nothing).
    measured = np.zeros((z.delay_periods + 1 if sensing and z.delay_periods else 0, 6))  # the delay's history
    answers = np.zeros((n, 3))
    offsets = np.zeros(act_offset.shape[2] if timed else 1)
    commands = np.zeros((offsets.size, 3))
    modal_state = np.zeros(2 * modes.shape[1])
    work = np.zeros((5, modal_state.size))
    filter_state = np.zeros((3, filters.shape[2], 2))
    c = first.coupling
    model = LaneModel(period_s, first.physics_substeps, SERVO_KINDS.index(first.actuator.servo), c.inertia,
                      c.kinematic, coefficients, servo, start_time, *schedule, modes, mode_schedule)
    disturbance = LaneDisturbance(disturbed, dist, decay, rms, turbulence_draws)
    lane_sensors = LaneSensors(sensing, z.attitude == "integrated", z.delay_periods if sensing else 0, sensors,
                               bias0, sensor_draws, countdowns)
    timing = LaneTiming(first.actuator.delay_periods, timed, act_n, act_offset, act_seq)
    control = LaneControl(controller, reference, pd_numbers, error_centers, rate_centers, table, filters, filtered)
    scratch = LaneScratch(measured, answers, offsets, commands, modal_state, work, filter_state, modes_now)
    fly_lanes(b, n, t_s, model, disturbance, lane_sensors, timing, control, scratch, angles, keep,
              LaneOutputs(metrics, *outputs))
