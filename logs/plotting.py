"""matplotlib, imported lazily: an optional extra (`pip install .[plots]`) that the plant
server and the autopilot never need."""

from __future__ import annotations

from pathlib import Path
from typing import Any


class PlottingUnavailable(RuntimeError):
    pass


def pyplot() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise PlottingUnavailable("plots need matplotlib: pip install 'launch-hil[plots]'") from None
    return plt


def save_figure(fig: Any, path: Path, dpi: int = 110) -> Path:
    """Lay out, write and close a figure (closed, so a long study does not hold every one)."""
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)
    return path
