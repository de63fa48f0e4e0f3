"""The `hil campaign ...` subcommands (see hil/campaign/engine.py)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from hil.campaign.cases import case_of, case_toml
from hil.campaign.engine import Interrupted, collect, execute, load_manifest, missing_batches, plan, write_manifest
from hil.campaign.report import compare, format_tables, summarise, write_report, write_summary
from hil.campaign.spec import SpecError, load_spec
from rig_support.cli_types import nonneg_int, positive_int

EXIT_USAGE, EXIT_INTERRUPTED = 2, 130


def add_parser(sub: Any) -> None:
    p = sub.add_parser("campaign", help="dispersion campaigns: thousands of seeded cases, report, exact reruns")
    c = p.add_subparsers(dest="campaign", required=True)
    r = c.add_parser("run", help="run a campaign file")
    r.add_argument("spec", metavar="SPEC.toml")
    r.add_argument("--runs", type=positive_int, help="override the file's runs")
    r.add_argument("--margins", action="store_true",
                   help="also compute each case's stability margins (pitch.gm_db, pitch.pm_deg, pitch.dm_ms, ...)")
    _engine_args(r)
    r.add_argument("--out", metavar="DIR", help="results folder (default out/campaigns/NAME)")
    r.add_argument("--json", action="store_true", help="print summary.json's content")
    r.add_argument("--hil-worst", type=nonneg_int, default=0, metavar="K",
                   help="re-fly the K worst cases of each requirement through the two-process rig (lockstep)")
    r.add_argument("--transport", choices=["mavlink", "can"], default="mavlink", help="for --hil-worst")
    r.set_defaults(func=cmd_run)
    r = c.add_parser("resume", help="run what an interrupted campaign left undone")
    r.add_argument("dir", metavar="DIR")
    _engine_args(r)
    r.add_argument("--json", action="store_true")
    r.set_defaults(func=cmd_resume)
    r = c.add_parser("show", help="print a campaign's tables")
    r.add_argument("dir", metavar="DIR")
    r.set_defaults(func=cmd_show)
    r = c.add_parser("compare", help="pass rates and percentiles of two campaigns side by side")
    r.add_argument("a", metavar="DIR_A")
    r.add_argument("b", metavar="DIR_B")
    r.set_defaults(func=cmd_compare)
    r = c.add_parser("rerun", help="one case, exactly, in the scalar simulator (and recorded for hil review)")
    r.add_argument("dir", metavar="DIR")
    r.add_argument("case", type=nonneg_int)
    r.add_argument("--controller", choices=["pd", "fuzzy"])
    r.add_argument("--out", metavar="FILE.mcap")
    r.add_argument("--json", action="store_true", help="print hil simulate --json's shape")
    r.set_defaults(func=cmd_rerun)
    r = c.add_parser("scenario", help="print one case as a scenario TOML file")
    r.add_argument("dir", metavar="DIR")
    r.add_argument("case", type=nonneg_int)
    r.set_defaults(func=cmd_scenario)


def _engine_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--engine", choices=["local", "ray"], default="local")
    p.add_argument("--address", help="Ray cluster address (default $RAY_ADDRESS, else a local Ray)")
    p.add_argument("--workers", type=positive_int, help="processes (local) or CPUs of a local Ray (default: all)")


def _finish(out: Path, spec: Any, batches: list, report: dict[str, Any], engine: str, as_json: bool) -> int:
    table = collect(out, spec, batches)
    from logs.run_metadata import versions

    info = {"engine": engine, "versions": versions(), "wall_s": report.get("wall_s"), "cases_per_s":
            (report["cases"] / report["wall_s"]) if report.get("wall_s") else None,
            "failed_batches": report["failed"], "retried_batches": report["retried"],
            **({"ray_nodes": report["ray_nodes"]} if "ray_nodes" in report else {})}
    summary = summarise(table, spec, info)
    write_summary(out, summary)
    write_report(out, table, spec, summary)
    print(json.dumps(summary, indent=2, default=str) if as_json else format_tables(summary))
    if not as_json:
        print(f"\nresults: {out}/cases.parquet, {out}/summary.json, {out}/report.md")
    if report["failed"]:
        print(f"hil campaign: {len(report['failed'])} batches failed after retries: {report['failed']}; "
              f"hil campaign resume {out} runs them again", file=sys.stderr)
        return 1
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    try:
        spec = load_spec(args.spec, args.runs)
        if args.margins:
            spec = spec.with_margins()
    except SpecError as exc:
        print(f"hil campaign: {exc}", file=sys.stderr)
        return EXIT_USAGE
    out = Path(args.out or f"out/campaigns/{spec.name}")
    if (out / "campaign.json").exists():
        print(f"hil campaign: {out} already holds a campaign: hil campaign resume {out}, or give another --out",
              file=sys.stderr)
        return EXIT_USAGE
    out.mkdir(parents=True, exist_ok=True)
    batches = plan(spec)
    write_manifest(out, spec, batches, args.engine)
    try:
        report = execute(spec, batches, out, args.engine, args.workers, args.address, progress=not args.json)
    except Interrupted as exc:
        print(f"hil campaign: {exc}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except SpecError as exc:
        print(f"hil campaign: {exc}", file=sys.stderr)
        return EXIT_USAGE
    status = _finish(out, spec, batches, report, args.engine, args.json)
    if args.hil_worst:
        from hil.campaign.refly import refly_worst

        status = max(status, refly_worst(out, spec, args.hil_worst, args.transport))
    return status


def cmd_resume(args: argparse.Namespace) -> int:
    out = Path(args.dir)
    try:
        spec, batches, _ = load_manifest(out)
    except SpecError as exc:
        print(f"hil campaign: {exc}", file=sys.stderr)
        return EXIT_USAGE
    todo = missing_batches(out, batches)
    print(f"hil campaign: {len(todo)} of {len(batches)} batches to run", file=sys.stderr)
    try:
        report = execute(spec, batches, out, args.engine, args.workers, args.address, progress=not args.json)
    except Interrupted as exc:
        print(f"hil campaign: {exc}", file=sys.stderr)
        return EXIT_INTERRUPTED
    return _finish(out, spec, batches, report, args.engine, args.json)


def cmd_show(args: argparse.Namespace) -> int:
    path = Path(args.dir) / "summary.json"
    try:
        print(format_tables(json.loads(path.read_text(encoding="utf-8"))))
    except (OSError, ValueError) as exc:
        print(f"hil campaign: {path}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    try:
        a, b = (json.loads((Path(d) / "summary.json").read_text(encoding="utf-8")) for d in (args.a, args.b))
    except (OSError, ValueError) as exc:
        print(f"hil campaign: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(compare(a, b))
    return 0


def cmd_rerun(args: argparse.Namespace) -> int:
    from hil.offline.simulate import record_offline, simulate

    try:
        spec, scenario, config, values = case_of(Path(args.dir), args.case, args.controller)
    except SpecError as exc:
        print(f"hil campaign: {exc}", file=sys.stderr)
        return EXIT_USAGE
    tr = simulate(scenario, config)
    doc = {"scenario": scenario.name, "case": args.case, "controller": config.controller, "drawn": values,
           "results": {config.controller: tr.metrics()},
           "saturation_counts": {config.controller: tr.saturation_counts},
           "time_in_limits_s": {config.controller: tr.limit_time_s()}}
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        record_offline(tr, scenario, config.controller, Path(args.out))
    if args.json:
        print(json.dumps(doc, indent=2, allow_nan=False))
    else:
        from logs.tables import format_metrics

        print(f"campaign {spec.name} case {args.case} ({config.controller}): {values}")
        print(format_metrics(doc["results"]))
        if args.out:
            print(f"recording written to {args.out}")
    return 0


def cmd_scenario(args: argparse.Namespace) -> int:
    try:
        print(case_toml(Path(args.dir), args.case), end="")
    except SpecError as exc:
        print(f"hil campaign: {exc}", file=sys.stderr)
        return EXIT_USAGE
    return 0
