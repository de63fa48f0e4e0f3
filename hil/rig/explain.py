"""Every rehearsal explains its own number: flown, re-flown, offline with no delay.

Beside a two-process run's step metrics, the same run re-flown offline with each command
acting at the offset the plant recorded (hil/offline/replay.py), and the scenario flown offline
with no delay at all. Flown equal to re-flown says the rig did what its recording says (the
number is the vehicle's answer to that timing); the re-flight against the offline run is what
the loop's timing cost. Flown and re-flown disagreeing beyond the wire's precision is the rig
misbehaving, and is flagged. Cheap: both offline flights of a 3 s run at 1 kHz take a fraction
of a second, interpreted.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any

from logs.loop_metrics import CHANNEL_ANGLE
from logs.recording import RunData

# Recordings of the wire (not offline ones, which were flown with no delay to begin with).
EXPLAINED_TRANSPORTS = ("mavlink", "can", "memory")
# Longer runs are explained on request only (hil review --replay-delays): both offline flights
# cost about 60 us a period interpreted, so two minutes at 1 kHz take some 7 s.
EXPLAIN_MAX_STEPS = 120_000


def explain(run: RunData) -> dict[str, Any] | None:
    """The explanation of a rig recording (None: an offline or foreign recording)."""
    if run.run.get("transport") not in EXPLAINED_TRANSPORTS or run.scenario is None:
        return None
    steps = len(run.steps.get("seq", ()))
    if steps > EXPLAIN_MAX_STEPS:
        return {"skipped": f"{steps} periods: not re-flown by default (hil review --replay-delays re-flies it)",
                "lines": [], "flags": []}
    from hil.offline.replay import ReplayError, recorded_setup, replay
    from hil.offline.simulate import simulate
    from plant_server.command_timing import CommandDelay
    from plant_server.scenario import ScenarioError

    t0 = time.perf_counter()
    try:
        scenario, config, controller, _ = recorded_setup(run)
        offline = simulate(replace(scenario, command_delay=CommandDelay()), config).metrics()
    except (ReplayError, ScenarioError, ValueError) as exc:
        return {"error": str(exc), "lines": [f"not explained: {exc}"], "flags": []}
    out: dict[str, Any] = {"controller": controller, "offline_no_delay": offline}
    try:
        re = replay(run)
    except (ReplayError, ValueError) as exc:
        out["replay_error"] = str(exc)
        re = None
    except Exception as exc:  # an odd recording: the explanation says so, the review goes on
        out["replay_error"] = f"{type(exc).__name__}: {exc}"
        re = None
    if re is not None:
        out.update(flown=re.recorded_metrics, reflown=re.metrics, max_angle_error_rad=re.max_angle_error_rad,
                   tolerance_rad=re.tolerance_rad, agrees=re.agrees)
    out["seconds"] = time.perf_counter() - t0
    ref = dict(zip(CHANNEL_ANGLE, scenario.command.as_tuple()))
    out["wrapped"] = any(e.get("kind") == "attitude_wrapped" for e in run.events)
    out["lines"] = [_line(ch, out) for ch in CHANNEL_ANGLE if ref[ch] != 0.0 and offline[ch]["overshoot"] is not None]
    out["flags"] = [] if re is None or out["agrees"] else [
        f"flown and re-flown at the recorded delays disagree by {re.max_angle_error_rad:.3g} rad (the wire's "
        f"tolerance {re.tolerance_rad:g}): the rig misbehaved, not the vehicle "
        "(hil review --replay-delays shows where)"]
    return out


def _line(channel: str, e: dict[str, Any]) -> str:
    off = e["offline_no_delay"][channel]["overshoot"]
    if "flown" not in e:
        return f"{channel} overshoot: offline, no delay {off:.4f}; no re-flight: {e.get('replay_error')}"
    flown, reflown = e["flown"][channel]["overshoot"], e["reflown"][channel]["overshoot"]
    if flown is None or reflown is None:
        return f"{channel} overshoot: offline, no delay {off:.4f}; the flown run has none to compare"
    verdict = f"agrees to {e['max_angle_error_rad']:.1g} rad" if e["agrees"] else \
        f"DISAGREES by {e['max_angle_error_rad']:.3g} rad"
    return (f"{channel} overshoot: flown {flown:.4f}; re-flown at the recorded delays {reflown:.4f} ({verdict}); "
            f"offline, no delay {off:.4f}: " + (
                f"the attitude wrapped on the wire, which the offline run does not model ({reflown - off:+.4f})"
                if e.get("wrapped") else f"the loop's timing moved the overshoot by {reflown - off:+.4f}"))


def format_explanation(e: dict[str, Any]) -> str:
    """What the run's number is made of, one line a stepped channel."""
    if "skipped" in e:
        return f"explanation: {e['skipped']}"
    return "\n".join(["what the loop's timing did:", *(f"  {line}" for line in e["lines"])])
