"""`hil faults`: a matrix of link and process faults, each run as a real two-process rehearsal
(realtime, MAVLink on 127.0.0.1), judged from its recording.

Per fault: what detected it, how many periods until the failsafe engaged (counted from the
newest state a command answered, as the watchdog counts), how long after traffic returned the
loop recovered, whether anything the plant saw is missing from its recording (must be 0), and
the effect on the step metrics.
"""

from __future__ import annotations

import json
import signal
import subprocess
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.rig.processes import (
    free_udp_port,
    python_module,
    session_signing_env,
    start,
    stop,
    wait_until_connected,
    wait_until_ready,
)
from logs.loop_metrics import latencies_ns, run_results
from logs.recording import RunData, read_recording
from logs.tables import format_table
from logs.topics import RAW_RX_TOPIC, RAW_TX_TOPIC
from plant_server.scenario import countdown_periods

# A process is killed this far into the flight, past T-0: killed in the countdown, the watchdog
# would count from a countdown answer, and the failsafe's periods would not be the fault's.
KILL_INTO_FLIGHT_S = 0.25
# The restarted autopilot's run is this much longer: a new process's start-up (imports, binding,
# the plant's announcements) takes ~0.3 s idle here and several times that on a loaded machine
# (its first answer came 0.32 s after its start idle, 0.35-0.41 s beside tools/cpu-hog; a
# 4 s run left about 3.3 s for it, and a fresh-clone CI of 574a6f2 ended one in failsafe).
RESTART_ALLOWANCE_S = 4.0


@dataclass(frozen=True)
class FaultCase:
    name: str
    plant_faults: tuple[str, ...] = ()
    autopilot_faults: tuple[str, ...] = ()
    process: str | None = None  # "kill-autopilot" (killed, restarted) or "kill-plant"

    @property
    def specs(self) -> list[str]:
        return [*self.plant_faults, *[f"autopilot {f}" for f in self.autopilot_faults]]

    def duration_s(self, base_s: float) -> float:
        return base_s + (RESTART_ALLOWANCE_S if self.process == "kill-autopilot" else 0.0)


def cases(quick: bool) -> list[FaultCase]:
    out = [
        FaultCase("none (baseline)"),
        FaultCase("command path: drop 5 %", ("rx:drop=0.05",)),
        FaultCase("state path: drop 5 %", ("tx:drop=0.05",)),
        FaultCase("command path: delay 2 ms", ("rx:delay=2ms",)),
        FaultCase("command path: delay 2+-1.5 ms", ("rx:delay=2ms+-1.5ms",)),
        FaultCase("command path: duplicate 5 %", ("rx:duplicate=0.05",)),
        FaultCase("command path: reorder 5 %", ("rx:reorder=0.05",)),
        FaultCase("command path: corrupt 5 %", ("rx:corrupt=0.05",)),
        FaultCase("command path: stall 0.5 s", ("rx:stall=0.5s@1.5s",)),
        FaultCase("state path: stall 0.5 s", ("tx:stall=0.5s@1.5s",)),
        FaultCase("autopilot: delay its answers 3 ms", autopilot_faults=("tx:delay=3ms",)),
        FaultCase("autopilot killed, restarted", process="kill-autopilot"),
        FaultCase("plant killed", process="kill-plant"),
    ]
    if quick:
        keep = {"none (baseline)", "command path: drop 5 %", "command path: delay 2 ms",
                "command path: corrupt 5 %", "command path: stall 0.5 s", "autopilot killed, restarted"}
        out = [c for c in out if c.name in keep]
    return out


def run_case(case: FaultCase, rec: Path, rate_hz: float, duration_s: float, stale_after: int,
             signing: bool = True) -> dict[str, Any]:
    port = free_udp_port()
    env = session_signing_env(signing)
    summary = rec.with_suffix(".plant.json")
    ready = rec.with_suffix(".ready")
    restart_summary = rec.with_suffix(".restarted-autopilot.json")
    restarted_ns: int | None = None
    plant_argv = python_module("plant_server.cli", [
        "--mavlink", f"udpin:127.0.0.1:{port}", "--mode", "realtime", "--rate-hz", str(rate_hz),
        "--duration-s", str(duration_s), "--record", str(rec), "--summary-json", str(summary),
        "--stale-after-periods", str(stale_after), "--ready-file", str(ready), "--quiet", "--label", "controller=pd",
        *[a for f in case.plant_faults for a in ("--fault", f)]])
    ap_argv = python_module("autopilot.cli", [
        "--mavlink", f"udpout:127.0.0.1:{port}", "--quiet", "--max-runtime-s", str(duration_s * 10 + 60),
        *[a for f in case.autopilot_faults for a in ("--fault", f)]])
    ready.unlink(missing_ok=True)  # an earlier run's in the same --out would say 'connected' at once
    plant = start(plant_argv, env)
    procs: list[subprocess.Popen] = []
    try:
        if not wait_until_ready(plant, ready):
            raise RuntimeError(f"{case.name}: the plant exited ({plant.poll()}) or never said it was ready")
        procs.append(start(ap_argv, env))
        if case.process is not None and not wait_until_connected(plant, ready):
            exited = plant.poll()
            raise RuntimeError(f"{case.name}: " + (f"the plant exited ({exited}) before an autopilot connected"
                                                   if exited is not None else "the plant saw no autopilot connect")
                               + ", so there was nothing to kill")
        # The countdown is paced from the connection, so this is at least KILL_INTO_FLIGHT_S past
        # T-0 (seeing the ready file late only makes it later).
        if case.process is not None:
            time.sleep(countdown_periods(None, "realtime", rate_hz) / rate_hz + KILL_INTO_FLIGHT_S)
        if case.process == "kill-autopilot":
            procs[0].send_signal(signal.SIGKILL)
            procs[0].wait(10)
            time.sleep(0.5)
            restart_summary.unlink(missing_ok=True)
            restarted_ns = time.monotonic_ns()  # the clock the plant stamps its receptions with
            procs.append(start([*ap_argv, "--summary-json", str(restart_summary)], env))
        elif case.process == "kill-plant":
            plant.send_signal(signal.SIGKILL)
        plant.wait(duration_s * 10 + 60)
    except subprocess.TimeoutExpired:
        stop(plant)
    finally:
        if plant.poll() is None:  # only when something above raised
            stop(plant)
        for p in procs:
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                stop(p)
    deadline = time.monotonic() + 30
    while case.process == "kill-plant" and time.monotonic() < deadline and not read_recording(rec).complete:
        time.sleep(0.2)  # the recorder process finishes the file once the plant's pipe closes
    plant_summary = json.loads(summary.read_text()) if summary.exists() else None
    run = read_recording(rec)  # once, for the judgement and the restart's report
    row = judge(case, run, plant_summary, plant.returncode)
    if restarted_ns is not None:
        row["restarted_autopilot"] = restart_report(procs[-1], restart_summary, run, restarted_ns)
    return row


def restart_report(proc: subprocess.Popen, summary: Path, run: RunData, started_ns: int) -> dict[str, Any]:
    """How the restarted autopilot fared, so a row that did not recover says whether it came up
    late, answered nothing, or died."""
    doc = json.loads(summary.read_text()) if summary.exists() else {}
    rx_ns = run.commands.get("rx_ns", np.empty(0, np.int64))
    after = rx_ns[rx_ns >= started_ns]
    return {"status": proc.returncode, "outcome": doc.get("outcome"), "answered": doc.get("answered"),
            # From its process's start to the plant's first command from it: imports, binding and
            # the plant's announcements, which load stretches (None: none came).
            "first_answer_after_s": round(int(after.min() - started_ns) / 1e9, 3) if after.size else None}


@dataclass
class FaultRow:
    """One case's row of the campaign (`hil faults --json` prints each as an object). A case that
    could not be run or judged has its `error` and None (or nothing) for what was not measured."""

    fault: str
    specs: list[str]
    process: str | None
    plant_status: int | None = None
    recording_complete: bool | None = None
    detected_by: dict[str, int] = field(default_factory=dict)
    failsafe_engaged_after_periods: int | None = None
    failsafe_steps: int = 0
    recovered_after_s: float | None = None
    # The failsafe the fault engaged was cleared once commands came back. Not "off at the end": a
    # stall of this machine's in the last periods can engage it again there, a second engagement
    # that detected_by counts and that is not this fault's.
    recovered: bool | None = None
    lost_in_recording: int | None = None
    latency_min_us: float | None = None
    latency_p50_us: float | None = None
    latency_max_us: float | None = None
    step_lateness_max_us: float | None = None
    command_silence_max_us: float | None = None
    pitch: dict[str, float | None] = field(default_factory=lambda: {"sse": None, "overshoot": None})
    plant_faults_applied: dict[str, Any] | None = None
    restarted_autopilot: dict[str, Any] | None = None  # the kill-autopilot case: restart_report's
    error: str | None = None


def judge(case: FaultCase, run: RunData, plant_summary: dict | None, plant_status: int) -> dict[str, Any]:
    doc = run_results(run)
    loop = doc["loop"]
    st = run.steps
    failsafe = st["failsafe"].astype(bool) if len(st["seq"]) else np.zeros(0, dtype=bool)
    detection: dict[str, int] = {f"rejected {k}": v for k, v in loop["rejected"].items()}
    for sender, w in loop["wire"].items():
        for key in ("lost", "duplicated", "out_of_order"):
            if w[key]:
                detection[f"wire {key} ({sender})"] = w[key]
    for kind in ("watchdog_stale", "command_timeout", "failsafe_engaged", "heartbeat_lost"):
        if loop["event_counts"].get(kind):
            detection[kind] = loop["event_counts"][kind]
    if loop.get("unanswered_states"):
        detection["unanswered states"] = loop["unanswered_states"]
    engaged_after = recovered_s = None
    c = run.commands
    if failsafe.any():
        first = int(np.argmax(failsafe))
        seqs, cmd_seq = st["seq"], st["command_seq"]
        # From the newest state answered before it, as the watchdog counts (stale when a step is
        # more than stale_after past the state its command answers): not from the last step whose
        # command answered its own state, which a loaded machine's one-period-late answers never
        # give. A step's -1 is "no command yet", which the watchdog counts as answering state -1;
        # a command still in effect from the countdown answers a negative state.
        engaged_after = int(seqs[first] - (cmd_seq[:first].max() if first else -1))
        cleared = [e["log_time"] for e in run.events if e["kind"] == "failsafe_cleared"]
        returned = c["rx_ns"][c["state_seq"] >= seqs[first]] if len(c["state_seq"]) else np.empty(0)
        back_ns = int(returned.min()) if returned.size else None
        after = [t for t in cleared if back_ns is not None and t >= back_ns]
        if after:
            # from the first command received after the outage to the step that cleared the failsafe
            recovered_s = (after[0] - back_ns) / 1e9
    lost_in_recording = None
    if plant_summary is not None:
        link = plant_summary["link"]
        lost_in_recording = (link["rx_units"] - run.topics[RAW_RX_TOPIC]) \
            + (link["tx_units"] - run.topics[RAW_TX_TOPIC])
    elif case.process == "kill-plant":
        lost_in_recording = 0 if run.complete else None
    metrics = doc["results"].get("pd", {}).get("pitch", {})
    # The longest the plant heard no command, from its first state to its last: what its
    # watchdog saw, in time, whether a stalled autopilot later answered the old states or not.
    # None without a command at all (a dead autopilot is no stall of the machine's).
    tx = run.states.get("tx_ns", np.empty(0, np.int64))
    rx = c.get("rx_ns", np.empty(0, np.int64))
    heard_ns = np.sort(np.concatenate([tx[:1], rx, tx[-1:]])) if tx.size and rx.size else np.empty(0)
    silence_us = float(np.diff(heard_ns).max()) / 1e3 if heard_ns.size > 1 else None
    return asdict(FaultRow(
        case.name, case.specs, case.process, plant_status=plant_status, recording_complete=run.complete,
        detected_by=detection, failsafe_engaged_after_periods=engaged_after, failsafe_steps=int(failsafe.sum()),
        recovered_after_s=recovered_s, recovered=recovered_s is not None if failsafe.any() else None,
        lost_in_recording=lost_in_recording,
        latency_min_us=float(latencies_ns(run).min()) / 1e3 if loop["latency"]["samples"] else None,
        latency_p50_us=loop["latency"]["p50_us"], latency_max_us=loop["latency"]["max_us"],
        step_lateness_max_us=(loop.get("lateness") or {}).get("max_us"), command_silence_max_us=silence_us,
        pitch={k: metrics.get(k) for k in ("sse", "overshoot")},
        plant_faults_applied=(plant_summary or {}).get("faults")))


def not_clean(rows: list[dict[str, Any]]) -> list[str]:
    """The faults the rig did not survive cleanly: a case that could not be run, records lost, or
    a failsafe never left. A killed plant cannot leave its failsafe (nothing runs to leave it), so
    that row is judged by its recording alone."""
    return [r["fault"] for r in rows if r.get("error") or r["lost_in_recording"] not in (0, None)
            or (r["failsafe_steps"] and r["recovered"] is False and r["process"] != "kill-plant")]


def failed_row(case: FaultCase, exc: Exception) -> dict[str, Any]:
    """A case that could not be run or judged: said in its row, and the campaign goes on (its
    recording, if any, stays in --out)."""
    return asdict(FaultRow(case.name, case.specs, case.process, error=f"{type(exc).__name__}: {exc}"))


def run_campaign(quick: bool = False, out_dir: str | None = None, progress: Any = None,
                 signing: bool = True) -> list[dict[str, Any]]:
    rate, duration = (200.0, 4.0) if quick else (250.0, 4.0)
    rows = []
    with tempfile.TemporaryDirectory(prefix="hil-faults-") as tmp:
        base = Path(out_dir) if out_dir else Path(tmp)
        base.mkdir(parents=True, exist_ok=True)
        todo = cases(quick)
        for i, case in enumerate(todo):
            if progress:
                progress(i, len(todo), case.name)
            try:
                rows.append(run_case(case, base / f"fault-{i:02d}.mcap", rate, case.duration_s(duration), 5, signing))
            except Exception as exc:  # one case's failure must not cost the others' rows
                rows.append(failed_row(case, exc))
        if progress:
            progress(len(todo), len(todo), "done")
    baseline = rows[0]["pitch"]
    base_latency = rows[0]["latency_p50_us"]
    for r in rows:
        if base_latency and r["latency_p50_us"] and r["latency_p50_us"] > 2 * base_latency + 200:
            r["detected_by"]["latency p50 over baseline [us]"] = round(r["latency_p50_us"] - base_latency)
        r["pitch_delta"] = {k: (None if r["pitch"].get(k) is None or baseline.get(k) is None
                                else r["pitch"][k] - baseline[k]) for k in ("sse", "overshoot")}
    return rows


def format_campaign(rows: list[dict[str, Any]]) -> str:
    def det(d: dict[str, int]) -> str:
        return ", ".join(f"{k} {v}" for k, v in d.items()) or "-"

    table = []
    for r in rows:
        dp = r["pitch_delta"]
        table.append([
            r["fault"], f"NOT RUN: {r['error']}"[:70] if r.get("error") else det(r["detected_by"])[:70],
            "-" if r["failsafe_engaged_after_periods"] is None else str(r["failsafe_engaged_after_periods"]),
            "-" if r["recovered"] is None else (("yes" if r["recovered"] else "NO")
                                                + ("" if r["recovered_after_s"] is None
                                                   else f" ({1e3 * r['recovered_after_s']:.1f} ms)")),
            "-" if r["lost_in_recording"] is None else str(r["lost_in_recording"]),
            "-" if dp["overshoot"] is None else f"{dp['sse']:+.4f} / {dp['overshoot']:+.4f}",
        ])
    return format_table(["fault", "detected by", "failsafe after [periods]", "recovered", "lost in recording",
                         "d sse / d overshoot"], table)
