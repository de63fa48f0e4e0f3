"""The benchmarks run and write their figures; their timings are never asserted."""

from __future__ import annotations

import json

import pytest

from hil.cli import main as hil_main


@pytest.mark.timeout(300)
def test_bench_quick_writes_report_json_and_histograms(tmp_path, capsys):
    assert hil_main(["bench", "--quick", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "latency p50" in out and "lockstep at 1 kHz" in out
    doc = json.loads((tmp_path / "results.json").read_text())
    assert [r["rate_hz"] for r in doc["realtime"] if r["transport"] == "mavlink" and not r["rt"]] == [250.0, 1000.0]
    if doc["rt_permitted"]:  # the same rows again with the real-time settings, in the same run
        assert [r["rate_hz"] for r in doc["realtime"] if r["rt"]] == [250.0, 1000.0]
        assert [ls["rt"] for ls in doc["lockstep"]] == [False, True]
        assert 0 <= doc["machine_noise"]["rt"]["late_share"] <= 1
    for r in doc["realtime"]:
        assert r["failed"] is None, r  # PD on the coupled case is stable at every rate
        assert r["floor_p50_us"] > 0 and r["latency_p50_us"] > 0 and 0 <= r["on_time_fraction"] <= 1
    assert (tmp_path / "report.md").read_text().startswith("# hil bench report")
    assert len(list(tmp_path.glob("latency-*.png"))) == len(doc["realtime"])


@pytest.mark.timeout(120)
def test_bench_codecs_and_sim_print_figures(capsys):
    assert hil_main(["bench", "codecs", "--n", "200"]) == 0
    assert hil_main(["bench", "sim", "--sim-seconds", "0.5", "--no-compile-times"]) == 0
    out = capsys.readouterr().out
    assert "mavlink" in out and "can" in out and "real time" in out and "the whole loop compiled" in out


@pytest.mark.timeout(300)
def test_bench_placement_prints_every_placement(capsys):
    from rig_support.process_tuning import rt_permitted

    assert hil_main(["bench", "placement", "--duration-s", "0.5", "--runs", "1"]) == 0
    out = capsys.readouterr().out
    if rt_permitted()[0]:
        from hil.bench.placement import PLACEMENTS

        rows = [line for line in out.splitlines() if line.startswith(tuple(PLACEMENTS))]
        # One run each, measured or failed (how many fail is a figure the machine's load moves).
        assert len(rows) == len(PLACEMENTS)
        assert all(sum(map(int, row.split()[-2:])) == 1 for row in rows), out
    else:
        assert "not permitted" in out


def test_machine_noise_ceiling_counts_the_deadlines_a_gap_makes_late():
    """Against a brute-force count: deadlines every 1 ms at a random phase, a deadline is late
    when it falls inside a gap more than the 100 us tolerance before the gap ends."""
    import numpy as np

    from hil.bench.machine_noise import summarise

    gaps_ns = [50_000, 150_000, 2_100_000, 999_000]
    got = summarise(gaps_ns, 1.0)["late_share"]
    assert got == pytest.approx((0 + 50e3 + 2.0e6 + 899e3) / 1e6 / 1000)  # closed form: sum(gap - tol) / period
    rng = np.random.default_rng(7)
    counts = []
    for _ in range(4000):
        late = 0
        for g in gaps_ns:
            start = rng.uniform(0, 1e6)  # the gap's start against the deadline grid (ns, modulo the period)
            deadlines = np.arange(0, start + g + 1e6, 1e6)
            late += int(np.sum((deadlines >= start) & (deadlines <= start + g - 100_000)))
        counts.append(late)
    assert np.mean(counts) / 1000 == pytest.approx(got, rel=0.05)


@pytest.mark.timeout(60)
def test_machine_noise_measures_in_a_process_of_its_own():
    from hil.bench.machine_noise import measure

    n = measure(None, None, 0.2)
    assert n is not None and 0.15 < n["seconds"] < 0.5
    assert 0 <= n["late_share"] <= 1 and 0 <= n["lost_share"] <= 1 and n["longest_gap_us"] >= 0


def test_profile_puts_each_loop_sample_in_its_innermost_category():
    from hil.bench.profile import LOOP_MARKERS, PLANT_CATEGORIES, categorise

    run = "<module> (plant_server/cli.py:1);main (plant_server/cli.py:2);PlantServer.run (plant_server/server.py:3)"
    lines = [
        f"{run};PlantServer._lockstep_period (s.py:1);PlantServer._handle_one (s.py:2);Link.recv (l.py:3);"
        "MavlinkLink._read (m.py:4) 7",
        f"{run};PlantServer._lockstep_period (s.py:1);PlantServer._handle_one (s.py:2);Link.recv (l.py:3);"
        "_give_way (l.py:4) 4",  # yielding the core between polls: waiting too
        f"{run};PlantServer._publish (s.py:1);Link.send (l.py:2);Recorder.tap (r.py:3);encode_wire (p.py:4) 3",
        f"{run};PlantServer._publish (s.py:1);Link.send (l.py:2);MavlinkLink._write (m.py:3) 5",
        f"{run};PlantServer._lockstep_period (s.py:1);PlantServer._step (s.py:2);Plant.step (p.py:3) 2",
        f"{run};PlantServer._lockstep_period (s.py:1) 1",
        f"{run};PlantServer.wait_for_autopilot (s.py:1);Link.recv (l.py:2);MavlinkLink._read (m.py:3) 99",  # not loop
        "<module> (x.py:1);import_stuff (y.py:2) 50",  # start-up: not the loop
        "",
    ]
    got = categorise(lines, LOOP_MARKERS["plant"], PLANT_CATEGORIES)
    assert got == {"waiting for the autopilot's answer (polling, yielding, select)": 7 + 4,
                   "recording: wire taps, step record, pipe commit": 3, "sendto of the state": 5,
                   "the vehicle's RK4 step": 2,
                   "the server loop itself (latching, failsafe, step bookkeeping)": 1}


@pytest.mark.timeout(180)
def test_bench_profile_samples_both_processes(capsys):
    code = hil_main(["bench", "profile", "--sim-seconds", "3", "--rate", "500", "--json"])
    out = capsys.readouterr()
    if code != 0 and "ptrace" in out.err:
        pytest.skip("py-spy may not ptrace here")
    assert code == 0, out.err
    doc = json.loads(out.out)
    assert doc["steps"] == 3000
    # Samples never exceed the time each process's loop ran (py-spy keeps to its schedule and
    # never catches up with extra samples). The autopilot's run() starts before the plant's loop
    # and ends after it, so each is held to its own wall time.
    walls = {"plant": doc["wall_us_per_period"], "autopilot": doc["autopilot_wall_us_per_period"]}
    assert walls["autopilot"] >= walls["plant"]
    for process in ("plant", "autopilot"):
        periods = doc["us_per_period"][process]
        assert any(k.startswith("waiting for") for k in periods)
        assert 0 < sum(periods.values()) <= 1.05 * walls[process]
