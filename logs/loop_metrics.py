"""Step and loop metrics of a recorded run: the shared core of `hil rehearse` and `hil review`."""

from __future__ import annotations

from typing import Any

import numpy as np

from logs.flags import failsafe_flags, timing_flags, wrap_flags
from logs.percentiles import percentiles_us
from logs.recording import Countdown, RunData
from logs.step_metrics import StepMetrics, step_metrics

CHANNEL_ANGLE = {"pitch": "theta_rad", "yaw": "psi_rad", "roll": "phi_rad"}
CHANNEL_DEFLECTION = {"pitch": "delta_theta_rad", "yaw": "delta_psi_rad", "roll": "delta_phi_rad"}
TIMELINE_KINDS = ("autopilot_connected", "watchdog_stale", "late_command", "command_timeout", "failsafe_engaged",
                  "failsafe_cleared", "heartbeat_lost", "heartbeat_recovered", "model_domain_error",
                  "attitude_wrapped", "lift_off", "autopilot_parameters", "parameter_set")


def _unique(a: np.ndarray) -> np.ndarray:
    """Sorted unique values by sorting: numpy 2's hash-based np.unique took a second per
    call on an hour of 1 kHz samples, ten times a sort."""
    if a.size == 0:
        return a
    s = np.sort(a)
    return s[np.concatenate(([True], s[1:] != s[:-1]))]


def reference(run: RunData) -> tuple[float, float, float] | None:
    if run.guidance is not None:
        return run.guidance
    scenario = run.scenario
    if scenario is not None:
        c = scenario["command"]
        return (c["pitch_rad"], c["yaw_rad"], c["roll_rad"])
    return None


def step_results(run: RunData) -> dict[str, StepMetrics]:
    s, _ = run.judged_states
    ref = reference(run)
    if ref is None or len(s.get("seq", ())) < 2:
        return {}
    order = np.argsort(s["seq"], kind="stable")
    t = s["sim_time_us"][order] * 1e-6
    return {ch: step_metrics(t, s[f][order], r) for (ch, f), r in zip(CHANNEL_ANGLE.items(), ref)}


def _pcts(values_ns: np.ndarray) -> dict[str, float | None]:
    """p50/p95/p99/max of nanosecond values, in microseconds."""
    return dict(zip(("p50_us", "p95_us", "p99_us", "max_us"), percentiles_us(values_ns, (50, 95, 99, 100))))


def latencies_ns(run: RunData | Countdown) -> np.ndarray:
    """Per answered sample: command received minus the answered state sent."""
    s, c = run.states, run.commands
    if not len(s.get("seq", ())) or not len(c.get("state_seq", ())):
        return np.empty(0, dtype=np.int64)
    order = np.argsort(s["seq"])
    seqs, tx = s["seq"][order], s["tx_ns"][order]
    idx = np.searchsorted(seqs, c["state_seq"])
    idx = np.clip(idx, 0, len(seqs) - 1)
    hit = seqs[idx] == c["state_seq"]
    return c["rx_ns"][hit] - tx[idx[hit]]


def stream_period(times_ns: np.ndarray, nominal_ns: float | None = None) -> dict[str, float] | None:
    """Mean period of a stream and the p99 of its deviation from the nominal (default: median) period."""
    if times_ns.size < 3:
        return None
    period = np.diff(np.sort(times_ns)).astype(float)
    nominal = float(np.median(period)) if nominal_ns is None else nominal_ns
    return {"mean_us": float(period.mean()) / 1e3, "nominal_us": nominal / 1e3,
            "jitter_p99_us": float(np.percentile(np.abs(period - nominal), 99)) / 1e3, "count": int(times_ns.size)}


def _rate_hz(run: RunData) -> float | None:
    scenario = run.scenario
    try:
        return float(run.run["rate_hz"]) if "rate_hz" in run.run else float(scenario["run"]["rate_hz"])
    except (KeyError, TypeError, ValueError):
        return None


def loop_results(run: RunData) -> dict[str, Any]:
    s, c, st = run.states, run.commands, run.steps
    out: dict[str, Any] = {}
    lat = latencies_ns(run)
    out["latency"] = {**_pcts(lat), "samples": int(lat.size)}
    delay = run.actuations.get("delay_ns", np.empty(0, dtype=np.int64))
    delay = delay[delay >= 0]  # not the failsafe's commands
    if delay.size:  # recordings from before command timing have none
        out["actuation_delay"] = {**_pcts(delay), "samples": int(delay.size)}
    out["command_timing"] = run.run.get("command_timing", "deadline (recorded before command timing)"
                                        if run.run.get("mode") == "realtime" else None)
    rate = _rate_hz(run)
    realtime = run.run.get("mode") == "realtime"
    nominal = 1e9 / rate if (rate and realtime) else None
    periods = {"VehicleState (tx)": stream_period(s.get("tx_ns", np.empty(0)), nominal),
               "SwingCommand (rx)": stream_period(c.get("rx_ns", np.empty(0)), nominal)}
    for topic, times in sorted(run.stream_times.items()):
        periods[topic] = stream_period(times)
    out["stream_periods"] = {k: v for k, v in periods.items() if v is not None}
    if len(s.get("seq", ())):
        sent = _unique(s["seq"])
        answered = _unique(c["state_seq"]) if len(c.get("state_seq", ())) else np.empty(0, dtype=np.int64)
        out["states_sent"] = int(sent.size)
        out["states_answered"] = int(np.intersect1d(sent, answered, assume_unique=True).size)
        out["unanswered_states"] = int(sent.size - out["states_answered"])
        out["duplicate_commands"] = int(len(c.get("state_seq", ())) - answered.size)
        out["out_of_order_commands"] = int(np.sum(np.diff(c["state_seq"]) < 0)) if len(c["state_seq"]) else 0
    if len(c.get("compute_time_us", ())):
        ct = c["compute_time_us"].astype(float)
        out["autopilot_compute_us"] = {"p50": float(np.median(ct)), "p99": float(np.percentile(ct, 99)),
                                       "max": float(ct.max())}
    out["wire"] = {k: {"received": v.received, "lost": v.lost, "duplicated": v.duplicated,
                       "out_of_order": v.out_of_order} for k, v in sorted(run.wire_sequence.items())}
    steps = len(st.get("seq", ()))
    out["steps"] = steps
    misses = sum(1 for e in run.events if e.get("kind") == "deadline_miss" and (e.get("seq") or 0) >= 0)
    out["deadline_misses"] = misses
    out["deadline_miss_rate"] = misses / steps if steps else None
    late = st["late_ns"][st["late_ns"] >= 0] if steps else np.empty(0)
    if late.size:
        out["lateness"] = _pcts(late)
    out["failsafe_steps"] = int(np.sum(st["failsafe"])) if steps else 0
    out["saturation_counts"] = saturation_counts(run)
    out["time_in_limits_s"] = time_in_limits_s(run)
    rejected: dict[str, int] = {}
    counts: dict[str, int] = {}
    for e in run.events:
        kind = e.get("kind", "?")
        counts[kind] = counts.get(kind, 0) + 1
        if kind == "rejected":
            reason = e.get("reason", "?")
            rejected[reason] = rejected.get(reason, 0) + 1
    out["rejected"] = dict(sorted(rejected.items()))
    out["event_counts"] = dict(sorted(counts.items()))
    if run.countdown is not None:
        out["countdown"] = countdown_results(run)
    return out


def countdown_results(run: RunData) -> dict[str, Any]:
    """The exchanges before T-0, on their own: states sent and answered, latency, misses."""
    cd = run.countdown
    assert cd is not None
    lat = latencies_ns(cd)
    sent = _unique(cd.states["seq"]) if len(cd.states.get("seq", ())) else np.empty(0, dtype=np.int64)
    answered = _unique(cd.commands["state_seq"]) if len(cd.commands.get("state_seq", ())) \
        else np.empty(0, dtype=np.int64)
    return {"periods": cd.periods, "duration_s": cd.periods / cd.rate_hz, "states_sent": int(sent.size),
            "states_answered": int(np.intersect1d(sent, answered, assume_unique=True).size),
            "latency": {**_pcts(lat), "samples": int(lat.size)},
            "deadline_misses": sum(1 for e in run.events if e.get("kind") == "deadline_miss"
                                   and (e.get("seq") or 0) < 0)}


def saturation_counts(run: RunData) -> dict[str, int]:
    """Periods each channel was saturated: as the plant recorded it (at the position limit, or
    commanded within one received step of full scale); for recordings from before it recorded
    that, periods whose deflection reached the swing limit of the scenario metadata."""
    st = run.steps
    scenario = run.scenario
    if not len(st.get("seq", ())):
        return {}
    if all(np.all(st[f"saturated_{ch}"] >= 0) for ch in CHANNEL_ANGLE):
        return {ch: int(np.sum(st[f"saturated_{ch}"])) for ch in CHANNEL_ANGLE}
    if scenario is None:
        return {"any": int(np.sum(st["saturated"]))}
    limit = float(scenario["actuator"]["swing_limit_rad"])
    return {ch: int(np.sum(np.abs(st[f]) >= limit * (1 - 1e-12))) for ch, f in CHANNEL_DEFLECTION.items()}


def time_in_limits_s(run: RunData) -> dict[str, dict[str, float]]:
    """Per channel: seconds of the run during which the servo's rate limit and the position
    limit acted (from the plant's per-period flags)."""
    st = run.steps
    if not len(st.get("seq", ())):
        return {}
    rate = float(run.run.get("rate_hz", 0) or 0) or None
    period = 1.0 / rate if rate else (float(np.median(np.diff(st["sim_time_us"]))) * 1e-6 if len(st["seq"]) > 1
                                      else 0.0)
    return {ch: {"rate_limit_s": float(np.sum(st[f"rate_limited_{ch}"])) * period,
                 "position_limit_s": float(np.sum(st[f"position_limited_{ch}"])) * period}
            for ch in ("pitch", "yaw", "roll")}


def timeline(run: RunData) -> list[dict[str, Any]]:
    """Watchdog, failsafe and link events with their time since the first state, in seconds."""
    t0 = int(run.states["tx_ns"].min()) if len(run.states.get("tx_ns", ())) else \
        (run.events[0]["log_time"] if run.events else 0)
    return [{"t_s": (e["log_time"] - t0) / 1e9, **{k: v for k, v in e.items() if k != "log_time"}}
            for e in run.events if e.get("kind") in TIMELINE_KINDS]


def bending_growth(run: RunData) -> dict[str, float | None]:
    """Per channel the scenario bends in: how fast the bending as sensed grew (the sent angle
    less the true one, by sample; logs/structure_growth.py). Empty without bending modes or
    without the true state."""
    from logs.structure_growth import growth_rate_per_s

    scenario = run.scenario or {}
    bent = [ch for ch in ("pitch", "yaw") if ch in scenario.get("vehicle", {}).get("bending", {})]
    sent, true = run.states, run.true_states
    if not bent or not len(true.get("seq", ())) or not len(sent.get("seq", ())):
        return {}
    seqs, i_sent, i_true = np.intersect1d(sent["seq"], true["seq"], return_indices=True)
    rate = _rate_hz(run)
    if not rate or len(seqs) < 2:
        return {}
    return {ch: growth_rate_per_s(sent[CHANNEL_ANGLE[ch]][i_sent], true[CHANNEL_ANGLE[ch]][i_true], rate)
            for ch in bent}


def run_results(run: RunData) -> dict[str, Any]:
    """The `hil simulate --json` shape (results keyed by controller) plus loop, events, warnings."""
    controller = run.run.get("label.controller", "autopilot")
    scenario = run.scenario
    results = step_results(run)
    loop = loop_results(run)
    rate, realtime = _rate_hz(run), run.run.get("mode") == "realtime"
    timing = timing_flags(loop["deadline_misses"], loop["steps"], loop["latency"]["p99_us"], 1e6 / rate) \
        if realtime and rate else []
    growth = bending_growth(run)
    return {
        "scenario": scenario["name"] if scenario else run.metadata.get("scenario", {}).get("name"),
        "metrics_on": run.judged_states[1],
        **({"bending_growth_per_s": growth} if growth else {}),
        "results": {controller: results} if results else {},
        "loop": loop,
        "events": timeline(run),
        "warnings": list(run.warnings),
        "flags": failsafe_flags(loop["failsafe_steps"], loop["steps"]) + timing + wrap_flags(
            run.run.get("transport", "the wire"), sum(1 for e in run.events if e.get("kind") == "attitude_wrapped"))
        + growth_flags(growth),
    }


def growth_flags(growth: dict[str, float | None]) -> list[str]:
    from logs.structure_growth import GROWS_PER_S

    return [f"the {ch} bending as sensed grew ({rate:+.2f} 1/s): a structural mode is unstable in this loop"
            for ch, rate in growth.items() if rate is not None and rate > GROWS_PER_S]
