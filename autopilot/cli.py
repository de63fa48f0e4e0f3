"""`autopilot`: the autopilot's command line (`autopilot surface ...` inspects the fuzzy table)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from autopilot.attitude import CONTROLLER_KINDS
from autopilot.fuzzy import MembershipLayout
from autopilot.surface import surface_points, write_csv, write_png

EXIT_USAGE = 2


def _point(text: str) -> tuple[float, float]:
    try:
        e_text, de_text = text.split(",")
        e, de = float(e_text), float(de_text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected E,DE (two numbers), got {text!r}") from None
    if not (math.isfinite(e) and math.isfinite(de)):
        raise argparse.ArgumentTypeError(f"E and DE must be finite, got {text!r}")
    return e, de


def surface_main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(
        prog="autopilot surface",
        description="Evaluate TABLE I's fuzzy function F(e, de) as printed (rows = e, columns = de).")
    p.add_argument("--at", action="append", type=_point, default=[], metavar="E,DE",
                   help="a point: error [rad], error rate [rad/s]; repeatable")
    p.add_argument("--json", action="store_true", help="print the --at points as a JSON list")
    p.add_argument("--csv", metavar="FILE", help="write the whole surface on a grid")
    p.add_argument("--png", metavar="FILE", help="draw the surface")
    # "--at -0.1,5" would read as an option; glue each value to its flag first.
    glued: list[str] = []
    for arg in argv:
        if glued and glued[-1] == "--at":
            glued[-1] = f"--at={arg}"
        else:
            glued.append(arg)
    args = p.parse_args(glued)
    if not (args.at or args.csv or args.png):
        p.error("nothing to do: give --at E,DE, --csv FILE or --png FILE")
    layout = MembershipLayout()
    if args.at:
        points = surface_points(layout, args.at)
        if args.json:
            print(json.dumps(points))
        else:
            for pt in points:
                print(f"F({pt['e']:g}, {pt['de']:g}) = {pt['u']:.6g}")
    try:
        for target in (args.csv, args.png):
            if target:
                Path(target).parent.mkdir(parents=True, exist_ok=True)
        if args.csv:
            write_csv(layout, Path(args.csv))
        if args.png:
            write_png(layout, Path(args.png))
    except (OSError, RuntimeError) as exc:
        print(f"autopilot surface: {exc}", file=sys.stderr)
        return 1
    return 0


def params_main(argv: list[str]) -> int:
    from autopilot.config import ConfigError, load_autopilot_config
    from autopilot.parameters import ParameterError, params_text

    p = argparse.ArgumentParser(
        prog="autopilot params",
        description="The autopilot's parameters as NAME VALUE lines: what a ground station sees (--gcs) and the C "
                    "build's --params file (examples/c-autopilot).")
    p.add_argument("--config", metavar="FILE", help="TOML with [pd], [fuzzy] and [filters] (default: the paper's)")
    p.add_argument("--out", metavar="FILE", help="write here instead of printing")
    args = p.parse_args(argv)
    try:
        text = params_text(load_autopilot_config(args.config, "pd"))
    except (ConfigError, ParameterError) as exc:
        print(f"autopilot params: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.out:
        Path(args.out).write_text(text, encoding="utf-8")
    else:
        sys.stdout.write(text)
    return 0


def node_parser() -> argparse.ArgumentParser:
    from protocols.config import add_link_arguments
    from protocols.link import LOCKSTEP_SPIN_S
    from rig_support.cli_types import nonneg_int, positive_float, rt_priority

    p = argparse.ArgumentParser(
        prog="autopilot", description="Attitude autopilot node: answers each plant state with swing commands. "
        "`autopilot surface --help` inspects the fuzzy rule surface; `autopilot params --help` lists the parameters.")
    add_link_arguments(p, "udpout:127.0.0.1:14560")
    p.add_argument("--controller", choices=CONTROLLER_KINDS, default="pd")
    p.add_argument("--config", metavar="FILE",
                   help="TOML with [pd], [fuzzy] and [filters] sections (gains, layout, structural filters)")
    p.add_argument("--gcs", metavar="URL",
                   help="answer the MAVLink parameter protocol on this link of its own, e.g. udpin:127.0.0.1:14590 "
                        "(gains, fuzzy layout and filters as parameters; `autopilot params` lists them)")
    p.add_argument("--stale-after-s", type=positive_float, default=0.5, help="no state for this long: FAILSAFE")
    p.add_argument("--max-runtime-s", type=positive_float, help="exit after this long in any case")
    p.add_argument("--keep-running", action="store_true", help="do not exit when the plant reports STOPPED")
    p.add_argument("--spin-us", type=nonneg_int, metavar="US",
                   help="while states come faster than twice real time (a lockstep plant): poll this long for "
                        f"the next before blocking (default {round(LOCKSTEP_SPIN_S * 1e6)}, or 0 with --sched-fifo; "
                        "0: block at once)")
    p.add_argument("--summary-json", metavar="FILE", help="write the run summary as JSON")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--sched-fifo", type=rt_priority, metavar="PRIO", help="SCHED_FIFO at this priority if permitted")
    p.add_argument("--cpu", type=nonneg_int, help="pin to this CPU")
    p.add_argument("--freeze-gc", action="store_true", help="freeze and disable the garbage collector for the run")
    return p


def node_main(argv: list[str]) -> int:
    import signal

    from autopilot.config import ConfigError, load_autopilot_config
    from autopilot.gcs import ParameterServer
    from autopilot.node import AutopilotNode, NodeConfig
    from autopilot.parameters import ParameterError, ParameterSet
    from protocols.config import link_config, open_link
    from protocols.link import LOCKSTEP_SPIN_S
    from protocols.mavlink_signing import SigningKeyError
    from protocols.messages import Node

    args = node_parser().parse_args(argv)
    gcs = None
    try:
        controller = load_autopilot_config(args.config, args.controller)
        if args.gcs:
            gcs = ParameterServer(args.gcs, ParameterSet(controller), None if args.quiet else sys.stderr)
        link = open_link(Node.AUTOPILOT, link_config(args))
        if args.fault:
            link.inject_faults(args.fault, args.fault_seed or 0)
    except (ConfigError, SigningKeyError, ParameterError, ValueError) as exc:
        if gcs is not None:
            gcs.close()
        print(f"autopilot: {exc}", file=sys.stderr)
        return EXIT_USAGE
    from rig_support.process_tuning import polling_note, running_realtime, spin_s, tune_process

    for note in tune_process(args.sched_fifo, args.cpu, args.freeze_gc):
        if not args.quiet:
            print(f"autopilot: {note}", file=sys.stderr)
    lockstep_spin_s = spin_s(args.spin_us, running_realtime(), LOCKSTEP_SPIN_S)
    if not args.quiet:
        waiting_for = "the next state (while states come faster than twice real time)"
        print(f"autopilot: {polling_note(lockstep_spin_s, waiting_for)}", file=sys.stderr)
    node = AutopilotNode(link, controller, NodeConfig(stale_after_s=args.stale_after_s,
                                                      exit_on_plant_stop=not args.keep_running,
                                                      max_runtime_s=args.max_runtime_s,
                                                      lockstep_spin_s=lockstep_spin_s),
                         None if args.quiet else sys.stderr, gcs)

    def on_signal(signum: int, _frame: object) -> None:
        node.request_stop(signal.Signals(signum).name)

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        summary = node.run()
    finally:
        link.close()
        if gcs is not None:
            gcs.close()
    if args.summary_json:
        Path(args.summary_json).write_text(json.dumps(summary, indent=2), encoding="utf-8")
    if not args.quiet:
        c = summary["compute_p50_us"]
        print(f"autopilot: {summary['outcome']}: answered {summary['answered']} states, "
              f"compute p50 {'-' if c is None else f'{c:.1f} us'}, clipped {summary['clipped']}, "
              f"failsafe {summary['failsafe_engaged']}x, rejected {summary['link']['rejected'] or 0}", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["surface"]:
        return surface_main(argv[1:])
    if argv[:1] == ["params"]:
        return params_main(argv[1:])
    return node_main(argv)


if __name__ == "__main__":
    sys.exit(main())
