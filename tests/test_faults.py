"""Fault injection: the fault paths themselves, and the campaign of real two-process runs."""

from __future__ import annotations

import itertools
import random

import pytest

from hil.robustness.faults import run_campaign
from protocols.faults import Fault, FaultPath, FaultSpecError, paths_for

MS = 1_000_000


def path(*specs: str, seed: int = 1) -> FaultPath:
    return FaultPath([Fault.parse(s) for s in specs], random.Random(seed))


def feed(p: FaultPath, n: int, period_ns: int = MS) -> list[tuple[int, bytes]]:
    out = []
    for k in range(n):
        now = k * period_ns
        p.push(k.to_bytes(4, "big"), now)
        out += [(now, u) for u in p.due(now)]
    out += [(10**15, u) for u in p.due(10**15)]
    return out


def test_parse_and_errors():
    assert Fault.parse("rx:delay=2ms+-500us") == Fault("rx", "delay", delay_s=0.002, jitter_s=0.0005)
    assert Fault.parse("tx:stall=0.5@1.5s") == Fault("tx", "stall", stall_s=0.5, stall_after_s=1.5)
    for bad in ("rx:drop=1.5", "up:drop=0.1", "rx:melt=0.1", "rx:delay=fast", "rx:drop"):
        with pytest.raises(FaultSpecError):
            Fault.parse(bad)


def test_drop_rate_and_repeatability():
    out = feed(path("rx:drop=0.2"), 5000)
    assert 900 < 5000 - len(out) < 1100  # binomial(5000, 0.2): 1000 +- 4.5 sigma
    assert out == feed(path("rx:drop=0.2"), 5000)  # seeded: the same units lost


def test_delay_and_jitter():
    out = feed(path("rx:delay=3ms"), 100)
    assert all(t == int.from_bytes(u, "big") * MS + 3 * MS for t, u in out[:-3])
    p = path("rx:delay=3ms+-1ms")
    for k in range(200):
        p.push(k.to_bytes(4, "big"), 0)
    dues = sorted(t for t, _, _ in p._held)
    assert dues[0] >= 2 * MS and dues[-1] <= 4 * MS and dues[-1] - dues[0] > MS


def test_duplicate_reorder_corrupt():
    dup = feed(path("rx:duplicate=0.1"), 2000)
    assert 150 < len(dup) - 2000 < 250
    seq = [int.from_bytes(u, "big") for _, u in feed(path("rx:reorder=0.1"), 2000)]
    assert sorted(seq) == list(range(2000)) and seq != list(range(2000))  # nothing lost, order changed
    swaps = sum(1 for a, b in itertools.pairwise(seq) if b < a)
    assert 100 < swaps < 260
    p = path("rx:corrupt=1.0")
    p.push(bytes(16), 0)
    [unit] = p.due(0)
    assert bin(int.from_bytes(unit, "big")).count("1") == 1  # exactly one bit flipped


def test_stall_window():
    out = feed(path("rx:stall=0.1@0.2"), 500)  # 1 ms units: silent from 200 ms to 300 ms
    got = {int.from_bytes(u, "big") for _, u in out}
    assert got == set(range(0, 200)) | set(range(300, 500))


def test_paths_split_by_direction():
    paths = paths_for(["rx:drop=0.1", "tx:delay=1ms", "rx:corrupt=0.01"], seed=3)
    assert set(paths) == {"rx", "tx"} and len(paths["rx"].faults) == 2


@pytest.fixture(scope="module")
def campaign():
    return {row["fault"]: row for row in run_campaign(quick=False)}


@pytest.mark.timeout(600)
def test_every_fault_is_detected_counted_and_nothing_is_lost(campaign):
    assert len(campaign) == 13
    for name, row in campaign.items():
        assert row["lost_in_recording"] == 0, name
        assert row["recording_complete"], name
        if row["process"] == "kill-autopilot":
            # The run completes; whether more than half of it was flown in failsafe (exit 4)
            # depends on how long the restarted autopilot takes to start, which load moves (it
            # did under a busy process on each core). Its recovery is asserted below.
            assert row["plant_status"] in (0, 4), name
        elif row["process"] != "kill-plant":
            assert row["plant_status"] == 0, name
        if name != "none (baseline)":
            assert row["detected_by"], f"{name} went unnoticed"
    base = campaign["none (baseline)"]
    # Without a fault nothing fires, unless this 2-core machine itself stalled a process for
    # longer than the watchdog's window (5 periods at 250 Hz = 20 ms), which the run shows: as a
    # late answer, a late step, or a silence on the command path (an autopilot that wakes from a
    # stall answers only the newest state, so its latencies stay short).
    stalled = max(base["latency_max_us"] or 0, base["step_lateness_max_us"] or 0,
                  base["command_silence_max_us"] or 0) >= 5 * 4000
    assert base["detected_by"] == {} or (stalled and set(base["detected_by"]) <= {
        "watchdog_stale", "failsafe_engaged", "unanswered states"}), base


@pytest.mark.timeout(600)
def test_detection_mechanisms(campaign):
    def by(name):
        return campaign[name]["detected_by"]

    assert any(k.startswith("wire lost") for k in by("command path: drop 5 %"))
    assert by("state path: drop 5 %").get("unanswered states", 0) > 0
    # On a signed link (the default) a repeated packet repeats its signature timestamp: a replay.
    dup = by("command path: duplicate 5 %")
    assert dup.get("rejected duplicate", 0) + dup.get("rejected replay", 0) > 0
    reorder = by("command path: reorder 5 %")
    assert reorder.get("rejected out_of_order", 0) + reorder.get("rejected replay", 0) > 0
    assert by("command path: corrupt 5 %").get("rejected bad_crc", 0) > 0
    for name in ("command path: stall 0.5 s", "state path: stall 0.5 s", "autopilot killed, restarted"):
        assert by(name).get("failsafe_engaged", 0) >= 1, name


@pytest.mark.timeout(600)
def test_failsafe_within_the_bound_and_recovery(campaign):
    stale_after = 5
    for name in ("command path: stall 0.5 s", "state path: stall 0.5 s", "autopilot killed, restarted"):
        row = campaign[name]  # whole in each message: a row that fails says how it went
        assert row["failsafe_engaged_after_periods"] <= stale_after + 1, row
        assert row["recovered"] is True, row
        # Recovery is on the next step (4 ms); a quarter second only a defect (recovering on a
        # later watchdog cycle, or never) or an extreme stall of this 2-core machine exceeds.
        assert row["recovered_after_s"] is not None and row["recovered_after_s"] < 0.25, row
    restarted = campaign["autopilot killed, restarted"]["restarted_autopilot"]
    assert restarted["status"] == 0 and restarted["answered"] > 0, restarted


@pytest.mark.timeout(600)
def test_command_path_delay_shows_up_in_review_latency_as_itself(campaign):
    """A delay of D means no answer is heard sooner than D after its state: a floor no load can
    move. How far above it the median lands is the machine's (hil faults prints it)."""
    for name, delay_us in (("command path: delay 2 ms", 2000.0), ("autopilot: delay its answers 3 ms", 3000.0)):
        row = campaign[name]
        assert row["latency_min_us"] >= delay_us, (name, row["latency_min_us"])
        print(f"\n{name}: latency min {row['latency_min_us']:.0f} us, p50 {row['latency_p50_us']:.0f} us "
              f"(baseline p50 {campaign['none (baseline)']['latency_p50_us']:.0f} us)")


def test_a_case_that_cannot_run_is_said_and_the_campaign_goes_on(monkeypatch, tmp_path):
    """A plant that exits at start (a fault spec it refuses) costs its row, not the campaign's
    rows after it, and the campaign is not clean."""
    import hil.robustness.faults as faults

    bad = [faults.FaultCase("melting", ("rx:melt=0.1",)), faults.FaultCase("killed before it starts",
                                                                          ("rx:drop=2",), process="kill-plant")]
    monkeypatch.setattr(faults, "cases", lambda quick: bad)
    rows = faults.run_campaign(out_dir=str(tmp_path))
    assert [r["fault"] for r in rows] == ["melting", "killed before it starts"]
    for r in rows:
        assert "RuntimeError" in r["error"] and "exited (2)" in r["error"], r
    assert faults.not_clean(rows) == ["melting", "killed before it starts"]
    assert faults.format_campaign(rows).count("NOT RUN") == 2
