"""`hil rehearse`: plant server and autopilot as two processes, then the metrics from the recording."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.margins.budget import budget_for_run
from hil.rig.explain import explain
from hil.rig.foreign import autopilot_argv
from hil.rig.processes import python_module, session_signing_env, start, stop, wait_until_ready
from logs.loop_metrics import run_results
from logs.recording import read_recording
from plant_server.scenario import load_scenario
from rig_support.process_tuning import RtPlan

DEFAULT_PORT = 14560
STARTUP_MARGIN_S = 60.0


# A plant that compiles its kernels without a cache under software emulation (tools/vcan-vm) can
# take minutes to listen: it is waited for, and said so, up to this long.
STARTUP_LIMIT_S = 1800.0
# The plant waits this long for the autopilot that the rehearsal starts once the plant listens:
# an autopilot importing its libraries on an emulated or loaded CPU needed more than the plant's
# own default of 30 s (a caller's --wait-s in plant_args wins).
AUTOPILOT_WAIT_S = 120.0
STARTUP_NOTE_EVERY_S = 30.0


def _await_plant(plant: subprocess.Popen, ready: Path, quiet: bool) -> None:
    """Wait for the plant to listen while it is alive (it may be compiling), saying so now and then."""
    t0 = time.monotonic()
    while not wait_until_ready(plant, ready, STARTUP_NOTE_EVERY_S):
        waited = time.monotonic() - t0
        if plant.poll() is not None:
            return  # it exited: its status and message say why
        if waited >= STARTUP_LIMIT_S:
            stop(plant)
            raise RuntimeError(f"the plant did not start listening within {STARTUP_LIMIT_S:g} s: stopped")
        if not quiet:
            print(f"hil rehearse: the plant is still starting after {waited:.0f} s (compiling its kernels, "
                  "no cache or an emulated CPU?); waiting", file=sys.stderr, flush=True)


@dataclass(frozen=True)
class Rehearsal:
    scenario: str = "paper-nominal"
    transport: str = "mavlink"
    mode: str = "realtime"
    controller: str = "pd"
    out: str | None = None
    port: int = DEFAULT_PORT
    can_interface: str | None = None
    can_channel: str | None = None
    duration_s: float | None = None
    rate_hz: float | None = None
    countdown_s: float | None = None  # None: the scenario's (default: 1 s in realtime, none in lockstep)
    plant_args: tuple[str, ...] = ()
    autopilot_args: tuple[str, ...] = ()
    quiet: bool = False
    record: bool = True
    signing: bool = True  # MAVLink: sign the link with a fresh key for this run
    live: str | None = None  # [HOST:]PORT of a Foxglove live view
    gcs: str | None = None  # read-only ground-station stream (pymavlink connection string)
    rt: RtPlan | None = None  # SCHED_FIFO, CPU placement and frozen GC for every process
    autopilot_config: str | None = None  # the autopilot's TOML ([pd], [fuzzy]); recorded for replays
    # Another build instead of the Python autopilot (hil/rig/foreign.py: {url} or {port} replaced, else
    # the rehearsal's link flags appended: MAVLink's URL, or CAN's --transport can flags).
    autopilot_command: str | None = None
    command_timing: str = "arrival"  # realtime: when a command acts (plant-server --command-timing)
    # Share of the delay margin the actuation delay may use: the timing budget (hil margins),
    # computed when given (hil rehearse and hil bench give it; None: not computed).
    latency_budget: float | None = None
    # Commands each process is started under (a profiler: hil bench profile; a network
    # namespace: hil two-hosts).
    plant_wrapper: tuple[str, ...] = ()
    autopilot_wrapper: tuple[str, ...] = ()
    plant_host: str = "127.0.0.1"  # MAVLink: the address the plant listens on and the autopilot sends to
    autopilot_sends_to: str | None = None  # ... unless the autopilot is told another (a wrong address)
    # MAVLink: a key file both processes read (mode 600), instead of a fresh key in the environment.
    signing_key_file: str | None = None

    def out_path(self) -> Path:
        if self.out:
            return Path(self.out)
        name = Path(self.scenario).stem
        return Path("out") / f"{name}-{self.controller}-{self.transport}-{self.mode}.mcap"


def _link_args(r: Rehearsal, role: str) -> list[str]:
    if r.transport == "mavlink":
        key = ["--signing-key-file", r.signing_key_file] if r.signing_key_file else []
        url = f"udpin:{r.plant_host}:{r.port}" if role == "plant" else \
            f"udpout:{r.autopilot_sends_to or r.plant_host}:{r.port}"
        return ["--transport", "mavlink", "--mavlink", url, *key]
    args = ["--transport", "can"]
    if r.can_interface:
        args += ["--can-interface", r.can_interface]
    if r.can_channel:
        args += ["--can-channel", r.can_channel]
    return args


def _foreign_argv(r: Rehearsal) -> list[str]:
    """Another build's argv, given this rehearsal's link (MAVLink: its udpout URL; CAN: its flags)."""
    assert r.autopilot_command is not None
    link = _link_args(r, "autopilot")
    if r.transport == "mavlink":
        return autopilot_argv(r.autopilot_command, link[3])
    return autopilot_argv(r.autopilot_command, "", link)


def run_rehearsal(r: Rehearsal) -> dict[str, Any]:
    """Run both processes to the end of the scenario; returns results, summaries and exit codes."""
    scenario = load_scenario(r.scenario)  # fail here, with the scenario's own message, not in a child
    scenario.check_transport(r.transport)
    if r.countdown_s is not None:
        scenario = scenario.with_countdown(r.countdown_s)
    scenario.countdown_periods(r.mode)
    # Before any process starts: one line, not one from each process.
    if r.transport == "mavlink":
        from protocols.mavlink_link import refuse_a_held_port

        if not r.plant_wrapper:  # in a network namespace of its own, the plant checks there
            refuse_a_held_port(f"udpin:{r.plant_host}:{r.port}")
    else:
        from protocols.can_link import refuse_missing_socketcan

        refuse_missing_socketcan(r.can_interface)
    config_label: list[str] = []
    foreign_argv = _foreign_argv(r) if r.autopilot_command is not None else []
    if r.autopilot_command is not None:
        if r.autopilot_config:
            raise ValueError("--config configures the Python autopilot: give the build its own (the C build: "
                             "--params FILE, from `autopilot params --config FILE`)")
        config_label = ["--label", f"autopilot_command={r.autopilot_command}"]
        program = foreign_argv[0]
        told = [foreign_argv[i + 1] for i, a in enumerate(foreign_argv[:-1]) if a == "--controller"]
        if told and told[-1] != r.controller:
            # The recording's controller label is what review's re-flight and the explanation fly.
            raise ValueError(f"--autopilot-command runs --controller {told[-1]} but the rehearsal is --controller "
                             f"{r.controller}: give hil rehearse the same --controller")
        if shutil.which(program) is None:  # before the plant starts: one line, not one from each process
            raise ValueError(f"the autopilot command does not start: {program}: not an executable file")
    if r.autopilot_config:
        from autopilot.config import load_autopilot_config

        load_autopilot_config(r.autopilot_config, r.controller)  # its own one-line error, here
        config_label = ["--label", "autopilot_config=" + Path(r.autopilot_config).read_text(encoding="utf-8")]
    duration = r.duration_s or scenario.duration_s
    out = r.out_path()
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="hil-rehearse-") as tmp:
        plant_summary, ap_summary = Path(tmp) / "plant.json", Path(tmp) / "autopilot.json"
        ready = Path(tmp) / "plant.ready"
        plant_argv = [*r.plant_wrapper, *python_module("plant_server.cli", [
            "--scenario", r.scenario, *_link_args(r, "plant"), "--mode", r.mode,
            *(["--record", str(out)] if r.record else []),
            *(["--live", r.live] if r.live else []), *(["--gcs", r.gcs] if r.gcs else []),
            "--summary-json", str(plant_summary), "--label", f"controller={r.controller}", *config_label,
            "--command-timing", r.command_timing, "--ready-file", str(ready),
            *(["--duration-s", str(r.duration_s)] if r.duration_s else []),
            *(["--countdown-s", str(r.countdown_s)] if r.countdown_s is not None else []),
            *(["--rate-hz", str(r.rate_hz)] if r.rate_hz else []),
            *(["--quiet"] if r.quiet else []), *(r.rt.plant_args() if r.rt else []),
            "--wait-s", str(AUTOPILOT_WAIT_S), *r.plant_args])]
        if r.autopilot_command is not None:  # another build: its own flags, then the rehearsal's extra ones
            ap_argv = [*r.autopilot_wrapper, *foreign_argv, *r.autopilot_args]
        else:
            ap_argv = [*r.autopilot_wrapper, *python_module("autopilot.cli", [
                *_link_args(r, "autopilot"), "--controller", r.controller, "--summary-json", str(ap_summary),
                "--max-runtime-s", str(duration * 20 + STARTUP_MARGIN_S),
                *(["--config", r.autopilot_config] if r.autopilot_config else []),
                *(["--quiet"] if r.quiet else []), *(r.rt.autopilot_args() if r.rt else []), *r.autopilot_args])]
        env = session_signing_env(r.signing and r.transport == "mavlink" and not r.signing_key_file)
        plant = start(plant_argv, env)
        # Start the autopilot once the plant listens, or its first messages go nowhere.
        _await_plant(plant, ready, quiet=r.quiet)
        try:
            autopilot = start(ap_argv, env)
        except OSError as exc:  # a foreign build's command that does not start
            stop(plant)
            raise ValueError(f"the autopilot command does not start: {ap_argv[0]}: {exc.strerror}") from None
        try:
            plant_status = plant.wait(timeout=duration * 20 + STARTUP_MARGIN_S)
        except subprocess.TimeoutExpired:
            plant_status = stop(plant)
        finally:
            if plant.poll() is None:  # interrupted (Ctrl-C): stop cleanly so the recording is finalised
                plant_status = stop(plant)
            try:
                ap_status = autopilot.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                ap_status = stop(autopilot)
        summaries = {}
        for name, path in (("plant", plant_summary), ("autopilot", ap_summary)):
            summaries[name] = json.loads(path.read_text()) if path.exists() else None
    if r.record and out.exists():
        run = read_recording(out)
        results = run_results(run)
        explanation = explain(run)
        if explanation is not None:
            results["explanation"] = explanation
            results["flags"] += explanation["flags"]
        if r.latency_budget is not None:
            budget = budget_for_run(run, results["loop"], r.latency_budget)
            if budget is not None:
                results["timing_budget"] = budget
    else:
        results = {"results": {}, "warnings": ["no recording"]}
    results["recording"] = str(out)
    results["signed"] = (r.signing or bool(r.signing_key_file)) and r.transport == "mavlink"
    results["rt"] = r.rt is not None
    results["plant"] = summaries["plant"]
    results["autopilot"] = summaries["autopilot"]
    results["exit_status"] = {"plant": plant_status, "autopilot": ap_status}
    return results
