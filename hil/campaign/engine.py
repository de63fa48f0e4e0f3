"""`hil campaign run|resume|show|compare|rerun|scenario`: dispersion campaigns.

Cases are grouped into batches of lanes that share a structure (hil/offline/batch.py) and
flown by the batch engine (hil/offline/batch.py), each case by each controller. A manifest
(DIR/campaign.json) lists the batches; each finished batch is one Parquet file in
DIR/batches/, so an interrupted campaign (Ctrl-C, a lost node) resumes by running only the
missing ones. Engines: `local` (a process pool over the machine's cores) and `ray` (Ray tasks,
on a cluster or a local Ray). Either engine's task flies the controllers' batches of the same
cases, each case drawn and built once, and retries a batch that raised once, alone. Results
never depend on the engine, the worker count or the order of completion: each lane is its case
alone.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import time
from collections import defaultdict
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from hil.campaign.spec import CampaignSpec, SpecError, parse_spec
from logs.run_metadata import versions
from plant_server.scenario import ScenarioError, scenario_from_dict

MANIFEST = "campaign.json"
BATCHES = "batches"
# Test hook: fail the first attempt of this batch id (tests of retries and reporting).
FAIL_ONCE_ENV = "HIL_CAMPAIGN_TEST_FAIL_ONCE"
# Test hook: each batch waits this long first (compiled batches finish faster than an interrupt lands).
PAUSE_ENV = "HIL_CAMPAIGN_TEST_BATCH_PAUSE_S"


@dataclass(frozen=True)
class Batch:
    id: str
    controller: str
    cases: tuple[int, ...]


def plan(spec: CampaignSpec) -> list[Batch]:
    """Deterministic batches: cases in order, grouped by controller and structure, chunked."""
    from hil.offline.batch import is_structural, structure_of

    groups: dict[Any, list[int]] = defaultdict(list)
    if not any(is_structural(k) for k in spec.dispersions):
        # One structure, the base's: no case need be built here (a case the scenario refuses
        # is still reported by its batch).
        groups[repr(structure_of(spec.base))] = list(range(spec.runs))
    else:
        for case in range(spec.runs):
            try:
                scenario, _ = spec.case(spec.draws(case), spec.controllers[0])
                key = repr(structure_of(scenario))
            except (ScenarioError, ValueError):
                key = "invalid"  # reported per case by the batch
            groups[key].append(case)
    batches = []
    for controller in spec.controllers:
        for gi, key in enumerate(sorted(groups)):
            cases = groups[key]
            for start in range(0, len(cases), spec.batch_size):
                batches.append(Batch(f"{controller}-{gi:03d}-{start // spec.batch_size:05d}", controller,
                                     tuple(cases[start:start + spec.batch_size])))
    return batches


def _build_cases(spec: CampaignSpec, cases: tuple[int, ...]) -> list[tuple[int, dict[str, Any], Any]]:
    """Per case: its drawn values and its (scenario, config) or the scenario's refusal. The
    config is built for the spec's first controller; _fly swaps in the batch's."""
    built = []
    for case in cases:
        values = spec.draws(case)
        try:
            made: Any = spec.case(values, spec.controllers[0])
        except (ScenarioError, ValueError) as exc:
            made = f"invalid case: {exc}"
        built.append((case, values, made))
    return built


def _fly(spec: CampaignSpec, batch: Batch, built: list[tuple[int, dict[str, Any], Any]],
         fail_marker: str | None) -> list[dict[str, Any]]:
    """Fly one batch over its built cases; one row per case (a case whose drawn values the
    scenario refuses, or whose model diverged, is a row with failed and its error)."""
    from hil.offline.batch import simulate_batch

    if os.environ.get(PAUSE_ENV):
        time.sleep(float(os.environ[PAUSE_ENV]))
    if fail_marker and batch.id == os.environ.get(FAIL_ONCE_ENV) and not Path(fail_marker).exists():
        Path(fail_marker).write_text("failed once\n")
        raise RuntimeError(f"injected failure of batch {batch.id}")
    rows: dict[int, dict[str, Any]] = {}
    lanes, scenarios, configs = [], [], []
    for case, values, made in built:
        rows[case] = {"case": case, "controller": batch.controller, **values}
        if isinstance(made, str):
            rows[case].update(failed=True, error=made)
            continue
        lanes.append(case)
        scenarios.append(made[0])
        configs.append(replace(made[1], controller=batch.controller))
    if lanes:
        result = simulate_batch(scenarios, configs)
        for case, metrics in zip(lanes, result.metrics):
            rows[case].update(metrics)
    if spec.margins:
        from hil.margins.analysis import case_margins

        for case, scenario, config in zip(lanes, scenarios, configs):
            rows[case].update(case_margins(scenario, config))
    return [rows[c] for c in batch.cases]


def _fly_unit(spec: CampaignSpec, unit: list[Batch], fail_marker: str | None) -> list[tuple[list | None, str | None]]:
    """Batches over the same cases (one per controller), each case drawn and built once. Per
    batch: its rows, or its error (the engine retries that batch alone)."""
    built = _build_cases(spec, unit[0].cases)
    out: list[tuple[list | None, str | None]] = []
    for b in unit:
        try:
            out.append((_fly(spec, b, built, fail_marker), None))
        except Exception as exc:  # reported to the engine, which retries this batch
            out.append((None, f"{type(exc).__name__}: {exc}"))
    return out


def run_and_write(spec: CampaignSpec, batches: list[Batch], out: Path, columns: list[str],
                  fail_marker: str | None = None) -> list[str | None]:
    """The local engine's task: a unit flown (_fly_unit), each batch's file written here. Per
    batch: None, or its error."""
    errors: list[str | None] = []
    for b, (rows, error) in zip(batches, _fly_unit(spec, batches, fail_marker)):
        if rows is not None:
            _write_batch(out, b, rows, columns)
        errors.append(error)
    return errors


def _units(todo: list[Batch]) -> list[list[Batch]]:
    """The controllers' batches of the same cases, together: one task each."""
    units: dict[tuple[int, ...], list[Batch]] = defaultdict(list)
    for b in todo:
        units[b.cases].append(b)
    return list(units.values())


def _settle(b: Batch, error: str | None, report: dict[str, Any], bar: Any) -> bool:
    """Book one batch's outcome; True when it failed for the first time (retry it alone)."""
    if error is None:
        report["ran"].append(b.id)
        if bar is not None:
            bar.update(len(b.cases))
        return False
    if b.id in report["retried"]:
        report["failed"][b.id] = error
        return False
    report["retried"].append(b.id)  # both engines retry a failed batch once
    return True


def _write_batch(out: Path, batch: Batch, rows: list[dict[str, Any]], columns: list[str]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pydict({c: [r.get(c) for r in rows] for c in columns}, schema=_schema(columns, rows))
    tmp = out / BATCHES / f".{batch.id}.parquet.tmp"
    pq.write_table(table, tmp)
    tmp.replace(out / BATCHES / f"{batch.id}.parquet")  # whole files only: a batch is done or absent


def _schema(columns: list[str], rows: list[dict[str, Any]]) -> Any:
    import pyarrow as pa

    fields = []
    for c in columns:
        if c in ("case",):
            t = pa.int64()
        elif c in ("controller", "error"):
            t = pa.string()
        elif c == "failed":
            t = pa.bool_()
        else:  # drawn values keep their type (a choice of strings, integers, booleans); metrics are floats
            sample = next((r[c] for r in rows if r.get(c) is not None), None)
            t = pa.bool_() if isinstance(sample, bool) else pa.string() if isinstance(sample, str) else \
                pa.int64() if isinstance(sample, int) else pa.float64()
        fields.append(pa.field(c, t))
    return pa.schema(fields)


def columns_of(spec: CampaignSpec) -> list[str]:
    return ["case", "controller", *spec.dispersions, *spec.metrics, "failed", "error"]


def write_manifest(out: Path, spec: CampaignSpec, batches: list[Batch], engine: str) -> None:
    doc = {"name": spec.name, "spec_source": spec.source, "spec_text": spec.text, "runs": spec.runs,
           "seed": spec.seed, "controllers": list(spec.controllers), "base_scenario": spec.base.to_dict(),
           "engine": engine, "versions": versions(),
           "batches": [{"id": b.id, "controller": b.controller, "cases": list(b.cases)} for b in batches]}
    (out / MANIFEST).write_text(json.dumps(doc, indent=1), encoding="utf-8")


def load_manifest(out: Path) -> tuple[CampaignSpec, list[Batch], dict[str, Any]]:
    path = out / MANIFEST
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise SpecError(f"{path}: not a campaign folder ({exc})") from None
    base = scenario_from_dict(doc["base_scenario"], f"{path} base scenario")
    spec = parse_spec(doc["spec_text"], doc["spec_source"], Path(doc["spec_source"]).parent, doc["runs"], base)
    batches = [Batch(b["id"], b["controller"], tuple(b["cases"])) for b in doc["batches"]]
    return spec, batches, doc


def missing_batches(out: Path, batches: list[Batch]) -> list[Batch]:
    return [b for b in batches if not (out / BATCHES / f"{b.id}.parquet").exists()]


class Interrupted(RuntimeError):
    pass


def execute(spec: CampaignSpec, batches: list[Batch], out: Path, engine: str = "local", workers: int | None = None,
            address: str | None = None, progress: Any = None) -> dict[str, Any]:
    """Run the missing batches with the engine; returns {"ran": [...], "failed": {id: error}}."""
    (out / BATCHES).mkdir(parents=True, exist_ok=True)
    todo = missing_batches(out, batches)
    columns = columns_of(spec)
    total = sum(len(b.cases) for b in batches)
    done = total - sum(len(b.cases) for b in todo)
    marker = str(out / ".fail-once-marker")
    report: dict[str, Any] = {"ran": [], "failed": {}, "retried": []}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, initial=done, unit="case", desc=spec.name, dynamic_ncols=True)
    start = time.monotonic()
    try:
        if engine == "ray":
            # Ray prints its own notices (a task retried, a worker lost) on the driver's stdout,
            # which belongs to --json's document: send them to stderr.
            with contextlib.redirect_stdout(sys.stderr):
                _execute_ray(spec, todo, out, columns, workers, address, marker, report, bar)
        else:
            _execute_local(spec, todo, out, columns, workers, marker, report, bar)
    except KeyboardInterrupt:
        raise Interrupted(f"interrupted: {len(missing_batches(out, batches))} of {len(batches)} batches still to "
                          f"run; finished ones are kept in {out / BATCHES}: hil campaign resume {out}") from None
    finally:
        if bar is not None:
            bar.close()
    report["wall_s"] = time.monotonic() - start
    report["cases"] = sum(len(b.cases) for b in todo)
    return report


def _execute_local(spec: CampaignSpec, todo: list[Batch], out: Path, columns: list[str], workers: int | None,
                   marker: str, report: dict[str, Any], bar: Any) -> None:
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    cores = len(os.sched_getaffinity(0))
    # One compiled thread per process, never more processes than cores.
    workers = min(workers or cores, cores)
    with ProcessPoolExecutor(max_workers=workers) as pool:
        pending = {pool.submit(run_and_write, spec, unit, out, columns, marker): unit for unit in _units(todo)}
        try:
            while pending:
                retry = {}
                for future in as_completed(pending):
                    unit = pending[future]
                    try:
                        errors = future.result()
                    except Exception as exc:  # the worker itself failed: every batch of the unit did
                        errors = [f"{type(exc).__name__}: {exc}"] * len(unit)
                    for b, error in zip(unit, errors):
                        if not _settle(b, error, report, bar):
                            continue
                        try:
                            retry[pool.submit(run_and_write, spec, [b], out, columns, marker)] = [b]
                        except BrokenProcessPool as exc:  # a worker died: no retry here; resume runs it
                            report["failed"][b.id] = f"{error} (not retried: {exc})"
                pending = retry
        except KeyboardInterrupt:
            for f in pending:
                f.cancel()
            pool.shutdown(wait=False, cancel_futures=True)
            raise


def _execute_ray(spec: CampaignSpec, todo: list[Batch], out: Path, columns: list[str], workers: int | None,
                 address: str | None, marker: str, report: dict[str, Any], bar: Any) -> None:
    try:
        import ray
    except ImportError:
        raise SpecError("the ray engine needs Ray: pip install -e '.[cluster]'") from None
    address = address or os.environ.get("RAY_ADDRESS")
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False, **_loopback_driver(address))
        else:  # no cluster: a local Ray on this machine's cores, on loopback only
            ray.init(num_cpus=workers or os.cpu_count(), include_dashboard=False, log_to_driver=False,
                     _node_ip_address="127.0.0.1")
    # Ray retries a task whose worker died; a batch that raised comes back as an error and is
    # retried alone, as the local engine does. Rows come back to the driver, which writes them
    # (a cluster's nodes need not share its disk).
    remote = ray.remote(max_retries=2)(_ray_unit)
    spec_ref = ray.put(spec)
    fail_once = os.environ.get(FAIL_ONCE_ENV)
    refs = {remote.remote(spec_ref, unit, marker, fail_once): unit for unit in _units(todo)}
    try:
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1)
            for ref in ready:
                unit = refs.pop(ref)
                try:
                    node, results = ray.get(ref)
                    nodes = report.setdefault("ray_nodes", {})  # which node flew how many units
                    nodes[node] = nodes.get(node, 0) + 1
                except Exception as exc:  # retries exhausted
                    results = [(None, f"{type(exc).__name__}: {exc}")] * len(unit)
                for b, (rows, error) in zip(unit, results):
                    if rows is not None:
                        _write_batch(out, b, rows, columns)
                    if _settle(b, error, report, bar):
                        refs[remote.remote(spec_ref, [b], marker, fail_once)] = [b]
    except KeyboardInterrupt:
        for ref in refs:
            ray.cancel(ref, force=True)
        raise


def _loopback_driver(address: str) -> dict[str, str]:
    """A cluster on this host's loopback (127.0.0.2:6379, say): the driver names itself by that
    address. Ray otherwise takes this node's IP from the route to the outside world and looks
    for a raylet there (and rewrites 127.0.0.1 and localhost to that IP), off the loopback."""
    import ipaddress

    host = address.rsplit(":", 1)[0].strip("[]")
    try:
        loopback = ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = host == "localhost"
    return {"_node_ip_address": host} if loopback and host not in ("127.0.0.1", "localhost", "::1") else {}


def _ray_unit(spec: CampaignSpec, unit: list[Batch], marker: str,
              fail_once: str | None) -> tuple[str, list[tuple[list | None, str | None]]]:
    """(the Ray node that flew it, the unit's results)."""
    import ray

    if fail_once:
        os.environ[FAIL_ONCE_ENV] = fail_once
    return ray.get_runtime_context().get_node_id(), _fly_unit(spec, unit, marker)


def collect(out: Path, spec: CampaignSpec, batches: list[Batch]) -> Any:
    """All batches into DIR/cases.parquet, ordered by case and controller."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    tables = [pq.read_table(out / BATCHES / f"{b.id}.parquet") for b in batches
              if (out / BATCHES / f"{b.id}.parquet").exists()]
    # No batch finished (all failed): an empty table with the columns, so the summary says so.
    table = pa.concat_tables(tables, promote_options="permissive") if tables else \
        _schema(columns_of(spec), []).empty_table()
    if table.num_rows:
        import pyarrow.compute as pc

        rank = pc.index_in(table["controller"], value_set=pa.array(list(spec.controllers)))
        order = pc.sort_indices(pa.table({"case": table["case"], "rank": rank}),
                                sort_keys=[("case", "ascending"), ("rank", "ascending")])
        table = table.take(order)
    pq.write_table(table, out / "cases.parquet")
    return table
