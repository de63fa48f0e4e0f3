"""A campaign's cases by number: drawn values, scenario and controller config, as a scenario
file's text, and as a temporary file for a two-process re-flight."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import Any

from hil.campaign.engine import load_manifest
from hil.campaign.spec import SpecError


def case_of(out: Path, case: int, controller: str | None) -> tuple[Any, Any, Any, dict[str, Any]]:
    spec, _, _ = load_manifest(out)
    if case >= spec.runs:
        raise SpecError(f"{out}: case {case} is not in this campaign (0..{spec.runs - 1})")
    values = spec.draws(case)
    scenario, config = spec.case(values, controller or spec.controllers[0])
    return spec, scenario, config, values


def case_toml(out: Path, case: int) -> str:
    """Case `case` of the campaign in `out` as a scenario file's text."""
    from plant_server.scenario import to_toml

    spec, scenario, _, values = case_of(out, case, None)
    data = scenario.to_dict()
    data["name"] = f"{spec.name}-case-{case}"
    data["description"] = f"Case {case} of campaign {spec.name} (seed {spec.seed}): {values}"
    return to_toml(data)


def scenario_file(out: Path, case: int) -> Path:
    """Case `case` as a TOML file in a fresh temporary folder (for a two-process re-flight)."""
    path = Path(tempfile.mkdtemp(prefix="hil-case-")) / f"case-{case}.toml"
    path.write_text(case_toml(out, case), encoding="utf-8")
    return path


def autopilot_file(out: Path, case: int, controller: str, beside: Path) -> Path:
    """Case `case`'s autopilot (gains, layout, structural filters, its dispersions drawn) as the
    autopilot's own TOML, written beside the case's scenario file."""
    from autopilot.config import autopilot_config_toml

    _, _, config, _ = case_of(out, case, controller)
    path = beside.parent / f"case-{case}-{controller}-autopilot.toml"
    path.write_text(autopilot_config_toml(config), encoding="utf-8")
    return path


def cleanup(path: Path) -> None:
    shutil.rmtree(path.parent, ignore_errors=True)
