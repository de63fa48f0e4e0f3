"""`hil bench`: the standard latency/jitter tests of the loop, with their floors.

Loop rates 100, 250, 500 and 1000 Hz, realtime, recording on, over MAVLink/UDP on
127.0.0.1 (and over CAN where vcan0 exists), each against the floor measured in the same
run: a raw UDP ping-pong between two Python processes (a raw CAN socket ping-pong on
vcan0). Plus lockstep throughput at 1 kHz. Writes report.md, results.json and latency
histograms; timings on a shared machine vary from run to run.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from hil.bench import machine_noise
from hil.bench.udp_pingpong import pingpong
from hil.rig.processes import free_tcp_port, free_udp_port
from hil.rig.rehearse import Rehearsal, run_rehearsal
from logs.loop_metrics import latencies_ns
from logs.percentiles import percentiles_us
from logs.plotting import save_figure
from logs.recording import read_recording
from logs.tables import format_table
from protocols.can_link import vcan0_available as vcan0

RATES_HZ = (100.0, 250.0, 500.0, 1000.0)


_CAN_ECHO = """
import socket, struct, sys
s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW); s.bind(("vcan0",))
s.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, struct.pack("=II", 0x7A0, 0x7FF))
print("ready", flush=True)
for _ in range(int(sys.argv[1])):
    f = s.recv(16); s.send(struct.pack("=IB3x8s", 0x7A1, 8, f[8:16]))
"""


def can_pingpong(count: int, rate_hz: float) -> np.ndarray:
    """Raw CAN socket round trips on vcan0 (ids 0x7A0/0x7A1, outside the DBC)."""
    import struct

    child = subprocess.Popen([sys.executable, "-c", _CAN_ECHO, str(count)], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "ready"
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        s.bind(("vcan0",))
        s.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, struct.pack("=II", 0x7A1, 0x7FF))
        s.settimeout(5)
        rtt = np.empty(count, dtype=np.int64)
        period = round(1e9 / rate_hz)
        next_t = time.monotonic_ns()
        for i in range(count):
            t0 = time.monotonic_ns()
            s.send(struct.pack("=IB3x8s", 0x7A0, 8, i.to_bytes(8, "little")))
            s.recv(16)
            rtt[i] = time.monotonic_ns() - t0
            next_t += period
            while time.monotonic_ns() < next_t:
                time.sleep(max(0.0, (next_t - time.monotonic_ns()) / 1e9 - 100e-6))
        s.close()
        return rtt
    finally:
        if child.poll() is None:
            try:
                child.wait(10)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()


# The loop is timed on the paper's nominal case flown by the classical PD: stable at every rate
# the suite runs. Not the coupled case: with commands acting when they arrive, the paper PD's
# derivative kick (357 rad at 1 kHz) lasts from the first answer's arrival to the second's, so
# a slow first exchange (a cold start beside the live view) lengthens it and the coupled
# vehicle can leave the model's domain (seen in `hil bench --quick`); the fuzzy PD is not
# stable at 100 Hz on that case either (docs/paper-reproduction.md).
BENCH_SCENARIO, BENCH_CONTROLLER = "paper-nominal", "pd"


class RowFailed(RuntimeError):
    pass


def _run(out_dir: Path, transport: str, mode: str, rate: float, duration: float, name: str = "",
         rt: Any = None, **outputs: str) -> tuple[dict, np.ndarray]:
    rec = out_dir / f"{transport}-{mode}-{rate:g}hz{name}{'-rt' if rt else ''}.mcap"
    res = run_rehearsal(Rehearsal(BENCH_SCENARIO, transport, mode, BENCH_CONTROLLER, str(rec), free_udp_port(),
                                  can_interface="socketcan" if transport == "can" else None,
                                  can_channel="vcan0" if transport == "can" else None,
                                  duration_s=duration, rate_hz=rate, quiet=True, rt=rt, latency_budget=0.10,
                                  **outputs))
    if res["plant"] is None or res["exit_status"]["plant"] != 0:
        outcome = (res["plant"] or {}).get("outcome", "no summary")
        raise RowFailed(f"plant exited {res['exit_status']['plant']}: {outcome}")
    return res, latencies_ns(read_recording(rec))


def run_suite(quick: bool = False, out_dir: str = "out/bench", progress: Any = None) -> dict[str, Any]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rates = (250.0, 1000.0) if quick else RATES_HZ
    duration = 2.0 if quick else 5.0
    from rig_support.process_tuning import RtPlan, rt_permitted

    has_vcan0 = vcan0()
    transports = ["mavlink"] + (["can"] if has_vcan0 else [])
    permitted, why = rt_permitted()
    rt_plan = RtPlan()
    plans = [None, rt_plan] if permitted else [None]
    todo = [(t, r, plan) for t in transports for r in rates for plan in plans]
    steps = len(todo) + 1
    rows, hists = [], {}
    for i, (transport, rate, plan) in enumerate(todo):
        if progress:
            progress(i, steps, f"{transport} {rate:g} Hz{' --rt' if plan else ''}")
        n = int(rate * duration)
        floor_ns = pingpong(n, rate, plan) if transport == "mavlink" else can_pingpong(n, rate)
        floor = floor_ns / 1e3
        floor_p50, floor_p99 = percentiles_us(floor_ns)
        try:
            res, lat = _run(out, transport, "realtime", rate, duration, rt=plan)
        except RowFailed as exc:  # a result, not a crash of the suite
            rows.append({"transport": transport, "mode": "realtime", "rate_hz": rate, "rt": plan is not None,
                         "failed": str(exc), "floor_p50_us": floor_p50, "floor_p99_us": floor_p99})
            continue
        p = res["plant"]
        rows.append({"transport": transport, "mode": "realtime", "rate_hz": rate, "rt": plan is not None,
                     "failed": None, **_budget_columns(res),
                     "lateness_p99_us": p["lateness_p99_us"],
                     "latency_p50_us": p["latency_p50_us"], "latency_p99_us": p["latency_p99_us"],
                     "latency_max_us": p["latency_max_us"], "jitter_p99_us": p["lateness_p99_us"],
                     "deadline_miss_rate": p["deadline_misses"] / max(1, p["steps"]),
                     "on_time_fraction": 1 - p["deadline_misses"] / max(1, p["steps"]),
                     "achieved_rate_hz": p["achieved_rate_hz"], "floor_p50_us": floor_p50,
                     "floor_p99_us": floor_p99,
                     "ratio_to_floor": p["latency_p50_us"] / floor_p50 if floor_p50 else None})
        hists[f"{transport} {rate:g} Hz{' rt' if plan else ''}"] = (lat / 1e3, floor)
    if progress:
        progress(len(todo), steps, "lockstep throughput")
    lockstep = []
    for plan in plans:
        res, _ = _run(out, "mavlink", "lockstep", 1000.0, duration, rt=plan)
        lockstep.append({"transport": "mavlink", "mode": "lockstep", "rate_hz": 1000.0, "rt": plan is not None,
                         "realtime_factor": res["plant"]["realtime_factor"],
                         "latency_p50_us": res["plant"]["latency_p50_us"],
                         "plant_cpu_us_per_step": res["plant"].get("cpu_us_per_step"),
                         "autopilot_cpu_us_per_answer": (res["autopilot"] or {}).get("cpu_us_per_answer")})
    # What the machine itself allows: the share of 1 kHz deadlines a spinning thread misses.
    noise = {"default": machine_noise.measure(None, None)}
    if permitted:
        noise["rt"] = machine_noise.measure(rt_plan.plant_cpu, rt_plan.plant_priority)
    if progress:
        progress(steps, steps + 1, "live view and ground-station stream")
    outputs = output_rows(out, duration)
    if progress:
        progress(steps + 1, steps + 1, "done")
    doc = {"quick": quick, "duration_s": duration, "transports": transports, "realtime": rows, "lockstep": lockstep,
           "machine_noise": noise,
           "outputs": outputs, "rt_permitted": permitted, "rt_note": why, "scenario": BENCH_SCENARIO,
           "controller": BENCH_CONTROLLER,
           "vcan0": has_vcan0,
           "note": "CAN rows appear only where vcan0 exists natively (not in the emulated VM: not figures)"}
    (out / "results.json").write_text(json.dumps(doc, indent=2), encoding="utf-8")
    (out / "report.md").write_text(report_markdown(doc), encoding="utf-8")
    doc["histograms"] = [str(p) for p in _histograms(hists, out)]
    return doc


def output_rows(out: Path, duration: float) -> list[dict[str, Any]]:
    """What the live view (with one subscribed viewer) and the ground-station stream cost the
    loop: 1 kHz MAVLink realtime with recording, beside two runs without (their difference is
    the run-to-run noise the others are judged against)."""
    import socket
    import threading

    from hil.bench.live_viewer import CountingViewer

    rows = []
    for label in ("without (run A)", "live view, 1 viewer", "ground-station stream", "without (run B)"):
        extra: dict[str, str] = {}
        viewer = sink = None
        if label.startswith("live"):
            port = free_tcp_port()
            extra["live"] = f"127.0.0.1:{port}"
            viewer = CountingViewer(f"ws://127.0.0.1:{port}")
            viewer.start()
        elif label.startswith("ground"):
            sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sink.bind(("127.0.0.1", 0))
            sink.settimeout(0.2)
            extra["gcs"] = f"udpout:127.0.0.1:{sink.getsockname()[1]}"
            received = [0]

            def drain(sock: socket.socket = sink, got: list[int] = received) -> None:
                while True:
                    try:
                        sock.recv(4096)
                        got[0] += 1
                    except TimeoutError:
                        continue
                    except OSError:
                        return

            threading.Thread(target=drain, daemon=True).start()
        try:
            res, _ = _run(out, "mavlink", "realtime", 1000.0, duration, f"-{len(rows)}", **extra)
        finally:
            if viewer is not None:
                viewer.stop()
            if sink is not None:
                sink.close()
        p = res["plant"]
        rows.append({"run": label, "latency_p50_us": p["latency_p50_us"], "latency_p99_us": p["latency_p99_us"],
                     "on_time_fraction": 1 - p["deadline_misses"] / max(1, p["steps"]),
                     "viewer_messages": None if viewer is None else viewer.messages,
                     "gcs_datagrams": received[0] if sink is not None else None})
    return rows


def _budget_columns(res: dict[str, Any]) -> dict[str, Any]:
    """The actuation delay's p99 and its share of the tightest channel's delay margin."""
    delay = res.get("loop", {}).get("actuation_delay", {})
    budget = res.get("timing_budget") or {}
    shares = [(c["share"]["p99_us"], ch, c) for ch, c in budget.get("channels", {}).items()
              if c.get("dm_ms") is not None and c["share"].get("p99_us") is not None]
    worst = max(shares, default=None, key=lambda x: x[0])
    return {"actuation_delay_p99_us": delay.get("p99_us"),
            "actuation_p99_share_of_dm": None if worst is None else worst[0],
            "tightest_dm": None if worst is None else {"channel": worst[1], "dm_ms": worst[2]["dm_ms"],
                                                        "point": worst[2]["point"], "share": worst[2]["share"]},
            "timing_budget": budget or None, "budget_flags": budget.get("flags", [])}


def _shares(tight: dict[str, Any]) -> str:
    """p50/p99/max of the actuation delay as shares of the tightest channel's delay margin."""
    s = tight["share"]
    parts = "/".join("-" if s.get(k) is None else f"{100 * s[k]:.1f}" for k in ("p50_us", "p99_us", "max_us"))
    return f"{parts} % of {tight['channel']} {tight['dm_ms']:.1f} ms ({tight['point']})"


def _table_rows(doc: dict[str, Any]) -> list[list[str]]:
    def f(v: float | None, d: int = 0) -> str:
        return "-" if v is None else f"{v:.{d}f}"

    rows = []
    for r in doc["realtime"]:
        head = [r["transport"], f"{r['rate_hz']:g}", "yes" if r["rt"] else "no"]
        if r.get("failed"):
            rows.append([*head, f"FAILED: {r['failed']}"[:60], "", "", "", "", "", f(r["floor_p50_us"]), "", "", ""])
            continue
        rows.append([*head, f(r["latency_p50_us"]), f(r["latency_p99_us"]), f(r["latency_max_us"]),
                     f(r["lateness_p99_us"]), f"{100 * r['on_time_fraction']:.2f} %", f(r["achieved_rate_hz"], 1),
                     f(r["floor_p50_us"]), f(r["ratio_to_floor"], 1), f(r.get("actuation_delay_p99_us")),
                     "-" if r.get("actuation_p99_share_of_dm") is None else _shares(r["tightest_dm"])])
    return rows


HEADERS = ["transport", "rate [Hz]", "rt", "latency p50 [us]", "p99", "max", "lateness p99 [us]", "on time",
           "achieved [Hz]", "floor p50 [us]", "p50 / floor", "actuation p99 [us]",
           "actuation p50/p99/max of the delay margin"]


OUTPUT_HEADERS = ["1 kHz MAVLink, recording", "latency p50 [us]", "p99 [us]", "on time", "viewer msgs",
                  "gcs datagrams"]


def _output_table_rows(doc: dict[str, Any]) -> list[list[str]]:
    return [[r["run"], f"{r['latency_p50_us']:.0f}", f"{r['latency_p99_us']:.0f}",
             f"{100 * r['on_time_fraction']:.2f} %", "-" if r["viewer_messages"] is None else str(r["viewer_messages"]),
             "-" if r["gcs_datagrams"] is None else str(r["gcs_datagrams"])] for r in doc.get("outputs", [])]


def _lockstep_text(doc: dict[str, Any]) -> str:
    def cpu(ls: dict[str, Any]) -> str:
        p, a = ls.get("plant_cpu_us_per_step"), ls.get("autopilot_cpu_us_per_answer")
        # Without --rt both ends poll for each other (docs/rehearsal.md): their polls are in it.
        polls = "" if ls["rt"] else ", polls included"
        return "" if p is None or a is None else f", CPU per period: plant {p:.0f} us + autopilot {a:.0f} us{polls}"

    return "; ".join(f"{ls['realtime_factor']:.1f}x real time{' with --rt' if ls['rt'] else ''} "
                     f"(latency p50 {ls['latency_p50_us']:.0f} us{cpu(ls)})" for ls in doc["lockstep"])


def targets(doc: dict[str, Any]) -> list[str]:
    """Each target of the real-time work against this run: met, or missed by how much."""
    def row(rt: bool) -> dict[str, Any] | None:
        return next((r for r in doc["realtime"] if r["transport"] == "mavlink" and r["rate_hz"] == 1000.0
                     and r["rt"] is rt and not r.get("failed")), None)

    def check(name: str, value: float | None, target: float, higher_is_better: bool, unit: str = "") -> str:
        if value is None:
            return f"  {name}: not measured in this run"
        ok = value >= target if higher_is_better else value <= target
        miss = (target - value) if higher_is_better else (value - target)
        return f"  {name}: {value:.4g}{unit} (target {'>=' if higher_is_better else '<='} {target:g}{unit}) " + \
            ("met" if ok else f"MISSED by {miss:.3g}{unit}")

    def ceiling(rt: bool) -> str:
        n = doc.get("machine_noise", {}).get("rt" if rt else "default")
        if not n:
            return ""
        return (f"; this machine's own ceiling {100 * (1 - n['late_share']):.2f} % (a thread spinning "
                f"{'at the plant priority and CPU' if rt else 'with default scheduling'} is interrupted "
                f"{n['gaps_over_100us_per_s']:.0f} times a second for over 100 us, "
                f"longest {n['longest_gap_us']:.0f} us)")

    out = ["targets at 1 kHz, MAVLink, recording on:"]
    rt, plain = row(True), row(False)
    if rt is not None:
        out += [check("--rt periods on time", 100 * rt["on_time_fraction"], 99.9, True, " %") + ceiling(True),
                check("--rt step lateness p99", rt["lateness_p99_us"], 100.0, False, " us"),
                check("--rt latency p50 / floor", rt["ratio_to_floor"], 3.0, False, "x"),
                check("--rt latency p99", rt["latency_p99_us"], 300.0, False, " us")]
    ls = [x for x in doc["lockstep"] if x["rt"]] or doc["lockstep"]
    out.append(check("lockstep speed" + (" (--rt)" if ls[0]["rt"] else ""), ls[0]["realtime_factor"], 10.0, True,
                     "x real time"))
    if plain is not None:
        out.append(check("without --rt, periods on time", 100 * plain["on_time_fraction"], 99.5, True, " %")
                   + ceiling(False))
    return out


def format_suite(doc: dict[str, Any]) -> str:
    return (f"{doc['scenario']}, {doc['controller']}; real-time settings: {doc['rt_note']}\n"
            + format_table(HEADERS, _table_rows(doc))
            + "".join(f"\nFLAG ({r['transport']} {r['rate_hz']:g} Hz{' --rt' if r['rt'] else ''}): {f}"
                      for r in doc["realtime"] for f in r.get("budget_flags") or [])
            + f"\nlockstep at 1 kHz: {_lockstep_text(doc)}"
            + "\n" + "\n".join(targets(doc))
            + ("" if "can" in doc["transports"] else "\nCAN: skipped (no vcan0 on this machine)")
            + ("\n\nlive outputs (served by the recorder process):\n"
               + format_table(OUTPUT_HEADERS, _output_table_rows(doc)) if doc.get("outputs") else ""))


def report_markdown(doc: dict[str, Any]) -> str:
    lines = ["# hil bench report", "", f"Realtime runs of {doc['duration_s']:g} s, recording on, paper-nominal with "
             "the classical PD (stable at every rate). Floor: raw ping-pong between two Python processes on the same "
             "transport, with the same real-time settings as the row.", "",
             "| " + " | ".join(HEADERS) + " |", "|" + "---|" * len(HEADERS)]
    lines += ["| " + " | ".join(r) + " |" for r in _table_rows(doc)]
    lines += ["", f"Lockstep at 1 kHz: {_lockstep_text(doc)}.", "", *targets(doc), ""]
    if doc.get("outputs"):
        lines += ["Live outputs, same run (the two runs without give the run-to-run noise):", "",
                  "| " + " | ".join(OUTPUT_HEADERS) + " |", "|" + "---|" * len(OUTPUT_HEADERS)]
        lines += ["| " + " | ".join(r) + " |" for r in _output_table_rows(doc)] + [""]
    lines += [
              "Targets: latency p50 within 3x the floor; at 1 kHz at least 99.9 % of periods on time on an idle "
              "machine."]
    return "\n".join(lines) + "\n"


def _histograms(hists: dict[str, tuple[np.ndarray, np.ndarray]], out: Path) -> list[Path]:
    from logs.plotting import PlottingUnavailable, pyplot

    try:
        plt = pyplot()
    except PlottingUnavailable:
        return []
    paths = []
    for name, (lat, floor) in hists.items():
        fig, ax = plt.subplots(figsize=(8, 4))
        hi = max(float(lat.max()) if lat.size else 1.0, float(floor.max()))
        bins = np.logspace(np.log10(max(1.0, min(float(floor.min()), float(lat.min()) if lat.size else 1.0))),
                           np.log10(hi * 1.01), 60)
        ax.hist(floor, bins=bins, alpha=0.6, label=f"floor (p50 {np.median(floor):.0f} us)")
        if lat.size:
            ax.hist(lat, bins=bins, alpha=0.6, label=f"loop (p50 {np.median(lat):.0f} us)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("round trip / loop latency [us]")
        ax.set_ylabel("samples")
        ax.set_title(f"Latency, {name}, realtime with recording")
        ax.grid(True, alpha=0.3)
        ax.legend()
        path = out / f"latency-{name.replace(' ', '-').lower()}.png"
        save_figure(fig, path, dpi=100)
        paths.append(path)
    return paths
