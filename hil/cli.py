"""`hil`: the rig operator's command line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from autopilot.attitude import CONTROLLER_KINDS
from autopilot.config import ConfigError
from hil.margins.budget import DEFAULT_BUDGET
from logs.tables import format_metrics
from plant_server.command_timing import COMMAND_TIMINGS
from plant_server.scenario import ScenarioError, load_scenario
from rig_support.cli_types import nonneg_float, nonneg_int, port_number, positive_float, positive_int

EXIT_USAGE = 2


def _controllers(choice: str) -> list[str]:
    return list(CONTROLLER_KINDS) if choice == "both" else [choice]


def cmd_simulate(args: argparse.Namespace) -> int:
    from autopilot.config import load_autopilot_config
    from hil.offline.simulate import simulate

    scenario = load_scenario(args.scenario)
    try:
        configs = {c: load_autopilot_config(args.config, c) for c in _controllers(args.controller)}
    except ConfigError as exc:
        print(f"hil simulate: {exc}", file=sys.stderr)
        return EXIT_USAGE
    runs = {c: simulate(scenario, cfg) for c, cfg in configs.items()}
    results = {c: tr.metrics() for c, tr in runs.items()}
    bent = scenario.structure.bent_channels
    growth = {c: tr.structure_growth(scenario.rate_hz, bent) for c, tr in runs.items()} if bent else {}
    if args.plot:
        from hil.plots import plot_attitude

        plot_attitude(runs, Path(args.plot), f"hil simulate: {scenario.name}")
    written = []
    if args.out:
        from hil.offline.simulate import record_offline

        out = Path(args.out)
        for c, tr in runs.items():
            path = out if len(runs) == 1 else out.with_name(f"{out.stem}-{c}{out.suffix}")
            path.parent.mkdir(parents=True, exist_ok=True)
            written.append(record_offline(tr, scenario, c, path,
                                          Path(args.config).read_text(encoding="utf-8") if args.config else None))
    if args.json:
        doc = {"scenario": scenario.name, "results": results,
               "saturation_counts": {c: tr.saturation_counts for c, tr in runs.items()},
               "time_in_limits_s": {c: tr.limit_time_s() for c, tr in runs.items()},
               **({"bending_growth_per_s": growth} if growth else {})}
        print(json.dumps(doc, indent=2, allow_nan=False))
    else:
        print(f"scenario {scenario.name}: {scenario.rate_hz:g} Hz, {scenario.duration_s:g} s, "
              f"command pitch/yaw/roll = {scenario.command.pitch_rad:g}/{scenario.command.yaw_rad:g}/"
              f"{scenario.command.roll_rad:g} rad")
        print(format_metrics(results))
        for c, tr in runs.items():
            if any(tr.saturation_counts.values()):
                print(f"{c}: actuator saturated (periods per channel): {tr.saturation_counts}")
            limits = tr.limit_time_s()
            if any(v["rate_limit_s"] for v in limits.values()):
                print(f"{c}: time in rate limit / position limit [s]: " + ", ".join(
                    f"{ch} {v['rate_limit_s']:.3f} / {v['position_limit_s']:.3f}" for ch, v in limits.items()))
            if c in growth:
                from logs.structure_growth import describe

                print(f"{c}: " + "; ".join(describe(ch, r) for ch, r in growth[c].items()))
        if args.plot:
            print(f"plot written to {args.plot}")
        for path in written:
            print(f"recording written to {path}")
    return 0


def cmd_margins(args: argparse.Namespace) -> int:
    from autopilot.config import load_autopilot_config
    from hil.margins import report
    from hil.margins.analysis import LEFT_OUT, MarginsError
    from hil.margins.study import study

    scenario = load_scenario(args.scenario)
    try:
        configs = [load_autopilot_config(args.config, c) for c in _controllers(args.controller)]
        doc: dict = {"scenario": scenario.name, "rate_hz": scenario.rate_hz,
                     "command_delay_s": scenario.command_delay.delay_s, "left_out": list(LEFT_OUT), "controllers": {}}
        for config in configs:
            doc["controllers"][config.controller] = study(
                scenario, config, with_time_domain=args.time_domain, rig=args.rig, measure=args.measure,
                out_dir=args.rig_out, config_path=args.config)
    except (MarginsError, ConfigError) as exc:
        print(f"hil margins: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.plots:
        from logs.plotting import PlottingUnavailable

        try:
            doc["plots"] = [str(p) for p in report.write_plots(scenario, configs, [
                r for e in doc["controllers"].values() for r in e["rows"]], Path(args.plots))]
        except (PlottingUnavailable, OSError) as exc:
            print(f"hil margins: plots: {exc}", file=sys.stderr)
            return EXIT_USAGE
    if args.json:
        print(json.dumps(doc, indent=2, default=float))
        return 0
    print(f"hil margins: {scenario.name}, {scenario.rate_hz:g} Hz, each channel broken at its swing command with "
          f"the others closed, linearised at the commanded attitude"
          + (f", modelled command delay {1e3 * scenario.command_delay.delay_s:g} ms" if scenario.command_delay.active
             else ""))
    print(report.format_rows([r for e in doc["controllers"].values() for r in e["rows"]]))
    modes = report.format_modes([r for e in doc["controllers"].values() for r in e["rows"]])
    if modes is not None:
        print(modes)
    print("left out of the small-signal loop: " + "; ".join(LEFT_OUT))
    for name, entry in doc["controllers"].items():
        if "axis_slopes" in entry:
            s = entry["axis_slopes"]
            print(f"\nfuzzy PD at the origin: axis slopes dF/de = {s['de_rad_per_rad']:.3f} rad/rad, dF/d(de/dt) = "
                  f"{s['dde_rad_per_rad_s']:.4f} rad/(rad/s) (DM slopes); the margins above use the describing "
                  "function's small-signal limit (min-AND adds gain where e and de/dt share a sign)")
            print(report.format_amplitudes(entry["amplitudes"], "pitch"))
        if "limit_cycle" in entry:
            print(report.format_limit_cycle(entry["limit_cycle"]))
        if "time_domain" in entry:
            print(f"\n{name}: " + report.format_time_domain(entry["time_domain"], entry["rows"]))
        if "rig" in entry:
            print(f"\n{name}: " + report.format_rig(entry["rig"]))
        if "measured" in entry:
            print(f"\n{name}: " + report.format_measured(entry["measured"]))
    for p in doc.get("plots", []):
        print(f"plot: {p}")
    return 0


def _print_rehearsal(results: dict[str, Any]) -> None:
    """The tables of a two-process run (hil rehearse, hil two-hosts): metrics, loop, budget, then
    its warnings, flags and recording."""
    if results["results"]:
        print(format_metrics(results["results"]))
    if "loop" in results:
        from hil.rig.review import format_loop

        print(format_loop(results["loop"]))
    if "timing_budget" in results:
        from hil.rig.review import format_timing_budget

        print(format_timing_budget(results["timing_budget"]))
    if "explanation" in results:
        from hil.rig.explain import format_explanation

        print(format_explanation(results["explanation"]))
    for w in results.get("warnings", []):
        print(f"warning: {w}")
    for f in results.get("flags", []):
        print(f"flag: {f}")
    print(f"recording: {results['recording']}")


def cmd_two_hosts(args: argparse.Namespace) -> int:
    from hil.rig.two_hosts import LanError, format_two_hosts, run_two_hosts

    try:
        out = args.out or f"out/two-hosts-{args.transport}-{args.mode}.mcap"
        res = run_two_hosts(args.transport, args.mode, args.scenario, args.controller, args.duration_s, args.rate_hz,
                            args.netem, not args.no_rogue, out, args.autopilot_address, args.plant_address,
                            plant_args=("--wait-s", str(args.wait_s)))
    except (LanError, ScenarioError, ValueError) as exc:
        print(f"hil two-hosts: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.json:
        print(json.dumps(res, indent=2, allow_nan=False, default=str))
    else:
        print(format_two_hosts(res))
        _print_rehearsal(res)
    status = res["exit_status"]["plant"]
    if status != 0:
        print(f"hil two-hosts: plant-server exited with status {status}", file=sys.stderr)
    return status


def cmd_rehearse(args: argparse.Namespace) -> int:
    from hil.rig.rehearse import Rehearsal, run_rehearsal
    from rig_support.process_tuning import RtPlan, rt_permitted

    rt = None
    if args.rt != "off":
        ok, why = rt_permitted()
        if ok:
            rt = RtPlan()
            print(f"hil rehearse: real-time scheduling ON: {rt.describe()}", file=sys.stderr)
        elif args.rt == "on":
            print(f"hil rehearse: --rt: {why}", file=sys.stderr)
            return EXIT_USAGE
        else:
            print(f"hil rehearse: real-time scheduling off: {why}", file=sys.stderr)
    from protocols.faults import paths_for

    try:
        paths_for([*args.fault, *args.autopilot_fault])  # a bad spec: one line here, not one per process
    except ValueError as exc:
        print(f"hil rehearse: --fault: {exc}", file=sys.stderr)
        return EXIT_USAGE
    r = Rehearsal(args.scenario, args.transport, args.mode, args.controller, args.out, args.port,
                  args.can_interface, args.can_channel, args.duration_s, args.rate_hz, countdown_s=args.countdown_s,
                  quiet=args.json,
                  signing=not args.no_signing, live=args.live, gcs=args.gcs, rt=rt,
                  autopilot_config=args.config, command_timing=args.command_timing,
                  autopilot_command=args.autopilot_command,
                  latency_budget=args.latency_budget,
                  plant_args=tuple(f"--fault={spec}" for spec in args.fault),
                  autopilot_args=tuple(f"--fault={spec}" for spec in args.autopilot_fault))
    try:
        results = run_rehearsal(r)
    except (ScenarioError, ValueError) as exc:  # a bad scenario or config, a port another process holds
        print(f"hil rehearse: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except RuntimeError as exc:  # a plant that never started listening
        print(f"hil rehearse: {exc}", file=sys.stderr)
        return 1
    status = results["exit_status"]
    if args.json:
        print(json.dumps(results, indent=2, allow_nan=False, default=str))
    else:
        print(f"rehearsal {r.scenario}: {r.controller} over {r.transport}, {r.mode}")
        _print_rehearsal(results)
    if status["plant"] != 0:
        print(f"hil rehearse: plant-server exited with status {status['plant']}", file=sys.stderr)
        return 1
    return 0


def _check_a_build(command: str, args: argparse.Namespace, check: Any, text: Any) -> int:
    """hil replay and hil conformance: the port refused if held, the check run, its result
    printed (text or JSON); exit 0 passed, 1 failed, 2 for what stopped it from starting."""
    from hil.rig.foreign import ForeignStartError
    from hil.rig.wire_replay import ReplayInputError
    from protocols.mavlink_link import refuse_a_held_port

    try:
        refuse_a_held_port(f"udpin:127.0.0.1:{args.port}")
        result = check()
    except (ForeignStartError, ReplayInputError, ScenarioError, ValueError) as exc:
        print(f"hil {command}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(json.dumps(result.as_dict(), indent=2) if args.json else text(result))
    return 0 if result.passed else 1


def cmd_replay(args: argparse.Namespace) -> int:
    from hil.rig.wire_replay import fly_again, format_fly_again, format_wire_replay, replay_over_wire

    if args.fly:
        return _check_a_build("replay", args, lambda: fly_again(args.recording, args.autopilot, args.port, args.out,
                                                                args.tolerance_rad), format_fly_again)
    if args.out:
        print("hil replay: --out is for --fly (the open-loop replay records nothing)", file=sys.stderr)
        return EXIT_USAGE
    return _check_a_build("replay", args, lambda: replay_over_wire(args.recording, args.autopilot, args.port,
                                                                   args.tolerance_rad), format_wire_replay)


def cmd_conformance(args: argparse.Namespace) -> int:
    from hil.rig.conformance import Wire, format_conformance, run_conformance

    wire = Wire(args.transport, args.port, args.can_interface, args.can_channel)
    if wire.transport == "can":
        from protocols.can_link import refuse_missing_socketcan

        try:
            refuse_missing_socketcan(args.can_interface)
        except ValueError as exc:
            print(f"hil conformance: {exc}", file=sys.stderr)
            return EXIT_USAGE
    return _check_a_build("conformance", args,
                          lambda: run_conformance(args.autopilot, args.port, wire, args.lockstep_states),
                          format_conformance)


def cmd_review(args: argparse.Namespace) -> int:
    from hil.rig import review

    try:
        run, doc = review.load(args.recording, args.latency_budget)
        runs, docs = [run], [doc]
        if args.compare:
            other_run, other = review.load(args.compare, args.latency_budget)
            runs.append(other_run)
            docs.append(other)
            doc["compare"] = {"other": other, "delta": review.compare(doc, other)}
    except review.ReviewError as exc:
        print(f"hil review: {exc}", file=sys.stderr)
        return exc.status
    replay_ok = True
    if args.replay_delays:
        from hil.offline.replay import ReplayError, replay

        try:
            doc["replay"] = replay(run).as_dict()
        except (ReplayError, ScenarioError, ValueError) as exc:
            print(f"hil review: --replay-delays: {exc}", file=sys.stderr)
            return EXIT_USAGE
        replay_ok = doc["replay"]["agrees"]
    if args.plots:
        from logs.plotting import PlottingUnavailable
        from logs.review_plots import write_plots

        try:
            doc["plots"] = [str(p) for p in write_plots(runs, Path(args.plots))]
        except (PlottingUnavailable, OSError) as exc:
            print(f"hil review: plots: {exc}", file=sys.stderr)
            return EXIT_USAGE
    if args.json:
        print(json.dumps(doc, indent=2, allow_nan=False, default=str))
    else:
        print(review.format_review(doc))
        if args.compare:
            print()
            print(review.format_review(docs[1]))
            print()
            print(review.format_comparison(doc, docs[1], doc["compare"]["delta"]))
        for p in doc.get("plots", []):
            print(f"plot: {p}")
        if "replay" in doc:
            print()
            print(review.format_replay(doc["replay"]))
    status = review.exit_status(docs)
    return status if status or replay_ok else 1


def cmd_faults(args: argparse.Namespace) -> int:
    from hil.progress import ProgressBar
    from hil.robustness.faults import format_campaign, not_clean, run_campaign

    rows = run_campaign(args.quick, args.out, None if args.json else ProgressBar(), signing=not args.no_signing)
    print(json.dumps(rows, indent=2, default=str) if args.json else format_campaign(rows))
    for r in rows:
        if r.get("error"):
            print(f"hil faults: {r['fault']}: not run: {r['error']}", file=sys.stderr)
    bad = not_clean(rows)
    if bad:
        print(f"hil faults: not clean: {', '.join(bad)}", file=sys.stderr)
        return 1
    return 0


def cmd_fuzz(args: argparse.Namespace) -> int:
    from hil.robustness.fuzz import format_fuzz, run_fuzz

    doc = run_fuzz(args.units, args.seed)
    print(json.dumps(doc, indent=2) if args.json else format_fuzz(doc))
    escaped = {name: d["exceptions"] for name, d in doc.items() if d["exceptions"]}
    if escaped:
        print(f"hil fuzz: exceptions escaped the decoders: {escaped}", file=sys.stderr)
        return 1
    return 0


def cmd_record(args: argparse.Namespace) -> int:
    from hil.rig.bus_logger import RecordingFailed, record_bus_until_signalled

    try:
        record_bus_until_signalled(args.can_interface, args.can_channel, args.out, args.duration_s,
                                   args.summary_json)
    except ValueError as exc:
        print(f"hil record: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except RecordingFailed as exc:
        print(f"hil record: recording failed: {exc}", file=sys.stderr)
        return 1
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from hil.studies.reproduce import reproduce, summary_table

    studies, paths = reproduce(Path(args.out))
    print(summary_table(studies))
    for kind, path in paths.items():
        print(f"{kind}: {path}")
    return 0


def cmd_realism(args: argparse.Namespace) -> int:
    from hil.studies.realism import write_study

    paths = write_study(Path(args.out))
    print(Path(paths["markdown"]).read_text(encoding="utf-8"))
    for kind, path in paths.items():
        print(f"{kind}: {path}")
    return 0


def cmd_bench_sim(args: argparse.Namespace) -> int:
    from hil.bench.sim import run_sim_benchmarks

    print(run_sim_benchmarks(args.scenario or ["paper-coupled", "realistic-flight", "flexible-flight"],
                             args.controller, args.sim_seconds,
                             profile=args.profile, compile_times=not args.no_compile_times))
    return 0


def cmd_bench_suite(args: argparse.Namespace) -> int:
    from hil.bench.suite import format_suite, run_suite
    from hil.progress import ProgressBar

    doc = run_suite(args.quick, args.out, None if args.json else ProgressBar())
    if args.json:
        print(json.dumps(doc, indent=2, default=str))
    else:
        print(format_suite(doc))
        print(f"report: {args.out}/report.md, {args.out}/results.json, {len(doc['histograms'])} histograms")
    return 0


def cmd_bench_review(args: argparse.Namespace) -> int:
    from hil.bench.review import run_review_benchmark

    print(run_review_benchmark(args.minutes))
    return 0


def cmd_bench_loop(args: argparse.Namespace) -> int:
    from hil.bench.loop import format_loop_benchmark, run_loop_benchmark

    b = run_loop_benchmark(args.duration_s, args.rate_hz)
    print(json.dumps(b, indent=2, default=str) if args.json else format_loop_benchmark(b))
    return 0


def cmd_bench_campaign(args: argparse.Namespace) -> int:
    from hil.bench.campaign import run_campaign_benchmark

    engines = ("local", "ray") if args.engine == "both" else (args.engine,)
    print(run_campaign_benchmark(args.batch, campaign_runs=args.runs, workers=args.workers, engines=engines))
    return 0


def cmd_bench_placement(args: argparse.Namespace) -> int:
    from hil.bench.placement import run_placement_benchmark

    print(run_placement_benchmark(args.duration_s, args.runs, hog=args.hog))
    return 0


def cmd_bench_profile(args: argparse.Namespace) -> int:
    from hil.bench.profile import format_profile, run_profile

    try:
        p = run_profile(args.sim_seconds, args.rate)
    except RuntimeError as exc:
        print(f"hil bench profile: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(json.dumps(p, indent=2) if args.json else format_profile(p))
    return 0


def cmd_bench_soak(args: argparse.Namespace) -> int:
    from hil.bench.soak import format_soak, run_soak

    s = run_soak(args.minutes, args.sample_s, rt=not args.no_rt, out=args.out, hog=args.hog)
    if args.json:
        print(json.dumps(s, indent=2, default=str))
    else:
        print(format_soak(s))
    return 1 if "error" in s or (s.get("run") or {}).get("exit_status", {}).get("plant") != 0 else 0


def cmd_bench_codecs(args: argparse.Namespace) -> int:
    from hil.bench.codecs import run_codec_benchmark

    print(run_codec_benchmark(args.n))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hil", description="Launch-vehicle autopilot HIL rehearsal rig.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("simulate", help="offline closed loop in one process, no transport")
    p.add_argument("--scenario", default="paper-nominal", help="preset name or TOML path (default paper-nominal)")
    p.add_argument("--controller", choices=[*CONTROLLER_KINDS, "both"], default="both")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.add_argument("--plot", metavar="FILE.png", help="write attitude against command")
    p.add_argument("--config", metavar="FILE", help="the autopilot's TOML ([pd] gains, [fuzzy] layout, [filters])")
    p.add_argument("--out", metavar="FILE.mcap", help="record the run in the rig's format, for hil review "
                   "(with both controllers: FILE-pd.mcap and FILE-fuzzy.mcap)")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("rehearse", help="plant server and autopilot as two processes, metrics from the recording")
    p.add_argument("--scenario", default="paper-nominal")
    p.add_argument("--transport", choices=["mavlink", "can"], default="mavlink")
    p.add_argument("--mode", choices=["realtime", "lockstep"], default="realtime")
    p.add_argument("--controller", choices=CONTROLLER_KINDS, default="pd")
    p.add_argument("--out", metavar="FILE.mcap", help="recording (default out/SCENARIO-CONTROLLER-TRANSPORT-MODE.mcap)")
    p.add_argument("--port", type=port_number, default=14560, help="MAVLink UDP port on 127.0.0.1 (default 14560)")
    p.add_argument("--can-interface", help="python-can interface for both nodes (default socketcan)")
    p.add_argument("--can-channel", help="CAN channel (default vcan0)")
    p.add_argument("--duration-s", type=positive_float)
    p.add_argument("--rate-hz", type=positive_float)
    p.add_argument("--countdown-s", type=nonneg_float,
                   help="the terminal count before T-0, the loop closed on the vehicle held (default: the "
                        "scenario's [run] countdown_s, else 1 s in realtime and none in lockstep)")
    p.add_argument("--config", metavar="FILE",
                   help="the autopilot's TOML ([pd] gains, [fuzzy] layout, [filters]); recorded")
    p.add_argument("--autopilot-command", metavar='"CMD ..."',
                   help="fly another autopilot build instead of the Python one ({url} or {port} in it are "
                        "replaced, else the link's flags appended: '--transport mavlink --mavlink "
                        "udpout:127.0.0.1:PORT', or '--transport can' with the CAN interface and channel; MAVLink "
                        "signed through $HIL_MAVLINK_KEY unless --no-signing)")
    p.add_argument("--latency-budget", type=positive_float, default=DEFAULT_BUDGET, metavar="SHARE",
                   help="flag when the actuation delay's p99 uses more than this share of a channel's delay "
                        "margin (default %(default)g; the exit status is unchanged)")
    p.add_argument("--command-timing", choices=COMMAND_TIMINGS, default="arrival",
                   help="realtime: a command acts at its arrival (default) or over the period after the deadline "
                        "(the old rule, for comparison)")
    p.add_argument("--json", action="store_true", help="print one JSON object (hil simulate --json shape + loop)")
    p.add_argument("--no-signing", action="store_true",
                   help="MAVLink: do not sign the link (default: signed with a fresh key handed to both processes)")
    p.add_argument("--live", metavar="[HOST:]PORT", nargs="?", const="127.0.0.1:8765",
                   help="watch it in Foxglove: Open connection, ws://127.0.0.1:8765 (default port 8765)")
    p.add_argument("--gcs", metavar="URL", help="read-only MAVLink ground-station stream, e.g. udpout:127.0.0.1:14550")
    p.add_argument("--rt", choices=["on", "auto", "off"], nargs="?", const="on", default="off",
                   help="SCHED_FIFO (plant > autopilot > recorder), CPU placement and a frozen GC for every process; "
                   "auto: where permitted (make rehearse)")
    p.add_argument("--fault", action="append", default=[], metavar="DIR:KIND=VALUE",
                   help="a link fault at the plant, repeatable: rx: the command path, tx: the state path "
                        "(e.g. rx:drop=0.05, tx:delay=2ms+-1ms; docs/faults.md)")
    p.add_argument("--autopilot-fault", action="append", default=[], metavar="DIR:KIND=VALUE",
                   help="a link fault at the autopilot, repeatable")
    p.set_defaults(func=cmd_rehearse)

    p = sub.add_parser("two-hosts", help="the rehearsal with plant and autopilot in two network namespaces "
                                         "(root; tools/two-hosts runs it in the VM)")
    p.add_argument("--transport", choices=["mavlink", "can"], default="mavlink")
    p.add_argument("--mode", choices=["lockstep", "realtime"], default="lockstep")
    p.add_argument("--scenario", default="paper-nominal")
    p.add_argument("--controller", choices=["pd", "fuzzy"], default="pd")
    p.add_argument("--duration-s", type=positive_float)
    p.add_argument("--rate-hz", type=positive_float)
    p.add_argument("--netem", metavar="'delay 5ms 1ms loss 2%'",
                   help="tc netem on the autopilot's egress only (one way: its commands to the plant)")
    p.add_argument("--no-rogue", action="store_true", help="no rogue sender in the third namespace")
    p.add_argument("--autopilot-address", metavar="HOST[:PORT]",
                   help="what the plant obeys (default the autopilot's host, 10.77.0.2)")
    p.add_argument("--plant-address", metavar="HOST", help="where the autopilot sends (default the plant's, 10.77.0.1)")
    p.add_argument("--wait-s", type=positive_float, default=30.0,
                   help="the plant waits this long for the autopilot's heartbeat, then exits 3 (default 30)")
    p.add_argument("--out", metavar="FILE.mcap", help="recording (default out/two-hosts-TRANSPORT-MODE.mcap)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_two_hosts)

    p = sub.add_parser("margins", help="gain, phase, delay and disk margins of each channel's loop (frozen time)")
    p.add_argument("--scenario", default="paper-nominal", help="preset name or TOML path")
    p.add_argument("--controller", choices=[*CONTROLLER_KINDS, "both"], default="both")
    p.add_argument("--config", metavar="FILE", help="the autopilot's TOML ([pd] gains, [fuzzy] layout, [filters])")
    p.add_argument("--json", action="store_true")
    p.add_argument("--plots", metavar="DIR", help="Bode plots of every loop with the margins marked")
    p.add_argument("--time-domain", action="store_true",
                   help="also fly the scenario offline with the delay (and the PD's gain) raised until the "
                        "oscillation grows: the nonlinear check")
    p.add_argument("--rig", action="store_true",
                   help="also fly the two-process rig a period and a half either side of the delay margin "
                        "(lockstep with the modelled delay, realtime with a command-path delay fault)")
    p.add_argument("--measure", action="store_true",
                   help="also measure the pitch loop's frequency response in a lockstep rehearsal (a multisine "
                        "injected at the plant's pitch command, estimated from the recording)")
    p.add_argument("--rig-out", metavar="DIR", help="keep the --rig and --measure recordings here")
    p.set_defaults(func=cmd_margins)

    p = sub.add_parser("review", help="metrics, loop figures, events and plots from a recording alone")
    p.add_argument("recording", metavar="RUN.mcap")
    p.add_argument("--json", action="store_true", help="one JSON object: results, loop, events, warnings")
    p.add_argument("--plots", metavar="DIR", help="write PNG figures into DIR")
    p.add_argument("--compare", metavar="OTHER.mcap", help="put another run beside this one, with deltas")
    p.add_argument("--latency-budget", type=positive_float, default=DEFAULT_BUDGET, metavar="SHARE",
                   help="flag when the actuation delay's p99 uses more than this share of a channel's delay "
                        "margin (default %(default)g); printed and in --json, the exit status is unchanged")
    p.add_argument("--replay-delays", action="store_true",
                   help="re-fly the run offline with each command acting at its recorded offset, and compare "
                        "(exit 1 if the recorded trajectory differs from it by more than float32 explains)")
    p.set_defaults(func=cmd_review)

    p = sub.add_parser("replay", help="a recording's states sent to another autopilot build over MAVLink; its "
                                      "answers compared with the recorded commands")
    p.add_argument("recording", metavar="RUN.mcap")
    p.add_argument("--autopilot", required=True, metavar='"CMD ..."',
                   help="the build to run; {url} or {port} in it are replaced, else "
                        "'--transport mavlink --mavlink udpout:127.0.0.1:PORT' is appended; when the recording holds "
                        "parameter changes, '--gcs udpin:127.0.0.1:PORT' is appended too, or put where it says {gcs}")
    p.add_argument("--port", type=port_number, default=14570, help="UDP port on 127.0.0.1 (default 14570)")
    p.add_argument("--tolerance-rad", type=positive_float,
                   help="largest difference allowed per command (default: full scale x 2^-23, two float32 steps "
                        "of the largest control); with --fly, per step metric (default: the wire's, 1e-5 on MAVLink)")
    p.add_argument("--fly", action="store_true",
                   help="closed loop: fly the recorded scenario again in lockstep with the build and put its step "
                        "metrics beside the recorded ones")
    p.add_argument("--out", metavar="FILE.mcap",
                   help="--fly: the new flight's recording (default RUN-flown-again.mcap)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("conformance", help="another autopilot build flown through the wire contract, clause by "
                                           "clause (MAVLink or CAN)")
    p.add_argument("--autopilot", required=True, metavar='"CMD ..."',
                   help="the build to run; {url} or {port} in it are replaced, else "
                        "'--transport mavlink --mavlink udpout:127.0.0.1:PORT' is appended")
    p.add_argument("--transport", choices=["mavlink", "can"], default="mavlink",
                   help="MAVLink on 127.0.0.1 (default), or CAN: eight clauses, without the binding by address "
                        "and signing that CAN does not have")
    p.add_argument("--can-interface", help="CAN: python-can interface (default socketcan)")
    p.add_argument("--can-channel", help="CAN: channel (default vcan0)")
    p.add_argument("--lockstep-states", type=positive_int, default=1000, metavar="N",
                   help="states of the every-state clause (default 1000; fewer on a slow, emulated machine)")
    p.add_argument("--port", type=port_number, default=14580, help="UDP port on 127.0.0.1 (default 14580)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_conformance)

    p = sub.add_parser("faults", help="fault-injection campaign: detection, failsafe, recovery, loss per fault")
    p.add_argument("--quick", action="store_true", help="fewer faults, shorter runs (about a minute)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--out", metavar="DIR", help="keep the recordings here")
    p.add_argument("--no-signing", action="store_true", help="do not sign the MAVLink link (default: signed)")
    p.set_defaults(func=cmd_faults)

    p = sub.add_parser("fuzz", help="every decoder against mutated units: accepted, rejected, escaped exceptions")
    p.add_argument("--units", type=positive_int, default=100_000, help="units per decoder (default 100000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_fuzz)

    p = sub.add_parser("record", help="log every frame on a CAN bus to MCAP (listen only)")
    p.add_argument("--can-interface")
    p.add_argument("--can-channel")
    p.add_argument("--out", required=True, metavar="FILE.mcap")
    p.add_argument("--duration-s", type=positive_float, help="stop after this long (default: until SIGINT/SIGTERM)")
    p.add_argument("--summary-json", metavar="FILE")
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("reproduce", help="paper TABLE II and Fig. 9/10 beside this project's numbers")
    p.add_argument("--out", default="out/reproduce", help="output folder (default out/reproduce)")
    p.set_defaults(func=cmd_reproduce)

    from hil.campaign.cli import add_parser as add_campaign

    add_campaign(sub)

    p = sub.add_parser("realism", help="what each realism effect (servo, sensors, disturbance, schedule) does to "
                       "PD and fuzzy: table, JSON and figure")
    p.add_argument("--out", default="out/realism", help="output folder (default out/realism)")
    p.set_defaults(func=cmd_realism)

    p = sub.add_parser("bench", help="latency/jitter suite (no subcommand) and other benchmarks; figures only")
    p.add_argument("--quick", action="store_true", help="two rates, short runs: under a minute")
    p.add_argument("--json", action="store_true")
    p.add_argument("--out", default="out/bench", help="report, JSON and histograms go here (default out/bench)")
    p.set_defaults(func=cmd_bench_suite)
    bench = p.add_subparsers(dest="bench", required=False)
    b = bench.add_parser("sim", help="simulated seconds per wall second of the offline loop")
    b.add_argument("--scenario", action="append",
                   help="repeatable (default: paper-coupled, realistic-flight and flexible-flight)")
    b.add_argument("--controller", choices=CONTROLLER_KINDS, default="fuzzy")
    b.add_argument("--sim-seconds", type=positive_float, default=10.0)
    b.add_argument("--profile", action="store_true", help="also print where the time goes")
    b.add_argument("--no-compile-times", action="store_true",
                   help="skip measuring the kernels' first-run compile and cached start-up (about 30 s)")
    b.set_defaults(func=cmd_bench_sim)
    b = bench.add_parser("loop", help="two-process loop latency, jitter and speed against a raw UDP floor")
    b.add_argument("--duration-s", type=positive_float, default=5.0)
    b.add_argument("--rate-hz", type=positive_float, default=1000.0)
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=cmd_bench_loop)
    b = bench.add_parser("review", help="hil review on a long recording against the mcap library's iteration")
    b.add_argument("--minutes", type=positive_float, default=60.0, help="length of the generated 1 kHz recording")
    b.set_defaults(func=cmd_bench_review)
    b = bench.add_parser("campaign", help="cases per second, scalar loop against the batch engine; a 10,000-case "
                         "campaign's wall time")
    b.add_argument("--batch", type=positive_int, default=2048, help="lanes per batch (default 2048)")
    b.add_argument("--runs", type=int, default=10_000, help="cases of the campaign run (0: skip it)")
    b.add_argument("--workers", type=positive_int, help="processes (default and at most: the cores)")
    b.add_argument("--engine", choices=("local", "ray", "both"), default="local",
                   help="the campaign's engine; both: local, then Ray beside it (needs the cluster extra)")
    b.set_defaults(func=cmd_bench_campaign)
    b = bench.add_parser("placement", help="CPU placements of the processes under SCHED_FIFO, against each other")
    b.add_argument("--duration-s", type=positive_float, default=3.0)
    b.add_argument("--runs", type=positive_int, default=3)
    b.add_argument("--hog", type=nonneg_int, default=0, metavar="N",
                   help="N busy processes beside every run (a loaded machine; $(nproc): one per core)")
    b.set_defaults(func=cmd_bench_placement)
    b = bench.add_parser("profile", help="where one lockstep period goes in both processes, sampled by py-spy")
    b.add_argument("--sim-seconds", type=positive_float, default=30.0, help="simulated seconds at 1 kHz (default 30)")
    b.add_argument("--rate", type=positive_int, default=1000, help="py-spy samples per second (default 1000)")
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=cmd_bench_profile)
    b = bench.add_parser("soak", help="a long realtime rehearsal: each process's memory slope, misses and "
                                      "failsafe time per hour")
    b.add_argument("--minutes", type=positive_float, default=20.0, help="length of the run (default 20)")
    b.add_argument("--sample-s", type=positive_float, default=10.0, help="memory sampling period (default 10 s)")
    b.add_argument("--no-rt", action="store_true", help="default scheduling instead of --rt auto")
    b.add_argument("--hog", type=nonneg_int, default=0, metavar="N",
                   help="N busy processes beside the run (a loaded machine; $(nproc): one per core)")
    b.add_argument("--out", default="out/bench/soak.mcap", help="the run's recording")
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=cmd_bench_soak)
    b = bench.add_parser("codecs", help="encode + decode microseconds per message of each wire mapping")
    b.add_argument("--n", type=positive_int, default=2000, help="messages per timing run")
    b.set_defaults(func=cmd_bench_codecs)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from plant_server.vehicle import ModelDomainError

    try:
        return args.func(args)
    except ScenarioError as exc:
        print(f"hil: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ModelDomainError as exc:
        print(f"hil {args.command}: the model diverged: {exc}", file=sys.stderr)
        return 1
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
