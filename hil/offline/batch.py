"""`hil simulate` for B cases at once: the batch plant and batch controllers in the offline
loop's order (hil/offline/simulate.py), metrics computed in the batch.

Memory stays bounded: a batch keeps its lanes' true angles while it runs (n x B x 3
floats) to compute the step metrics, and returns them only when asked.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from autopilot.attitude import AutopilotConfig
from autopilot.batch import batch_controller
from logs.step_metrics import METRIC_NAMES, step_metrics
from plant_server.batch import BatchPlant
from plant_server.command_timing import ModelledTiming, timed
from plant_server.scenario import Scenario

CHANNELS = (("pitch", 2), ("yaw", 1), ("roll", 0))  # name, index in (phi, psi, theta)


@dataclass
class BatchRun:
    metrics: list[dict[str, Any]]  # per lane: "<channel>.<metric>", swing.peak_rad, limits, failed, error
    angles: np.ndarray | None = None  # (n, B, 3) phi, psi, theta when keep_trajectories


def simulate_batch(scenarios: list[Scenario], configs: list[AutopilotConfig],
                   keep_trajectories: bool = False) -> BatchRun:
    kinds = {c.controller for c in configs}
    if len(kinds) != 1:
        raise ValueError("the lanes of a batch fly one controller kind")
    plant = BatchPlant(scenarios)
    ctrl = batch_controller(kinds.pop(), [c.pd_gains for c in configs], [c.fuzzy_layout for c in configs])
    b = len(scenarios)
    ref = np.array([s.command.as_tuple() for s in scenarios], dtype=float)  # pitch, yaw, roll
    n = scenarios[0].steps + 1
    dt = plant.period_s
    angles = np.empty((n, b, 3))
    peak = np.zeros(b)
    rate_periods = np.zeros((b, 3))
    position_periods = np.zeros((b, 3))
    # The modelled command delay, per lane with the scalar loop's own queue and draws (a
    # Python loop over lanes: paid only by batches that model a delay).
    timings = [ModelledTiming(s.command_delay, dt) for s in scenarios] \
        if any(s.command_delay.active for s in scenarios) else None
    for k in range(n):
        angles[k] = plant.state[:, :3]
        m = plant.measure()
        u = ctrl(ref, m[:, [2, 1, 0]], dt)
        if k + 1 < n:
            if timings is None:
                plant.step(u)
            else:
                for i, timing in enumerate(timings):
                    timing.answer(k, u[i])
                plant.step_timed([timed(timing.due(k)) for timing in timings])
            peak = np.maximum(peak, np.max(np.abs(plant.applied), axis=1))
            rate_periods += plant.rate_limited
            position_periods += plant.position_limited
    t = np.arange(n) * dt
    rows = []
    for i in range(b):
        row: dict[str, Any] = {"failed": bool(plant.failed[i]), "error": plant.errors[i]}
        for ci, (ch, idx) in enumerate(CHANNELS):
            m = step_metrics(t, angles[:, i, idx], float(ref[i, ci])) if not plant.failed[i] else \
                dict.fromkeys(METRIC_NAMES, None)
            for name, value in m.items():
                row[f"{ch}.{name}"] = value
            row[f"{ch}.rate_limit_s"] = float(rate_periods[i, ci]) * dt
            row[f"{ch}.position_limit_s"] = float(position_periods[i, ci]) * dt
        row["swing.peak_rad"] = None if plant.failed[i] else float(peak[i])
        rows.append(row)
    return BatchRun(rows, angles if keep_trajectories else None)
