"""`hil review RUN.mcap [--json] [--plots DIR] [--compare OTHER.mcap]`: everything from the MCAP alone."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hil.margins.budget import budget_for_run, format_budget
from hil.rig.explain import explain, format_explanation
from logs.loop_metrics import run_results
from logs.recording import NotARecording, RunData, read_recording
from logs.tables import format_metrics, format_table

EXIT_OK, EXIT_PARTIAL, EXIT_UNREADABLE, EXIT_FOREIGN = 0, 3, 4, 5


class ReviewError(Exception):
    def __init__(self, message: str, status: int) -> None:
        super().__init__(message)
        self.status = status


def load(path: str | Path, latency_budget: float | None = None) -> tuple[RunData, dict[str, Any]]:
    """The review document; with `latency_budget`, also the timing budget (hil margins)."""
    try:
        run = read_recording(path)
    except NotARecording as exc:
        raise ReviewError(str(exc), EXIT_UNREADABLE) from None
    if not run.is_rig_recording:
        raise ReviewError(f"{path}: {run.warnings[-1] if run.warnings else 'no launch-hil data'}", EXIT_FOREIGN)
    doc = run_results(run)
    doc["recording"] = {"path": str(path), "complete": run.complete, "run": run.run,
                        "messages": sum(run.topics.values())}
    explanation = explain(run)
    if explanation is not None:
        doc["explanation"] = explanation
        doc["flags"] += explanation["flags"]
    if latency_budget is not None:
        budget = budget_for_run(run, doc["loop"], latency_budget)
        if budget is not None:
            doc["timing_budget"] = budget
    return run, doc


def _numeric_delta(a: Any, b: Any) -> Any:
    """b - a over matching numeric leaves; None where either side has none."""
    if isinstance(a, dict) and isinstance(b, dict):
        return {k: _numeric_delta(a[k], b[k]) for k in a if k in b}
    if isinstance(a, bool) or isinstance(b, bool):
        return None
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return b - a
    return None


def compare(doc_a: dict[str, Any], doc_b: dict[str, Any]) -> dict[str, Any]:
    """Deltas (other - this) of the results, matched by channel when the controllers differ."""
    ra, rb = doc_a["results"], doc_b["results"]
    ca, cb = next(iter(ra), None), next(iter(rb), None)
    results = _numeric_delta(ra[ca], rb[cb]) if ca and cb else {}
    return {"results": results, "loop": _numeric_delta(doc_a["loop"], doc_b["loop"])}


def exit_status(docs: list[dict[str, Any]]) -> int:
    return EXIT_PARTIAL if any(d["warnings"] for d in docs) else EXIT_OK


def _us(v: float | None) -> str:
    return "-" if v is None else f"{v:.0f}"


def format_loop(loop: dict[str, Any]) -> str:
    lat = loop.get("latency", {})
    rows = [["loop latency [us]", f"p50 {_us(lat.get('p50_us'))}  p95 {_us(lat.get('p95_us'))}  "
             f"p99 {_us(lat.get('p99_us'))}  max {_us(lat.get('max_us'))}  ({lat.get('samples', 0)} samples)"]]
    if "actuation_delay" in loop:
        ad = loop["actuation_delay"]
        rows.append(["actuation delay [us]", f"p50 {_us(ad['p50_us'])}  p95 {_us(ad['p95_us'])}  "
                     f"p99 {_us(ad['p99_us'])}  max {_us(ad['max_us'])}  (state sampled to command acting; "
                     f"{loop.get('command_timing') or '-'})"])
    for stream, sp in loop.get("stream_periods", {}).items():
        if stream.startswith(("VehicleState", "SwingCommand")):
            rows.append([f"{stream} period [us]",
                         f"mean {sp['mean_us']:.1f}  jitter p99 {sp['jitter_p99_us']:.1f}"])
    if "lateness" in loop:
        la = loop["lateness"]
        rows.append(["step lateness [us]",
                     f"p50 {_us(la['p50_us'])}  p99 {_us(la['p99_us'])}  max {_us(la['max_us'])}"])
    rate = loop.get("deadline_miss_rate")
    rows.append(["deadline misses", f"{loop.get('deadline_misses', 0)}"
                 + ("" if rate is None else f"  ({100 * rate:.2f} % of {loop['steps']} periods)")])
    if "states_sent" in loop:
        rows.append(["states sent / answered", f"{loop['states_sent']} / {loop['states_answered']}  "
                     f"(duplicate commands {loop['duplicate_commands']}, "
                     f"out of order {loop['out_of_order_commands']})"])
    for sender, w in loop.get("wire", {}).items():
        rows.append([f"wire {sender}", f"received {w['received']}  lost {w['lost']}  duplicated {w['duplicated']}"
                     f"  out of order {w['out_of_order']}"])
    if "autopilot_compute_us" in loop:
        ac = loop["autopilot_compute_us"]
        rows.append(["autopilot compute [us]", f"p50 {ac['p50']:.0f}  p99 {ac['p99']:.0f}  max {ac['max']:.0f}"])
    sat = loop.get("saturation_counts", {})
    rows.append(["failsafe steps / saturated", f"{loop.get('failsafe_steps', 0)} / "
                 + (", ".join(f"{k} {v}" for k, v in sat.items()) or "-")])
    limits = loop.get("time_in_limits_s", {})
    if any(v["rate_limit_s"] or v["position_limit_s"] for v in limits.values()):
        rows.append(["time in rate / position limit [s]", ", ".join(
            f"{ch} {v['rate_limit_s']:.3f} / {v['position_limit_s']:.3f}" for ch, v in limits.items())])
    rows.append(["rejected", ", ".join(f"{k} {v}" for k, v in loop.get("rejected", {}).items()) or "0"])
    cd = loop.get("countdown")
    if cd:
        cl = cd["latency"]
        rows.append([f"countdown ({cd['duration_s']:.3f} s, not in the above)",
                     f"states sent / answered {cd['states_sent']} / {cd['states_answered']}  latency p50 "
                     f"{_us(cl['p50_us'])}  p99 {_us(cl['p99_us'])}  max {_us(cl['max_us'])} us  "
                     f"deadline misses {cd['deadline_misses']}"])
    return format_table(["loop", "value"], rows)


def format_events(events: list[dict[str, Any]], limit: int = 20) -> str:
    if not events:
        return "events: none (no watchdog, failsafe or link events)"
    rows = [[f"{e['t_s']:.3f}", e["kind"], "" if e.get("seq") is None else str(e["seq"]), e.get("detail", "")]
            for e in events[:limit]]
    text = format_table(["t [s]", "event", "step", "detail"], rows)
    return text + (f"\n... {len(events) - limit} more in --json" if len(events) > limit else "")


def format_review(doc: dict[str, Any]) -> str:
    rec = doc["recording"]
    r = rec["run"]
    head = (f"review {rec['path']}: scenario {doc['scenario'] or '?'}, "
            f"{r.get('label.controller', '?')} over {r.get('transport', '?')}, {r.get('mode', '?')}"
            f"{'' if rec['complete'] else ' (INCOMPLETE recording)'}")
    parts = [head]
    if doc["results"]:
        parts.append(f"step metrics on the {doc.get('metrics_on', 'sent states')}:")
        parts.append(format_metrics(doc["results"]))
    parts += [format_loop(doc["loop"])]
    if doc.get("bending_growth_per_s"):
        from logs.structure_growth import describe

        parts.append("structure: " + "; ".join(describe(ch, r) for ch, r in doc["bending_growth_per_s"].items()))
    if "timing_budget" in doc:
        parts.append(format_timing_budget(doc["timing_budget"]))
    parts += [format_events(doc["events"])]
    if "explanation" in doc:
        parts.append(format_explanation(doc["explanation"]))
    parts += [f"warning: {w}" for w in doc["warnings"]]
    parts += [f"flag: {f}" for f in doc.get("flags", [])]
    return "\n".join(parts)


def format_timing_budget(budget: dict[str, Any]) -> str:
    if "unavailable" in budget:
        return f"timing budget: unavailable: {budget['unavailable']}"
    return format_budget(budget)


def format_comparison(doc_a: dict[str, Any], doc_b: dict[str, Any], delta: dict[str, Any]) -> str:
    la, lb = doc_a["recording"]["path"], doc_b["recording"]["path"]
    rows = []
    ra, rb = doc_a["results"], doc_b["results"]
    ca, cb = next(iter(ra), None), next(iter(rb), None)
    if ca and cb:
        for ch, metrics in ra[ca].items():
            for name, va in metrics.items():
                vb, d = rb[cb][ch][name], delta["results"][ch][name]
                if va is None and vb is None:
                    continue
                rows.append([ch, name, _f(va), _f(vb), _f(d, signed=True)])
    for key in ("p50_us", "p99_us", "max_us"):
        rows.append(["loop", f"latency {key}", _f(doc_a["loop"]["latency"][key], 1),
                     _f(doc_b["loop"]["latency"][key], 1), _f(delta["loop"]["latency"].get(key), 1, signed=True)])
    for key in ("deadline_misses", "failsafe_steps", "unanswered_states"):
        if key in doc_a["loop"] and key in doc_b["loop"]:
            rows.append(["loop", key, str(doc_a["loop"][key]), str(doc_b["loop"][key]),
                         _f(delta["loop"].get(key), 0, signed=True)])
    return f"A = {la}\nB = {lb}\n" + format_table(["channel", "metric", "A", "B", "B - A"], rows)


def _f(v: float | None, digits: int = 4, signed: bool = False) -> str:
    if v is None:
        return "-"
    return f"{v:+.{digits}f}" if signed else f"{v:.{digits}f}"


def format_replay(r: dict[str, Any]) -> str:
    """The replay beside the recording: does the plant's account of its command timing hold?"""
    verdict = "agrees" if r["agrees"] else "DISAGREES"
    lines = [f"replay with the recorded command offsets ({r['controller']}, {r['config']} configuration, "
             f"{r['samples']} samples): {verdict}, max |angle difference| {r['max_angle_error_rad']:.3g} rad "
             f"(tolerance {r['tolerance_rad']:g})"]
    rows = []
    for ch, m in r["metrics"].items():
        rec = r["recorded_metrics"][ch]
        if m.get("overshoot") is None:
            continue
        rows.append([ch, f"{rec['overshoot']:.6f}", f"{m['overshoot']:.6f}",
                     f"{m['overshoot'] - rec['overshoot']:+.2e}", f"{rec['sse']:.6f}", f"{m['sse']:.6f}"])
    if rows:
        lines.append(format_table(["channel", "overshoot rec", "overshoot replay", "delta", "sse rec", "sse replay"],
                                  rows))
    return "\n".join(lines)
