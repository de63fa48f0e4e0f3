"""What a campaign says: percentiles per controller and metric, the pass rate of each
requirement with a 95 % Wilson interval, sensitivities as Spearman rank correlations, the
worst cases, and figures. Reads DIR/cases.parquet; writes summary.json and report.md.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from hil.campaign.spec import CampaignSpec
from logs.plotting import save_figure

Z95 = 1.959963984540054
PERCENTILES = (1, 5, 50, 95, 99)
HALF_WIDTH_TARGET = 0.01  # "runs needed" for a +/-1 % interval on a pass rate


def wilson(passes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion."""
    if n == 0:
        return (0.0, 1.0)
    p = passes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def runs_needed(p: float, half_width: float = HALF_WIDTH_TARGET, z: float = Z95) -> int:
    """Runs for a normal-approximation interval of +/- half_width around pass rate p."""
    p = min(max(p, 1e-3), 1 - 1e-3)
    return math.ceil(z * z * p * (1 - p) / (half_width * half_width))


def _ranks(x: np.ndarray) -> np.ndarray:
    """Average ranks (ties share their mean rank), as Spearman's coefficient wants."""
    order = np.argsort(x, kind="mergesort")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(len(x), dtype=float)
    _, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    sums = np.bincount(inverse, weights=ranks)
    return sums[inverse] / counts[inverse]


def spearman(x: np.ndarray, y: np.ndarray) -> float | None:
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 3:
        return None
    rx, ry = _ranks(x[ok]), _ranks(y[ok])
    if rx.std() == 0 or ry.std() == 0:
        return None
    return float(np.corrcoef(rx, ry)[0, 1])


def _column(table: Any, name: str, mask: np.ndarray) -> np.ndarray:
    values = table[name].to_pylist()
    return np.array([np.nan if v is None else float(v) for v, m in zip(values, mask) if m], dtype=float)


def summarise(table: Any, spec: CampaignSpec, run_info: dict[str, Any]) -> dict[str, Any]:
    controllers = table["controller"].to_pylist()
    failed = np.array(table["failed"].to_pylist(), dtype=bool)
    out: dict[str, Any] = {"name": spec.name, "scenario": spec.scenario, "runs": spec.runs, "seed": spec.seed,
                           "controllers": list(spec.controllers),
                           "dispersions": {k: {"kind": d.kind, **d.params} for k, d in spec.dispersions.items()},
                           "requirements": {k: {"max": r.max, "min": r.min} for k, r in spec.requirements.items()},
                           **run_info, "per_controller": {}}
    numeric = [k for k in spec.dispersions if _is_numeric(table, k)]
    for c in spec.controllers:
        mask = np.array([x == c for x in controllers], dtype=bool)
        n = int(mask.sum())
        doc: dict[str, Any] = {"cases": n, "failed": int((failed & mask).sum()), "metrics": {}, "requirements": {},
                               "sensitivity": {}}
        for metric in spec.metrics:
            v = _column(table, metric, mask)
            v = v[np.isfinite(v)]
            if not v.size:
                continue
            p = np.percentile(v, PERCENTILES)
            doc["metrics"][metric] = {"mean": float(v.mean()), **{f"p{q}": float(x) for q, x in zip(PERCENTILES, p)},
                                      "max": float(v.max()), "n": int(v.size)}
        for metric, req in spec.requirements.items():
            v = table[metric].to_pylist()
            passes = sum(1 for x, m in zip(v, mask) if m and req.passes(x))
            low, high = wilson(passes, n)
            rate = passes / n if n else 0.0
            doc["requirements"][metric] = {"passes": passes, "cases": n, "pass_rate": rate, "wilson95": [low, high],
                                           "runs_for_1pct": runs_needed(rate)}
        for key in numeric:  # every dispersed parameter against every metric (summary.json)
            x = _column(table, key, mask)
            doc["sensitivity"][key] = {m: spearman(x, _column(table, m, mask)) for m in spec.metrics}
        out["per_controller"][c] = doc
    out["worst"] = worst_cases(table, spec)
    return out


def _is_numeric(table: Any, key: str) -> bool:
    import pyarrow as pa

    t = table.schema.field(key).type
    return pa.types.is_floating(t) or pa.types.is_integer(t)


def worst_cases(table: Any, spec: CampaignSpec, k: int = 10) -> dict[str, dict[str, list[dict[str, Any]]]]:
    rows = table.to_pylist()
    out: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for metric, req in spec.requirements.items():
        out[metric] = {}
        for c in spec.controllers:
            mine = [r for r in rows if r["controller"] == c]
            mine.sort(key=lambda r: req.margin(r.get(metric)))
            out[metric][c] = [{"case": r["case"], metric: r.get(metric), "margin": req.margin(r.get(metric)),
                               **{key: r.get(key) for key in spec.dispersions}} for r in mine[:k]]
    return out


def _f(v: Any, d: int = 4) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{d}f}" if isinstance(v, float) else str(v)


def format_tables(summary: dict[str, Any]) -> str:
    lines = [f"campaign {summary['name']}: {summary['runs']} cases x {', '.join(summary['controllers'])} "
             f"on {summary['scenario']}, seed {summary['seed']}"]
    lines += ["", "requirement pass rates (95 % Wilson interval):"]
    for metric in summary["requirements"]:
        for c, doc in summary["per_controller"].items():
            r = doc["requirements"][metric]
            lines.append(f"  {metric:26s} {c:6s} {100 * r['pass_rate']:6.2f} %  [{100 * r['wilson95'][0]:6.2f}, "
                         f"{100 * r['wilson95'][1]:6.2f}]  ({r['passes']}/{r['cases']}; "
                         f"{r['runs_for_1pct']} runs for +/-1 %)")
    lines += ["", "metrics (mean, P1, P5, P50, P95, P99, max):"]
    shown = sorted({*summary["requirements"], "pitch.sse", "pitch.overshoot", "swing.peak_rad"})
    for metric in shown:
        for c, doc in summary["per_controller"].items():
            m = doc["metrics"].get(metric)
            if m:
                lines.append(f"  {metric:26s} {c:6s} " + " ".join(_f(m[k]) for k in
                                                                 ("mean", "p1", "p5", "p50", "p95", "p99", "max")))
    for c, doc in summary["per_controller"].items():
        if doc["failed"]:
            lines.append(f"  {c}: {doc['failed']} cases failed (diverged or invalid)")
    return "\n".join(lines)


def write_report(out: Path, table: Any, spec: CampaignSpec, summary: dict[str, Any]) -> Path:
    figures = _figures(out, table, spec, summary)
    md = [f"# Campaign {spec.name}", "", f"{spec.runs} cases of `{spec.scenario}`, each flown by "
          f"{' and '.join(spec.controllers)}, seed {spec.seed}; engine {summary.get('engine')}, "
          f"{summary.get('wall_s', 0):.1f} s wall.", "", "## Dispersions", "",
          "| key | distribution |", "|---|---|"]
    md += [f"| `{k}` | {d['kind']} {', '.join(f'{a}={b}' for a, b in d.items() if a != 'kind')} |"
           for k, d in summary["dispersions"].items()]
    md += ["", "## Requirements: pass rates (95 % Wilson interval)", "",
           "| requirement | controller | pass rate | 95 % interval | passes | runs for +/-1 % |",
           "|---|---|---|---|---|---|"]
    for metric, req in spec.requirements.items():
        bound = " and ".join(f"{k} {v}" for k, v in (("<=", req.max), (">=", req.min)) if v is not None)
        for c, doc in summary["per_controller"].items():
            r = doc["requirements"][metric]
            md.append(f"| `{metric}` {bound} | {c} | {100 * r['pass_rate']:.2f} % | "
                      f"{100 * r['wilson95'][0]:.2f}-{100 * r['wilson95'][1]:.2f} % | {r['passes']}/{r['cases']} | "
                      f"{r['runs_for_1pct']} |")
    md += ["", "## Metrics", "", "| metric | controller | mean | P1 | P5 | P50 | P95 | P99 | max |",
           "|---|---|---|---|---|---|---|---|---|"]
    for metric in sorted({*spec.requirements, "pitch.sse", "pitch.overshoot", "pitch.settling_time_s",
                          "swing.peak_rad"}):
        for c, doc in summary["per_controller"].items():
            m = doc["metrics"].get(metric)
            if m:
                cells = " | ".join(_f(m[k]) for k in ("mean", "p1", "p5", "p50", "p95", "p99", "max"))
                md.append(f"| `{metric}` | {c} | {cells} |")
    md += ["", "## Sensitivity (Spearman rank correlation, parameter against metric)", ""]
    for c, doc in summary["per_controller"].items():
        sens = doc["sensitivity"]
        if not sens:
            continue
        # the report shows the requirements' metrics and pitch's; summary.json holds all of them
        metrics = sorted({*spec.requirements, "pitch.sse", "pitch.overshoot", "pitch.settling_time_s"})
        md += [f"{c}:", "", "| parameter | " + " | ".join(f"`{m}`" for m in metrics) + " |",
               "|---|" + "---|" * len(metrics)]
        md += [f"| `{k}` | " + " | ".join(_f(v[m], 3) for m in metrics) + " |" for k, v in sens.items()]
        md.append("")
    md += ["## Worst cases", ""]
    for metric, by_c in summary["worst"].items():
        for c, cases in by_c.items():
            keys = list(spec.dispersions)
            md += [f"`{metric}`, {c}:", "", "| case | value | " + " | ".join(f"`{k}`" for k in keys) + " |",
                   "|---|---|" + "---|" * len(keys)]
            md += [f"| {w['case']} | {_f(w[metric])} | " + " | ".join(_f(w[k]) for k in keys) + " |"
                   for w in cases]
            md.append("")
    md += ["## Figures", ""] + [f"![{p.stem}]({p.name})" for p in figures]
    path = out / "report.md"
    path.write_text("\n".join(md) + "\n", encoding="utf-8")
    return path


def _figures(out: Path, table: Any, spec: CampaignSpec, summary: dict[str, Any]) -> list[Path]:
    from logs.plotting import PlottingUnavailable, pyplot

    try:
        plt = pyplot()
    except PlottingUnavailable:
        return []
    paths = []
    controllers = table["controller"].to_pylist()
    for metric, req in spec.requirements.items():
        fig, ax = plt.subplots(figsize=(7, 3.6))
        for c in spec.controllers:
            v = _column(table, metric, np.array([x == c for x in controllers]))
            v = v[np.isfinite(v)]
            if v.size:
                ax.hist(v, bins=60, alpha=0.55, label=c)
        for bound in (req.max, req.min):
            if bound is not None:
                ax.axvline(bound, color="k", linestyle="--", linewidth=1, label="requirement")
        ax.set_xlabel(metric)
        ax.set_ylabel("cases")
        ax.legend()
        ax.grid(True, alpha=0.3)
        path = out / f"hist-{metric.replace('.', '-')}.png"
        save_figure(fig, path, dpi=90)
        paths.append(path)
    # the strongest parameter-metric pair per controller
    best = None
    for c, doc in summary["per_controller"].items():
        for key, by_metric in doc["sensitivity"].items():
            for metric, rho in by_metric.items():
                if rho is not None and (best is None or abs(rho) > abs(best[3])):
                    best = (c, key, metric, rho)
    if best is not None:
        _, key, metric, rho = best
        fig, ax = plt.subplots(figsize=(7, 4))
        for c in spec.controllers:
            mask = np.array([x == c for x in controllers], dtype=bool)
            ax.scatter(_column(table, key, mask), _column(table, metric, mask), s=4, alpha=0.4, label=c)
        ax.set_xlabel(key)
        ax.set_ylabel(metric)
        ax.set_title(f"strongest pair: Spearman {rho:+.2f}")
        ax.legend()
        ax.grid(True, alpha=0.3)
        path = out / "scatter-strongest.png"
        save_figure(fig, path, dpi=90)
        paths.append(path)
    return paths


def write_summary(out: Path, summary: dict[str, Any]) -> Path:
    path = out / "summary.json"
    path.write_text(json.dumps(summary, indent=2, allow_nan=False, default=_clean), encoding="utf-8")
    return path


def _clean(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    raise TypeError(type(v).__name__)


def compare(a: dict[str, Any], b: dict[str, Any]) -> str:
    lines = [f"A = {a['name']} ({a['runs']} cases), B = {b['name']} ({b['runs']} cases)", "",
             "pass rates, B - A:"]
    for c in a["per_controller"]:
        if c not in b["per_controller"]:
            continue
        for metric, ra in a["per_controller"][c]["requirements"].items():
            rb = b["per_controller"][c]["requirements"].get(metric)
            if rb:
                lines.append(f"  {metric:26s} {c:6s} {100 * ra['pass_rate']:6.2f} % -> {100 * rb['pass_rate']:6.2f} % "
                             f"({100 * (rb['pass_rate'] - ra['pass_rate']):+.2f} points)")
        lines.append("")
        lines.append(f"  metrics of {c}, P50 / P95, A -> B:")
        for metric, ma in a["per_controller"][c]["metrics"].items():
            mb = b["per_controller"][c]["metrics"].get(metric)
            if mb and metric.startswith(("pitch.", "swing.")):
                lines.append(f"  {metric:26s} {_f(ma['p50'])} / {_f(ma['p95'])} -> {_f(mb['p50'])} / {_f(mb['p95'])}")
    return "\n".join(lines)
