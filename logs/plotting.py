"""matplotlib, imported lazily: an optional extra (`pip install .[plots]`) that the plant
server and the autopilot never need."""

from __future__ import annotations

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
