"""`hil margins --rig`: the delay margin confirmed through the real two-process loop.

Around the offline boundary (the frequency-domain delay margin, confirmed by the batch
engine), the scenario is flown by `hil rehearse`: in lockstep with the modelled command delay,
and in realtime with a command-path delay fault on the plant (`rx:delay=...`), so that the
delay the vehicle feels is the fault's plus the loop's own. Each run is judged from its
recording alone by the damping it shows: the decay rate of the oscillation's peaks over the
second half of the run (a least-squares line through the logarithms of its peaks, the
logarithmic decrement per second), against the model's own decay rate at the delay the run
really flew (each command at the period and offset the plant recorded, re-flown offline, and
measured the same way; the model at the median delay is reported beside it).
A fixed envelope rule (the last quarter against the one before) let one late period of a
realtime run read as growth. Delays of many periods would trip the plant's watchdog (a command
older than `stale_after_periods`): the sweep raises it for the run.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from autopilot.attitude import AutopilotConfig
from hil.margins.modes import binding, binding_delay_margin_ms
from hil.margins.time_domain import EXCURSION_RAD, MODE_DECAYING_PER_S, boundary_run_s, clean
from hil.offline.replay import ReplayError, replay
from hil.offline.simulate import simulate
from hil.rig.processes import free_udp_port
from hil.rig.rehearse import Rehearsal, run_rehearsal
from logs.loop_metrics import CHANNEL_ANGLE, bending_growth
from logs.recording import RunData, read_recording
from plant_server.command_timing import CommandDelay
from plant_server.scenario import Scenario, to_toml
from plant_server.vehicle import ModelDomainError
from rig_support.axes import ANGLE_OF, CHANNELS

OFFSETS_PERIODS = (-1.5, 1.5)  # around the boundary: one run each side, clear of it by more than a period


# Peaks smaller than this are rounding, not an oscillation: a loop settled that far decays.
SETTLED_RAD = 1e-9
MIN_PEAKS = 4
# A run that stays in the model's domain decays when its sigma is below this (e-folding within
# 10 s): an oscillation the rate limit or the stop holds fits a sigma of about zero either side,
# so zero itself cannot split a decaying run from a limit cycle. Rig and model share the rule.
DECAYING_PER_S = -0.1


def decay_rate_per_s(angle_rad: np.ndarray, rate_hz: float) -> float:
    """The oscillation's growth rate sigma (1/s; < 0 decays, > 0 grows) over the second half
    of a trajectory: a line through log|peak| against time, the peaks taken about the half's
    mean (the level it settles to). -inf where it settled to rounding or has too few peaks
    to fit (no oscillation left to grow)."""
    x = np.asarray(angle_rad, dtype=float)[len(angle_rad) // 2:]
    if not np.all(np.isfinite(x)):
        return math.inf
    dev = x - x.mean()
    mag = np.abs(dev)
    inner = mag[1:-1]
    peaks = np.flatnonzero((inner >= mag[:-2]) & (inner > mag[2:]) & (inner > SETTLED_RAD)) + 1
    if peaks.size < MIN_PEAKS:
        return -math.inf
    slope = np.polyfit(peaks / rate_hz, np.log(mag[peaks]), 1)[0]
    return float(slope)


def judge_angles(angles_rad: list[np.ndarray], reference_rad: list[float], rate_hz: float) -> tuple[bool, float]:
    """(it grows, the fastest-growing channel's sigma in 1/s) of one angle per judged channel:
    it grows when it went more than EXCURSION_RAD from its reference (the loop has left the small
    signal: a sigma fitted there means nothing) or does not decay (DECAYING_PER_S)."""
    sigma = max(decay_rate_per_s(a, rate_hz) for a in angles_rad)
    with np.errstate(invalid="ignore"):
        away = any(not np.all(np.abs(a - r) <= EXCURSION_RAD) for a, r in zip(angles_rad, reference_rad))
    return away or sigma >= DECAYING_PER_S, sigma


def _judge(run: RunData, channels: list[int], reference: tuple[float, float, float],
           rate_hz: float) -> tuple[bool, float, float | None]:
    """(it grows, sigma, the median actuation delay in ms) of a recorded run; a run cut short grows."""
    states, _ = run.judged_states
    order = np.argsort(states["seq"], kind="stable")
    angles = [states[CHANNEL_ANGLE[CHANNELS[i]]][order] for i in channels]
    grows, sigma = judge_angles(angles, [reference[i] for i in channels], rate_hz)
    delay = run.actuations.get("delay_ns", np.empty(0))
    delay = delay[delay >= 0]
    return grows or not run.complete, sigma, (float(np.median(delay)) / 1e6 if delay.size else None)


def reflown_judgement(run: RunData, channels: list[int], reference: tuple[float, float, float],
                      rate_hz: float) -> tuple[bool, float] | None:
    """(it grows, sigma) of the model flown at the delays the run really flew, each command at the
    period and offset the plant recorded (hil/offline/replay.py): jitter, late answers and
    failsafe periods included. None where the recording cannot be re-flown."""
    try:
        re = replay(run)
    except ModelDomainError:
        return True, math.inf  # the model left its domain at those delays, as a diverged run does
    except (ReplayError, ValueError):
        return None
    angles = [re.state[:, ANGLE_OF[i]] for i in channels]
    return judge_angles(angles, [reference[i] for i in channels], rate_hz)


def model_judgement(scenario: Scenario, controller: str | AutopilotConfig, delay_ms: float,
                    channels: list[int]) -> tuple[bool, float]:
    """(it grows, sigma) of the model at a constant command delay: the scenario flown offline and
    judged as the rig's recordings are (by the bending's growth where the vehicle bends)."""
    config = AutopilotConfig(controller) if isinstance(controller, str) else controller
    traj = simulate(replace(scenario, command_delay=CommandDelay(delay_ms / 1e3)), config)
    bent = scenario.structure.bent_channels
    if bent:
        return _growth_verdict(traj.structure_growth(scenario.rate_hz, bent))
    ref = scenario.command.as_tuple()
    return judge_angles([traj.angle(CHANNELS[i]) for i in channels], [ref[i] for i in channels], scenario.rate_hz)


def _growth_verdict(growth: dict[str, float | None]) -> tuple[bool, float]:
    """(it grows, the fastest growth rate) of the bending as sensed (logs/structure_growth.py):
    the runs here have no sensor noise to flatten a decay, so a mode grows when its RMS trends up
    (MODE_DECAYING_PER_S)."""
    rates = [r for r in growth.values() if r is not None]
    fastest = max(rates) if rates else -math.inf
    return fastest >= MODE_DECAYING_PER_S, fastest


def rig_check(scenario: Scenario, controller: str, boundary_ms: float, duration_s: float,
              modes: tuple[str, ...] = ("lockstep", "realtime"), out_dir: str | None = None,
              offsets_periods: tuple[float, ...] = OFFSETS_PERIODS, config: AutopilotConfig | None = None,
              config_path: str | None = None) -> list[dict[str, Any]]:
    """Runs of the rig `offsets_periods` (default one and a half periods) either side of
    `boundary_ms`, per mode, each `duration_s` long (hil.margins.time_domain.boundary_run_s). With
    bending modes a run is judged by the bending's growth as sensed (the boundary is then the
    mode's delay margin where it binds); `config` / `config_path`: the autopilot's configuration
    (its structural filters) for the model and the rig."""
    period_ms = 1e3 / scenario.rate_hz
    excited = [i for i, v in enumerate(scenario.command.as_tuple()) if v != 0.0]
    rows = []
    with tempfile.TemporaryDirectory(prefix="hil-margins-rig-") as tmp:
        folder = Path(out_dir or tmp)
        folder.mkdir(parents=True, exist_ok=True)
        for mode in modes:
            for offset in offsets_periods:
                delay_ms = boundary_ms + offset * period_ms
                flown = replace(clean(scenario), duration_s=duration_s)
                if mode == "lockstep":
                    flown = replace(flown, command_delay=CommandDelay(delay_ms / 1e3))
                else:
                    flown = replace(flown, faults=(f"rx:delay={delay_ms / 1e3:.6f}",))
                name = f"{mode}-{delay_ms:.2f}ms"
                path = folder / f"{name}.toml"
                path.write_text(to_toml(flown.to_dict()), encoding="utf-8")
                stale = math.ceil(delay_ms / period_ms) + 20  # the watchdog raised for the run, and said so
                res = run_rehearsal(Rehearsal(str(path), "mavlink", mode, controller, str(folder / f"{name}.mcap"),
                                              free_udp_port(), quiet=True, autopilot_config=config_path,
                                              plant_args=("--stale-after-periods", str(stale))))
                run = read_recording(folder / f"{name}.mcap")  # once, for the judgement and the re-flight
                grows, sigma, flown_ms = _judge(run, excited, scenario.command.as_tuple(), scenario.rate_hz)
                if scenario.structure.bent_channels:
                    grows, sigma = _growth_verdict(bending_growth(run))
                    grows = grows or not run.complete
                diverged = (res.get("plant") or {}).get("outcome", "").startswith("diverged")
                at_ms = flown_ms if flown_ms is not None else delay_ms
                model_grows, model_sigma = model_judgement(flown, config or controller, at_ms, excited)
                # The re-flight judges rigid angles: with bending, the model at the median delay.
                reflown = None if scenario.structure.bent_channels else reflown_judgement(
                    run, excited, scenario.command.as_tuple(), scenario.rate_hz)
                # The model at the delays really flown: the re-flight where the recording allows
                # it (a realtime run's delays vary, and under load by milliseconds), else the
                # model at the median delay.
                expected = model_grows if reflown is None else reflown[0]
                rows.append({"mode": mode, "delay_asked_ms": delay_ms, "actuation_delay_p50_ms": flown_ms,
                             "sigma_per_s": sigma, "model_sigma_per_s": model_sigma,
                             "reflown_sigma_per_s": None if reflown is None else reflown[1],
                             "expected_from": "median delay" if reflown is None else "re-flight",
                             "grows": grows or diverged, "expected_to_grow": expected,
                             "agrees": (grows or diverged) == expected, "stale_after_periods": stale,
                             # What else makes a run "grow" than its sigma, so a disagreement says
                             # which side said what (an excursion is the rest: EXCURSION_RAD).
                             "recording_complete": run.complete, "diverged": diverged,
                             "channels_judged": [CHANNELS[i] for i in excited]})
    return rows


def rig_study(scenario: Scenario, config: AutopilotConfig, rows: list[dict[str, Any]], out_dir: str | None = None,
              config_path: str | None = None) -> dict[str, Any] | None:
    """`hil margins --rig`: the rig flown around the delay margin that binds, in the channels the
    scenario steps (an unstepped channel sits at rest and shows no growth). None where no stepped
    channel has a finite margin."""
    command = scenario.command.as_tuple()
    excited = [r for r in rows if binding_delay_margin_ms(r) is not None
               and command[CHANNELS.index(r["channel"])] != 0.0]
    if not excited:
        return None
    tight = min(excited, key=binding_delay_margin_ms)
    boundary = binding_delay_margin_ms(tight)
    runs = rig_check(scenario, config.controller, boundary, boundary_run_s(scenario, rows), out_dir=out_dir,
                     config=config, config_path=config_path)
    return {"boundary_ms": boundary, "binding": binding(tight)[1],
            "judged_by": "bending" if scenario.structure.bending else "peaks", "runs": runs}
