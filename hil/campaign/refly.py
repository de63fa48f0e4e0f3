"""`hil campaign run ... --hil-worst K`: re-fly the worst cases through the real two-process
rig in lockstep and put the metrics over the wire beside the offline ones."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from hil.campaign.cases import autopilot_file, cleanup, scenario_file
from hil.campaign.spec import CampaignSpec

# Agreement expected between offline and over the wire (fractions of the command):
# MAVLink carries float32, the CAN DBC quantises angles to 2^-17 rad and deflections to 2^-10.
TOLERANCE = {"mavlink": 2e-3, "can": 1e-2}


def refly_worst(out: Path, spec: CampaignSpec, k: int, transport: str = "mavlink") -> int:
    from hil.rig.processes import free_udp_port
    from hil.rig.rehearse import Rehearsal, run_rehearsal

    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    todo: dict[tuple[int, str], set[str]] = {}
    for metric, by_c in summary["worst"].items():
        for controller, cases in by_c.items():
            for w in cases[:k]:
                todo.setdefault((w["case"], controller), set()).add(metric)
    offline = {(r["case"], r["controller"]): r for r in _rows(out)}
    rows: list[dict[str, Any]] = []
    tol = TOLERANCE[transport]
    for (case, controller), metrics in sorted(todo.items()):
        path = scenario_file(out, case)
        try:
            rec = out / "hil" / f"case-{case}-{controller}-{transport}.mcap"
            rec.parent.mkdir(parents=True, exist_ok=True)
            autopilot = autopilot_file(out, case, controller, path)
            res = run_rehearsal(Rehearsal(str(path), transport, "lockstep", controller, str(rec), free_udp_port(),
                                          quiet=True, autopilot_config=str(autopilot)))
        finally:
            cleanup(path)
        wire = res["results"].get(controller, {})
        growth = res.get("bending_growth_per_s", {})
        for metric in sorted(metrics | {"pitch.sse", "pitch.overshoot"}):
            ch, name = metric.split(".", 1)
            a = offline[(case, controller)].get(metric)
            b = growth.get(ch) if name == "bending_growth_per_s" else (wire.get(ch, {}).get(name) if ch != "swing"
                                                                        else None)
            agree = None if a is None or b is None else abs(a - b) <= tol
            rows.append({"case": case, "controller": controller, "metric": metric, "offline": a, "wire": b,
                         "agree": agree, "exit_status": res["exit_status"], "recording": str(rec)})
    (out / "hil-worst.json").write_text(json.dumps(rows, indent=2), encoding="utf-8")
    print(f"\nre-flown through the rig ({transport}, lockstep), offline against over the wire "
          f"(tolerance {tol:g}):")
    for r in rows:
        a, b = r["offline"], r["wire"]
        print(f"  case {r['case']:5d} {r['controller']:6s} {r['metric']:24s} "
              f"{'-' if a is None else f'{a:.5f}'}  {'-' if b is None else f'{b:.5f}'}  "
              f"{'ok' if r['agree'] else ('-' if r['agree'] is None else 'DIFFERS')}")
    bad = [r for r in rows if r["agree"] is False or r["exit_status"]["plant"] != 0]
    if bad:
        print(f"hil campaign: {len(bad)} re-flown metrics differ beyond the wire's quantisation", file=sys.stderr)
        return 1
    return 0


def _rows(out: Path) -> list[dict[str, Any]]:
    import pyarrow.parquet as pq

    return pq.read_table(out / "cases.parquet").to_pylist()
