"""`hil`: the rig operator's command line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from autopilot.attitude import CONTROLLER_KINDS, AutopilotConfig
from logs.tables import format_metrics
from plant_server.scenario import ScenarioError, load_scenario

EXIT_USAGE = 2


def _controllers(choice: str) -> list[str]:
    return list(CONTROLLER_KINDS) if choice == "both" else [choice]


def cmd_simulate(args: argparse.Namespace) -> int:
    from hil.simulate import simulate

    scenario = load_scenario(args.scenario)
    runs = {c: simulate(scenario, AutopilotConfig(c)) for c in _controllers(args.controller)}
    results = {c: tr.metrics() for c, tr in runs.items()}
    if args.plot:
        from hil.plots import plot_attitude

        plot_attitude(runs, Path(args.plot), f"hil simulate: {scenario.name}")
    if args.json:
        doc = {"scenario": scenario.name, "results": results,
               "saturation_counts": {c: tr.saturation_counts for c, tr in runs.items()}}
        print(json.dumps(doc, indent=2, allow_nan=False))
    else:
        print(f"scenario {scenario.name}: {scenario.rate_hz:g} Hz, {scenario.duration_s:g} s, "
              f"command pitch/yaw/roll = {scenario.command.pitch_rad:g}/{scenario.command.yaw_rad:g}/"
              f"{scenario.command.roll_rad:g} rad")
        print(format_metrics(results))
        for c, tr in runs.items():
            if any(tr.saturation_counts.values()):
                print(f"{c}: actuator saturated (periods per channel): {tr.saturation_counts}")
        if args.plot:
            print(f"plot written to {args.plot}")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from hil.reproduce import reproduce, summary_table

    studies, paths = reproduce(Path(args.out))
    print(summary_table(studies))
    for kind, path in paths.items():
        print(f"{kind}: {path}")
    return 0


def cmd_bench_sim(args: argparse.Namespace) -> int:
    from hil.bench_sim import run_sim_benchmark

    print(run_sim_benchmark(args.scenario, args.controller, args.sim_seconds, profile=args.profile))
    return 0


def cmd_bench_codecs(args: argparse.Namespace) -> int:
    from hil.bench_codecs import run_codec_benchmark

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
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("reproduce", help="paper TABLE II and Fig. 9/10 beside this project's numbers")
    p.add_argument("--out", default="out/reproduce", help="output folder (default out/reproduce)")
    p.set_defaults(func=cmd_reproduce)

    p = sub.add_parser("bench", help="benchmarks that print figures")
    bench = p.add_subparsers(dest="bench", required=True)
    b = bench.add_parser("sim", help="simulated seconds per wall second of the offline loop")
    b.add_argument("--scenario", default="paper-coupled")
    b.add_argument("--controller", choices=CONTROLLER_KINDS, default="fuzzy")
    b.add_argument("--sim-seconds", type=float, default=10.0)
    b.add_argument("--profile", action="store_true", help="also print where the time goes")
    b.set_defaults(func=cmd_bench_sim)
    b = bench.add_parser("codecs", help="encode + decode microseconds per message of each wire mapping")
    b.add_argument("--n", type=int, default=2000, help="messages per timing run")
    b.set_defaults(func=cmd_bench_codecs)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ScenarioError as exc:
        print(f"hil: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
