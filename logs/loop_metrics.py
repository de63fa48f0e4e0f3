"""Step and loop metrics of a recorded run (the shared core of `hil rehearse` and `hil review`)."""

from __future__ import annotations

from typing import Any

import numpy as np

from logs.recording import RunData
from logs.step_metrics import StepMetrics, step_metrics

CHANNEL_ANGLE = {"pitch": "theta_rad", "yaw": "psi_rad", "roll": "phi_rad"}


def step_results(run: RunData) -> dict[str, StepMetrics]:
    s = run.states
    if run.guidance is None or len(s.get("seq", [])) < 2:
        return {}
    order = np.argsort(s["seq"], kind="stable")
    t = s["sim_time_us"][order] * 1e-6
    return {ch: step_metrics(t, s[field][order], ref)
            for (ch, field), ref in zip(CHANNEL_ANGLE.items(), run.guidance)}


def _pcts(values_ns: np.ndarray) -> dict[str, float | None]:
    if values_ns.size == 0:
        return {"p50_us": None, "p95_us": None, "p99_us": None, "max_us": None}
    p = np.percentile(values_ns, (50, 95, 99, 100)) / 1e3
    return {"p50_us": float(p[0]), "p95_us": float(p[1]), "p99_us": float(p[2]), "max_us": float(p[3])}


def loop_results(run: RunData) -> dict[str, Any]:
    s, c = run.states, run.commands
    out: dict[str, Any] = {}
    if len(s["seq"]) and len(c["state_seq"]):
        tx_by_seq = dict(zip(s["seq"].tolist(), s["tx_ns"].tolist()))
        lat = np.array([rx - tx_by_seq[q] for q, rx in zip(c["state_seq"].tolist(), c["rx_ns"].tolist())
                        if q in tx_by_seq], dtype=np.int64)
        out["latency"] = {**_pcts(lat), "samples": int(lat.size)}
        answered = np.unique(c["state_seq"])
        out["states_sent"] = len(s["seq"])
        out["states_answered"] = int(answered.size)
        out["unanswered_states"] = len(set(s["seq"].tolist()) - set(answered.tolist()))
        out["duplicate_commands"] = int(len(c["state_seq"]) - answered.size)
        out["out_of_order_commands"] = int(np.sum(np.diff(c["state_seq"]) < 0))
        compute = c["compute_time_us"].astype(float)
        out["autopilot_compute_us"] = {"p50": float(np.median(compute)), "p99": float(np.percentile(compute, 99)),
                                       "max": float(compute.max())}
    else:
        out["latency"] = {**_pcts(np.empty(0)), "samples": 0}
    if len(s["tx_ns"]) > 1:
        period = np.diff(np.sort(s["tx_ns"]))
        out["state_period"] = {"mean_us": float(period.mean()) / 1e3, "jitter_p99_us":
                               float(np.percentile(np.abs(period - np.median(period)), 99)) / 1e3}
    st = run.steps
    late = st["late_ns"][st["late_ns"] >= 0] if len(st["late_ns"]) else np.empty(0)
    out["deadline_misses"] = sum(1 for e in run.events if e.get("kind") == "deadline_miss")
    if late.size:
        out["lateness"] = _pcts(late)
    out["failsafe_steps"] = int(np.sum(st["failsafe"])) if len(st["failsafe"]) else 0
    out["saturated_steps"] = int(np.sum(st["saturated"])) if len(st["saturated"]) else 0
    rejected: dict[str, int] = {}
    for e in run.events:
        if e.get("kind") == "rejected":
            rejected[e.get("reason", "?")] = rejected.get(e.get("reason", "?"), 0) + 1
    out["rejected"] = rejected
    return out


def run_results(run: RunData) -> dict[str, Any]:
    """The `hil simulate --json` shape (results keyed by controller) plus loop and events."""
    controller = run.run.get("label.controller", "autopilot")
    scenario = run.scenario
    return {
        "scenario": scenario["name"] if scenario else run.metadata.get("scenario", {}).get("name"),
        "results": {controller: step_results(run)},
        "loop": loop_results(run),
        "events": {k: sum(1 for e in run.events if e.get("kind") == k)
                   for k in sorted({e.get("kind", "?") for e in run.events})},
        "warnings": list(run.warnings),
    }
