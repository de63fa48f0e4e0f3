"""The metadata records every recording starts with, built in one place for every writer
(the plant server, the offline simulator, the bus logger, generated benchmark recordings)."""

from __future__ import annotations

import json
import platform
import sys
from importlib import metadata
from typing import Any


def versions() -> dict[str, str]:
    """Versions of everything a recording depends on."""
    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for dist in ("launch-hil", "numpy", "pymavlink", "python-can", "mcap", "cantools", "numba"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "not installed"
    from rig_support.jit import jit_enabled

    # The same numbers either way (docs/kernels.md), but a reader should know which ran.
    out["model_kernels"] = "compiled (numba)" if jit_enabled() else "interpreted"
    return out


def run_metadata(role: str, *, scenario: Any = None, mode: str | None = None, transport: str | None = None,
                 run: dict[str, Any] | None = None, clock: dict[str, str] | None = None,
                 with_versions: bool = True) -> dict[str, dict[str, str]]:
    """MCAP metadata records by name: "scenario" (a Scenario, or a plain dict for a generated
    recording), "run" (role, mode, transport, the scenario's rate and duration, then `run`),
    "versions", and "clock" when given (else the recorder adds the host's)."""
    out: dict[str, dict[str, str]] = {}
    if clock is not None:
        out["clock"] = dict(clock)
    fields: dict[str, Any] = {"role": role}
    if mode is not None:
        fields["mode"] = mode
    if transport is not None:
        fields["transport"] = transport
    if scenario is not None:
        if isinstance(scenario, dict):
            out["scenario"] = {"json": json.dumps(scenario), "name": str(scenario.get("name", ""))}
            rate, duration = scenario.get("run", {}).get("rate_hz"), scenario.get("run", {}).get("duration_s")
        else:
            out["scenario"] = {"json": json.dumps(scenario.to_dict()), "name": scenario.name,
                               "source": scenario.source}
            rate, duration = scenario.rate_hz, scenario.duration_s
        fields |= {k: v for k, v in (("rate_hz", rate), ("duration_s", duration)) if v is not None}
    fields |= run or {}
    out["run"] = {k: v if isinstance(v, str) else json.dumps(v) if isinstance(v, (list, dict)) else str(v)
                  for k, v in fields.items()}
    if with_versions:
        out["versions"] = versions()
    return out
