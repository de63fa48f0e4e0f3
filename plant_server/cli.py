"""`plant-server`: the real-time plant process."""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
from dataclasses import replace
from pathlib import Path

from logs.recorder import OutputsUnavailable, Recorder
from logs.run_metadata import run_metadata
from plant_server.command_timing import COMMAND_TIMINGS, command_timing_label
from plant_server.scenario import ScenarioError, load_scenario
from plant_server.server import FAILSAFE_POLICIES, MODES, NoAutopilot, PlantServer, ServerConfig
from protocols.config import add_link_arguments, link_config, open_link
from protocols.link import LOCKSTEP_SPIN_S
from protocols.mavlink_signing import SigningKeyError
from protocols.messages import Node
from protocols.peer_binding import parse_address
from rig_support.cli_types import nonneg_float, nonneg_int, positive_float, positive_int, rt_priority
from rig_support.process_tuning import hold_cpu_latency, polling_note, running_realtime, spin_s, tune_process

# 4: the run finished but did not test the autopilot (loop never closed, mostly failsafe,
# recording failed): its summary's "warnings" say why.
EXIT_FAILED, EXIT_USAGE, EXIT_NO_AUTOPILOT, EXIT_DEGRADED = 1, 2, 3, 4


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="plant-server", description="Real-time plant server of the launch-vehicle rig.")
    p.add_argument("--scenario", default="paper-nominal", help="preset name or TOML path")
    add_link_arguments(p, "udpin:127.0.0.1:14560")
    p.add_argument("--autopilot-sysid", type=positive_int, metavar="ID",
                   help="MAVLink: obey only this autopilot system id (default: the first heartbeat's)")
    p.add_argument("--autopilot-address", metavar="HOST[:PORT]",
                   help="MAVLink UDP: obey only the autopilot sending from this host (any port: a restarted "
                        "autopilot re-binds) or from this one address (no re-binding)")
    p.add_argument("--mode", choices=MODES, default="realtime")
    p.add_argument("--rate-hz", type=positive_float, help="override the scenario's loop rate")
    p.add_argument("--duration-s", type=positive_float, help="override the scenario's duration")
    p.add_argument("--countdown-s", type=nonneg_float,
                   help="override the scenario's [run] countdown_s: the terminal count before T-0 "
                        "(default 1 s in realtime, none in lockstep)")
    p.add_argument("--record", metavar="FILE.mcap", help="record all traffic to this MCAP file")
    p.add_argument("--live", metavar="[HOST:]PORT", nargs="?", const="127.0.0.1:8765",
                   help="serve the run live over the Foxglove WebSocket protocol (default 127.0.0.1:8765; "
                   "needs --record and the [live] extra)")
    p.add_argument("--gcs", metavar="URL", help="read-only MAVLink stream for ground stations, e.g. "
                   "udpout:127.0.0.1:14550 (needs --record)")
    p.add_argument("--gcs-rate-hz", type=positive_float, default=25.0, help="ATTITUDE rate of --gcs (default 25)")
    p.add_argument("--failsafe", choices=FAILSAFE_POLICIES, default="hold",
                   help="on stale commands: hold the last valid command, or neutral (zero swing)")
    p.add_argument("--stale-after-periods", type=nonneg_int, default=5,
                   help="realtime: command age that counts as stale")
    p.add_argument("--command-timing", choices=COMMAND_TIMINGS, default="arrival",
                   help="realtime: a command acts at its arrival (default) or, the old rule for comparison, "
                        "over the whole period from the deadline after it")
    p.add_argument("--multisine", type=multisine, metavar="W1,W2,...:AMP",
                   help="add a multisine (rad/s, amplitude rad each, Schroeder phases) to the pitch command the "
                        "plant applies, recorded on /plant/injection: a loop-break injection (hil margins --measure)")
    p.add_argument("--command-timeout-s", type=positive_float, default=1.0, help="lockstep: wait per command")
    p.add_argument("--spin-us", type=nonneg_int, metavar="US",
                   help="lockstep: poll this long for each answer before blocking, which spares the wake-up of "
                        f"a blocked wait (default {round(LOCKSTEP_SPIN_S * 1e6)}, or 0 with --sched-fifo; "
                        "0: block at once)")
    p.add_argument("--wait-s", type=positive_float, default=30.0, help="wait this long for the autopilot's heartbeat")
    p.add_argument("--sched-fifo", type=rt_priority, metavar="PRIO", help="SCHED_FIFO at this priority if permitted")
    p.add_argument("--cpu", type=nonneg_int, help="pin to this CPU")
    p.add_argument("--freeze-gc", action="store_true", help="freeze and disable the garbage collector for the run")
    p.add_argument("--cpu-latency-us", type=nonneg_int, metavar="US",
                   help="hold the kernel's CPU latency QoS at this bound for the run (0: idle CPUs poll; needs root)")
    p.add_argument("--recorder-sched-fifo", type=rt_priority, metavar="PRIO", help="the recorder process's priority")
    p.add_argument("--recorder-cpu", type=nonneg_int, help="pin the recorder process to this CPU")
    p.add_argument("--summary-json", metavar="FILE", help="also write the run summary as JSON")
    p.add_argument("--label", action="append", default=[], metavar="KEY=VALUE",
                   help="recorded in the run metadata (e.g. controller=fuzzy); repeatable")
    p.add_argument("--quiet", action="store_true", help="no status lines")
    p.add_argument("--ready-file", metavar="FILE",
                   help="create FILE (a line 'ready') once the link is open and recording, and add a line "
                        "'connected' once the autopilot has connected, e.g. for a launcher to wait on")
    return p


def multisine(text: str) -> tuple[tuple[float, float, float], ...]:
    """W1,W2,...:AMP: one sine per frequency, Schroeder phases (a low crest factor)."""
    freqs, sep, amp = text.partition(":")
    try:
        ws = [float(w) for w in freqs.split(",")]
        a = float(amp)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected W1,W2,...:AMP in rad/s and rad, got {text!r}") from None
    if not sep or not ws or any(not (w > 0 and math.isfinite(w)) for w in ws) or not (a > 0 and math.isfinite(a)):
        raise argparse.ArgumentTypeError(f"expected positive finite W1,W2,...:AMP, got {text!r}")
    n = len(ws)
    return tuple((w, a, -math.pi * i * (i - 1) / n) for i, w in enumerate(ws, start=1))


def _write_whole(path: Path, text: str) -> None:
    """Replace `path` with `text` at once (a reader never sees it empty or half written); a file
    that cannot be written is said, and the run goes on."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    except OSError as exc:
        print(f"plant-server: cannot write the ready file {path}: {exc.strerror or exc}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    link = None
    try:
        scenario = load_scenario(args.scenario)
        if args.rate_hz is not None:
            scenario = replace(scenario, rate_hz=args.rate_hz)
        if args.duration_s is not None:
            scenario = replace(scenario, duration_s=args.duration_s)
        if args.countdown_s is not None:
            scenario = scenario.with_countdown(args.countdown_s)
        scenario.countdown_periods(args.mode)  # its own one-line error, before anything starts
        scenario.check_transport(args.transport)
        if args.mode == "realtime" and scenario.command_delay.active:
            raise ScenarioError(f"{scenario.source}: [run] command_delay_s models the delay of lockstep and offline "
                                "runs; in realtime the commands act when they arrive (add a delay with a fault, "
                                "e.g. [faults] specs = [\"rx:delay=2ms\"])")
        config = ServerConfig(mode=args.mode, wait_for_autopilot_s=args.wait_s,
                              command_timeout_s=args.command_timeout_s,
                              stale_after_periods=args.stale_after_periods, failsafe=args.failsafe,
                              command_timing=args.command_timing, multisine=args.multisine or ())
        address = None if args.autopilot_address is None else parse_address(args.autopilot_address)
        link = open_link(Node.PLANT, replace(link_config(args), peer_system_id=args.autopilot_sysid,
                                             peer_address=address))
        faults = [*scenario.faults, *args.fault]
        if faults:
            link.inject_faults(faults, scenario.fault_seed if args.fault_seed is None else args.fault_seed)
    except (ScenarioError, SigningKeyError, ValueError) as exc:
        if link is not None:  # a fault spec refused after the link opened
            link.close()
        print(f"plant-server: {exc}", file=sys.stderr)
        return EXIT_USAGE
    # The recorder thread must hand the GIL back within 50 us when the loop wakes up,
    # not after CPython's default 5 ms switch interval.
    sys.setswitchinterval(50e-6)
    for note in tune_process(args.sched_fifo, args.cpu, args.freeze_gc):
        print(f"plant-server: {note}", file=sys.stderr)
    config = replace(config, lockstep_spin_s=spin_s(args.spin_us, running_realtime(), LOCKSTEP_SPIN_S))
    if args.mode == "lockstep":
        print(f"plant-server: {polling_note(config.lockstep_spin_s, 'each answer')}", file=sys.stderr)
    if args.cpu_latency_us is not None:
        print(f"plant-server: {hold_cpu_latency(args.cpu_latency_us)}", file=sys.stderr)
    labels = {}
    for item in args.label:
        key, sep, value = item.partition("=")
        if not sep or not key:
            print(f"plant-server: --label wants KEY=VALUE, got {item!r}", file=sys.stderr)
            return EXIT_USAGE
        labels[f"label.{key}"] = value
    recorder = None
    if (args.live or args.gcs) and not args.record:
        print("plant-server: --live and --gcs are served from the recording: give --record FILE.mcap too",
              file=sys.stderr)
        return EXIT_USAGE
    if args.record:
        meta = run_metadata("plant-server", scenario=scenario, mode=args.mode, transport=args.transport, run={
            "failsafe": args.failsafe, "stale_after_periods": args.stale_after_periods, "faults": faults,
            "command_timing": command_timing_label(scenario.command_delay, args.mode, args.command_timing),
            "countdown_periods": scenario.countdown_periods(args.mode),
            **labels})
        try:
            recorder = Recorder(args.record, meta, live=args.live, gcs=args.gcs, gcs_rate_hz=args.gcs_rate_hz,
                                sched_fifo=args.recorder_sched_fifo, cpu=args.recorder_cpu)
        except OutputsUnavailable as exc:
            print(f"plant-server: {exc}", file=sys.stderr)
            link.close()
            return EXIT_USAGE
        if recorder.outputs and not args.quiet:
            print(f"plant-server: live view on {recorder.outputs}", file=sys.stderr)
        if args.gcs and not args.quiet:
            print(f"plant-server: ground-station stream on {args.gcs} (read-only)", file=sys.stderr)
        link.tap = recorder.tap
    log = None if args.quiet else sys.stderr
    try:  # compiles the kernels and announces the link: seconds, in which a stop or an error may come
        server = PlantServer(scenario, link, config, recorder, log)
    except BaseException as exc:
        link.close()
        if recorder is not None:
            recorder.close()  # the recording says what it has: the metadata, no steps
        if isinstance(exc, KeyboardInterrupt):
            print("plant-server: stopped by SIGINT while starting", file=sys.stderr)
            return EXIT_FAILED
        raise

    def on_signal(signum: int, _frame: object) -> None:
        server.request_stop(signal.Signals(signum).name)

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    if args.ready_file:
        ready_file = Path(args.ready_file)
        _write_whole(ready_file, "ready\n")
        server.on_connected = lambda: _write_whole(ready_file, "ready\nconnected\n")
    status = 0
    try:
        summary = server.run()
        if summary["outcome"].startswith("diverged"):
            status = EXIT_FAILED
        elif summary["warnings"]:
            status = EXIT_DEGRADED
    except NoAutopilot as exc:
        print(f"plant-server: {exc}", file=sys.stderr)
        summary, status = {"outcome": str(exc)}, EXIT_NO_AUTOPILOT
    finally:
        link.close()
        if recorder is not None:
            recorder.close()
    if recorder is not None:
        summary["recording"] = {"path": str(recorder.path), "messages": recorder.written,
                                "dropped": recorder.dropped, "failed": recorder.failed,
                                "recorder_cpu_s": recorder.cpu_s}
        if recorder.failed and not any("recording failed" in w for w in summary.get("warnings", [])):
            summary.setdefault("warnings", []).append(f"recording failed: {recorder.failed}")
        if recorder.failed and status == 0:
            status = EXIT_DEGRADED
    text = json.dumps(summary, indent=2, default=str)
    if args.summary_json:
        try:
            Path(args.summary_json).write_text(text, encoding="utf-8")
        except OSError as exc:  # the run is done and recorded: said, and the run's status kept
            print(f"plant-server: cannot write --summary-json {args.summary_json}: {exc.strerror or exc}",
                  file=sys.stderr)
            status = status or EXIT_DEGRADED
    if not args.quiet:
        print(format_summary(summary), file=sys.stderr)
    return status


def format_summary(s: dict) -> str:
    if "steps" not in s:
        return f"plant-server: {s['outcome']}"

    def us(v: float | None) -> str:
        return "-" if v is None else f"{v:.0f} us"

    link = s["link"]
    lines = [
        f"plant-server: {s['outcome']}: {s['steps']} steps, {s['sim_time_s']:.3f} s simulated in "
        f"{s['wall_time_s']:.3f} s ({s['realtime_factor']:.2f}x real time, {s['achieved_rate_hz']:.1f} Hz)",
        f"  latency p50 {us(s['latency_p50_us'])}, p99 {us(s['latency_p99_us'])}, max {us(s['latency_max_us'])}"
        f" over {s['latency_samples']} samples",
        f"  deadline misses {s['deadline_misses']} ({100 * s['deadline_misses'] / max(1, s['steps']):.2f} % of the "
        f"periods flown late; behind its clock in {s['behind_windows']} of {s['status_windows']} "
        f"{s['status_window_s']:g} s windows), "
        f"overruns {s['overruns']}, lateness p99 {us(s['lateness_p99_us'])}",
        f"  failsafe engaged {s['failsafe_engaged']}x ({s['failsafe_steps']} steps), command timeouts "
        f"{s['command_timeouts']}, watchdog stale {s['watchdog_stale']}, late commands discarded "
        f"{s['late_commands']}",
        f"  sent {sum(link['sent'].values())}, received {sum(link['received'].values())}, "
        f"rejected {dict(link['rejected']) or 0}, saturation {s['saturation_counts']}",
    ]
    cd = s.get("countdown")
    if cd:
        misses = "" if cd["deadline_misses"] is None else f", deadline misses {cd['deadline_misses']}"
        lines.append(f"  countdown {cd['duration_s']:.3f} s before T-0: answered {cd['answered']} of {cd['periods']} "
                     f"states, latency p50 {us(cd['latency_p50_us'])}, p99 {us(cd['latency_p99_us'])}, "
                     f"max {us(cd['latency_max_us'])}{misses}"
                     + ("; it drew its own sensor samples" if cd["sensor_samples_drawn"] else ""))
    if "recording" in s:
        lines.append(f"  recording {s['recording']['path']} ({s['recording']['messages']} messages)")
    lines += [f"plant-server: WARNING: {w}" for w in s.get("warnings", [])]
    lines += [f"plant-server: FLAG: {f}" for f in s.get("flags", [])]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
