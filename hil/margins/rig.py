"""`hil margins --rig`: the delay margin confirmed through the real two-process loop.

Around the offline boundary (the frequency-domain delay margin, confirmed by the batch
engine), the scenario is flown by `hil rehearse`: in lockstep with the modelled command delay,
and in realtime with a command-path delay fault on the plant (`rx:delay=...`), so that the
delay the vehicle feels is the fault's plus the loop's own. Each run is judged from its
recording alone, by the same envelope rule as the offline sweep, against the delay it really
flew (the recorded actuation delay's median). Delays of many periods would trip the plant's
watchdog (a command older than `stale_after_periods`): the sweep raises it for the run.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from hil.margins.analysis import CHANNELS, _grows
from plant_server.command_timing import CommandDelay
from plant_server.scenario import Scenario, to_toml

OFFSETS_PERIODS = (-1.5, 1.5)  # around the boundary: one run each side, clear of it by more than a period


def _judge(path: Path, channels: list[int], reference: tuple[float, float, float]) -> tuple[bool, float | None]:
    """(the envelope grows, the median actuation delay in ms) from a recording."""
    from logs.recording import read_recording

    run = read_recording(path)
    states, _ = run.judged_states
    order = np.argsort(states["seq"], kind="stable")
    angles = np.column_stack([states[k][order] for k in ("phi_rad", "psi_rad", "theta_rad")])[:, None, :]
    grows = any(bool(_grows(angles, i, reference[i])[0]) for i in channels) or not run.complete
    delay = run.actuations.get("delay_ns", np.empty(0))
    delay = delay[delay >= 0]
    return grows, (float(np.median(delay)) / 1e6 if delay.size else None)


def rig_check(scenario: Scenario, controller: str, boundary_ms: float, duration_s: float,
              modes: tuple[str, ...] = ("lockstep", "realtime"), out_dir: str | None = None,
              offsets_periods: tuple[float, ...] = OFFSETS_PERIODS) -> list[dict[str, Any]]:
    """Runs of the rig `offsets_periods` (default one and a half periods) either side of
    `boundary_ms`, per mode, each `duration_s` long (hil.margins.analysis.run_duration_s)."""
    from hil.rig.processes import free_udp_port
    from hil.rig.rehearse import Rehearsal, run_rehearsal

    period_ms = 1e3 / scenario.rate_hz
    excited = [i for i, v in enumerate(scenario.command.as_tuple()) if v != 0.0]
    rows = []
    with tempfile.TemporaryDirectory(prefix="hil-margins-rig-") as tmp:
        folder = Path(out_dir or tmp)
        folder.mkdir(parents=True, exist_ok=True)
        for mode in modes:
            for offset in offsets_periods:
                delay_ms = boundary_ms + offset * period_ms
                flown = replace(scenario, duration_s=duration_s, sensors=replace(scenario.sensors, enabled=False),
                                disturbance=type(scenario.disturbance)())
                if mode == "lockstep":
                    flown = replace(flown, command_delay=CommandDelay(delay_ms / 1e3))
                else:
                    flown = replace(flown, faults=(f"rx:delay={delay_ms / 1e3:.6f}",))
                name = f"{mode}-{delay_ms:.2f}ms"
                path = folder / f"{name}.toml"
                path.write_text(to_toml(flown.to_dict()), encoding="utf-8")
                stale = math.ceil(delay_ms / period_ms) + 20  # the watchdog raised for the run, and said so
                res = run_rehearsal(Rehearsal(str(path), "mavlink", mode, controller, str(folder / f"{name}.mcap"),
                                              free_udp_port(), quiet=True,
                                              plant_args=("--stale-after-periods", str(stale))))
                grows, flown_ms = _judge(folder / f"{name}.mcap", excited, scenario.command.as_tuple())
                diverged = (res.get("plant") or {}).get("outcome", "").startswith("diverged")
                expected = (flown_ms if flown_ms is not None else delay_ms) > boundary_ms
                rows.append({"mode": mode, "delay_asked_ms": delay_ms, "actuation_delay_p50_ms": flown_ms,
                             "grows": grows or diverged, "expected_to_grow": expected,
                             "agrees": (grows or diverged) == expected, "stale_after_periods": stale,
                             "channels_judged": [CHANNELS[i] for i in excited]})
    return rows
