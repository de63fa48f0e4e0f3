"""argparse types for the numbers every command line of the rig takes.

A CLI number is checked like a scenario key: finite, in its range, or a usage error
naming the flag (argparse prints it and exits 2). `--rate-hz 0` or `inf` never reaches
the loop.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def _number(text: str, kind: type) -> float | int:
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, got {text!r}") \
            from None
    if kind is float and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return value


def _ranged(kind: type, low: float, inclusive: bool, what: str) -> Callable[[str], float | int]:
    def parse(text: str) -> float | int:
        value = _number(text, kind)
        if value < low or (value == low and not inclusive):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        return value

    parse.__name__ = f"{what.replace(' ', '_')}_{kind.__name__}"  # argparse names the type in errors
    return parse


positive_float = _ranged(float, 0.0, False, "positive")
nonneg_float = _ranged(float, 0.0, True, "zero or more")
positive_int = _ranged(int, 1, True, "at least 1")
nonneg_int = _ranged(int, 0, True, "zero or more")


def port_number(text: str) -> int:
    value = _number(text, int)
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"must be a port within 1..65535, got {text!r}")
    return int(value)


def rt_priority(text: str) -> int:
    value = _number(text, int)
    if not 1 <= value <= 99:
        raise argparse.ArgumentTypeError(f"must be a SCHED_FIFO priority within 1..99, got {text!r}")
    return int(value)
