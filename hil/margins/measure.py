"""`hil margins --measure`: the loop's frequency response measured in the rig.

During a lockstep rehearsal the plant adds a small multisine d to the pitch command it applies
(a loop-break injection at the swing command, recorded on /plant/injection). The plant's input
is then v = u + d, with u the autopilot's command, and the broken loop is L = -U / V at each
injected frequency (the loop's own response to d: u = -L v). Both spectra come from the
recording alone, over a whole number of periods of every injected sine after the step's
transient. The analysis loop of hil margins is the same break, so the two compare directly.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader

from autopilot.attitude import AutopilotConfig
from hil.margins.analysis import analyse
from hil.margins.controller_response import loop_controllers
from hil.margins.extra import MarginsError
from hil.margins.linear_plant import plant_response, schedule_points
from hil.margins.loop import broken_loop
from hil.rig.processes import free_udp_port
from hil.rig.rehearse import Rehearsal, run_rehearsal
from logs import json_codec
from logs.recording import read_recording
from logs.topics import INJECTION_TOPIC
from plant_server.scenario import Scenario, to_toml
from rig_support.axes import PITCH

SETTLE_S = 2.0  # the step's transient, left out of the spectra
WINDOW_S = 4.0  # the analysed stretch: every injected frequency makes whole cycles in it
# DFT bins of the window: around the PD's crossover on the paper's pitch loop, and around its
# phase crossover near Nyquist.
BINS = (3, 6, 10, 13, 15, 17, 20, 25, 35, 50, 980, 1000)
AMPLITUDE_RAD = 0.02


def injected_frequencies(window_s: float = WINDOW_S, bins: tuple[int, ...] = BINS) -> np.ndarray:
    return 2 * math.pi * np.array(bins) / window_s


def _injection(path: Path) -> dict[int, float]:
    """seq -> the pitch injection of that period, from /plant/injection."""
    out = {}
    with path.open("rb") as f:
        for _, _, message in make_reader(f).iter_messages(topics=[INJECTION_TOPIC]):
            doc = json_codec.loads(message.data)
            out[int(doc["seq"])] = float(doc["injection_rad"][0])
    return out


def measured_loop(path: Path, rate_hz: float, w_rad_s: np.ndarray) -> np.ndarray:
    """L(w) = -U/V at the injected frequencies, from a recording."""
    run = read_recording(path)
    c = run.commands
    u_by_seq = dict(zip(c["state_seq"].tolist(), c["delta_theta_rad"].tolist()))
    d_by_seq = _injection(path)
    start = round(SETTLE_S * rate_hz)
    n = round(WINDOW_S * rate_hz)
    seqs = range(start, start + n)
    missing = [k for k in seqs if k not in u_by_seq or k not in d_by_seq]
    if missing:
        raise MarginsError(f"{path}: the recording lacks commands or injections for {len(missing)} of the "
                             f"{n} analysed periods (from step {missing[0]})")
    u = np.array([u_by_seq[k] for k in seqs])
    d = np.array([d_by_seq[k] for k in seqs])
    v = u + d
    t = np.arange(start, start + n) / rate_hz
    basis = np.exp(-1j * np.outer(w_rad_s, t))  # the DFT at exactly the injected frequencies
    return -(basis @ u) / (basis @ v)


def margins_from_points(w: np.ndarray, loop: np.ndarray) -> dict[str, float | None]:
    """Crossovers by interpolation between measured points (log |L| and unwrapped phase
    against log w): PM and its crossover, DM, and GM where the phase crosses -180 degrees."""
    mag = np.log(np.abs(loop))
    phase = np.unwrap(np.angle(loop))
    lw = np.log(w)
    out: dict[str, float | None] = {"pm_deg": None, "pc_w_rad_s": None, "dm_ms": None, "gm_db": None,
                                    "gm_w_rad_s": None}
    for k in range(len(w) - 1):
        if mag[k] >= 0.0 > mag[k + 1] and out["pm_deg"] is None:
            f = mag[k] / (mag[k] - mag[k + 1])
            wc = math.exp(lw[k] + f * (lw[k + 1] - lw[k]))
            pm = math.degrees(phase[k] + f * (phase[k + 1] - phase[k])) + 180.0
            out |= {"pm_deg": pm, "pc_w_rad_s": wc, "dm_ms": 1e3 * math.radians(pm) / wc}
        a, b = phase[k] + math.pi, phase[k + 1] + math.pi
        if a >= 0.0 > b and out["gm_db"] is None:
            f = a / (a - b)
            out |= {"gm_db": -20 * (mag[k] + f * (mag[k + 1] - mag[k])) / math.log(10),
                    "gm_w_rad_s": math.exp(lw[k] + f * (lw[k + 1] - lw[k]))}
    return out


def measure(scenario: Scenario, controller: str, out_dir: str | None = None, config: AutopilotConfig | None = None,
            config_path: str | None = None) -> dict[str, Any]:
    """Fly the lockstep rig with the injection; the measured loop beside the analysis. `config` /
    `config_path`: the autopilot's configuration (its gains and structural filters) for the
    analysis and the rig's autopilot alike (default: the paper's)."""
    if scenario.command.pitch_rad == 0.0:
        raise MarginsError(f"{scenario.source}: --measure injects on the pitch loop, which has no step here")
    w = injected_frequencies()
    if w.max() >= math.pi * scenario.rate_hz:
        w = w[w < 0.9 * math.pi * scenario.rate_hz]
    flown = replace(scenario, duration_s=SETTLE_S + WINDOW_S + 0.1, sensors=replace(scenario.sensors, enabled=False),
                    disturbance=type(scenario.disturbance)())
    spec = ",".join(f"{x:.9g}" for x in w) + f":{AMPLITUDE_RAD:g}"
    with tempfile.TemporaryDirectory(prefix="hil-margins-measure-") as tmp:
        folder = Path(out_dir or tmp)
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / "measure.toml"
        path.write_text(to_toml(flown.to_dict()), encoding="utf-8")
        rec = folder / "measure.mcap"
        res = run_rehearsal(Rehearsal(str(path), "mavlink", "lockstep", controller, str(rec), free_udp_port(),
                                      quiet=True, autopilot_config=config_path, plant_args=("--multisine", spec)))
        if res["exit_status"]["plant"] != 0:
            raise MarginsError(f"the measuring run failed: {(res.get('plant') or {}).get('outcome')}")
        loop = measured_loop(rec, flown.rate_hz, w)
    config = config or AutopilotConfig(controller)
    c = loop_controllers(config, w, flown.rate_hz)
    analytic = broken_loop(plant_response(flown, w, schedule_points(flown)[0][1]), c, PITCH)
    rows = [{"w_rad_s": float(wk), "measured_db": 20 * math.log10(abs(a)), "analysis_db": 20 * math.log10(abs(b)),
             "measured_deg": math.degrees(np.angle(a)), "analysis_deg": math.degrees(np.angle(b))}
            for wk, a, b in zip(w, loop, analytic)]
    return {"frequencies": rows, "measured": margins_from_points(w, loop),
            "analysis_points": margins_from_points(w, analytic),
            "analysis": next(r for r in analyse(flown, config) if r["channel"] == "pitch"),
            "amplitude_rad": AMPLITUDE_RAD, "window_s": WINDOW_S, "settle_s": SETTLE_S}
