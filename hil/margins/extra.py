"""The margins' one error, and the [analysis] extra (python-control, scipy) loaded where it is used,
so that the rest of the rig imports hil.margins without it and a missing extra is said in one line."""

from __future__ import annotations

import importlib
from types import ModuleType

EXTRA_HINT = "pip install -e '.[analysis]'"


class MarginsError(ValueError):
    """The loop cannot be analysed as asked (one line)."""


def python_control() -> ModuleType:
    try:
        return importlib.import_module("control")
    except ImportError:
        raise MarginsError(f"hil margins needs python-control: {EXTRA_HINT}") from None


def scipy_module(name: str) -> ModuleType:
    """scipy.<name> (linalg, signal)."""
    try:
        return importlib.import_module(f"scipy.{name}")
    except ImportError:
        raise MarginsError(f"hil margins needs scipy: {EXTRA_HINT}") from None
