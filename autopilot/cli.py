"""`autopilot`: the autopilot's command line (`autopilot surface ...` inspects the fuzzy table)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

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
        if args.csv:
            write_csv(layout, Path(args.csv))
        if args.png:
            write_png(layout, Path(args.png))
    except (OSError, RuntimeError) as exc:
        print(f"autopilot surface: {exc}", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["surface"]:
        return surface_main(argv[1:])
    print("autopilot: the autopilot node is not implemented yet; try `autopilot surface --help`",
          file=sys.stderr)
    return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
