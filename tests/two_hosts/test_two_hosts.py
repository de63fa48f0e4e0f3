"""Two hosts with a real network between them: tc netem on the autopilot's egress, CAN over a
vxcan pair. These need sch_netem and vxcan, which the VM's stock kernel has (`make test-vcan`
runs them there: tools/vcan-vm); elsewhere they skip with the reason. The VM emulates its CPU:
functional checks with generous margins, never timing figures.
"""

from __future__ import annotations

import pytest

from hil.rig.two_hosts import missing_features, run_two_hosts
from logs.loop_metrics import latencies_ns
from logs.recording import read_recording

_missing = missing_features()
pytestmark = [pytest.mark.skipif(bool(_missing), reason=f"this kernel lacks {', '.join(_missing)}: "
                                                        "`make test-vcan` runs these in the VM"),
              pytest.mark.timeout(900)]

# 8 % loss: the realtime run sends some 78 packets through netem (75 commands, 3 heartbeats),
# and at 5 % one run in 55 would lose none of them (0.95^78); at 8 %, one in 670.
DELAY_MS, JITTER_MS, LOSS_PCT = 20.0, 1.0, 8
NETEM = f"delay {DELAY_MS:g}ms {JITTER_MS:g}ms loss {LOSS_PCT}%"
# A lost command must not hold each lockstep step for the default second.
FAST_TIMEOUT = ("--command-timeout-s", "0.2")
# Realtime in the emulated CPU: a watchdog of a second (25 periods at 25 Hz), not 200 ms. A
# fresh-clone run of d0b5923 flew 44 of the base run's 75 steps in failsafe (plant exit 4) with a
# busy host beside its one CPU; what these runs check (netem's floors, the counters, the rogue
# refused) needs answers, not answers within five periods.
EMULATED_WATCHDOG = ("--stale-after-periods", "25")


def _run(tmp_path, name, **kw):
    res = run_two_hosts(out=str(tmp_path / f"{name}.mcap"), **kw)
    # The plant exits non-zero on a warning of its own (its summary's), which the run's may lack;
    # a plant stopped at the run's time limit has no summary at all.
    assert res["exit_status"]["plant"] == 0, (res["exit_status"], res.get("warnings"),
                                              (res.get("plant") or {}).get("warnings"))
    return res


def test_netem_one_way_shows_in_latency_actuation_delay_and_wire_counters(tmp_path):
    # The rogue in both runs, so they carry the same load; a slow rate, so answers never queue.
    kw = dict(transport="mavlink", mode="realtime", duration_s=3.0, rate_hz=25.0, plant_args=EMULATED_WATCHDOG)
    base = _run(tmp_path, "base", **kw)
    lossy = _run(tmp_path, "netem", netem=NETEM, **kw)
    b, n = base["loop"], lossy["loop"]
    # One way only (the commands): no answer comes back sooner than netem holds it, and none acts
    # sooner. Floors, not medians across two runs: the emulated CPU moves a median by 10 ms
    # between runs, netem never lets a packet through early.
    lossy_run = read_recording(lossy["recording"])
    floor_ms = DELAY_MS - JITTER_MS
    assert latencies_ns(lossy_run).min() / 1e6 >= floor_ms
    delays_ms = lossy_run.actuations["delay_ns"] / 1e6
    acted_ms = delays_ms[delays_ms >= 0]  # (negative: the failsafe's)
    assert acted_ms.size and acted_ms.min() >= floor_ms, acted_ms.min()
    # Without netem the fastest answer beats that floor, so the floor is netem's doing.
    assert latencies_ns(read_recording(base["recording"])).min() / 1e6 < floor_ms
    # Loss: netem dropped packets, the plant saw the gaps in the autopilot's MAVLink sequence.
    dropped = lossy["two_hosts"]["netem_counters"]["dropped"]
    assert dropped > 0
    # (a reordered packet shows as a gap, then as out of order)
    wire_lost = sum(w["lost"] for w in n["wire"].values())
    reordered = sum(w["out_of_order"] for w in n["wire"].values())
    assert 0 < wire_lost <= dropped + reordered
    assert b["states_answered"] == b["states_sent"]
    # The rogue in the third host is refused as before.
    assert lossy["plant"]["link"]["rejected"].get("unsigned", 0) > 0


def test_lockstep_across_netem_answers_every_state_but_what_it_lost(tmp_path):
    res = _run(tmp_path, "lockstep", transport="mavlink", mode="lockstep", duration_s=0.3, netem=NETEM,
               plant_args=FAST_TIMEOUT)
    loop = res["loop"]
    unanswered = loop["states_sent"] - loop["states_answered"]
    # (+ 1: with the failsafe engaged the plant waits only about twice the last latency for an
    # answer, so the last state's answer can still be in netem's queue when the run ends.)
    # Whole, so a failure says where the answers went (netem drops the autopilot's egress only).
    said = {"unanswered": unanswered, "netem": res["two_hosts"]["netem_counters"],
            "autopilot_answered": res["autopilot"].get("answered"), "states_sent": loop["states_sent"],
            "late": res["plant"]["late_commands_by_reason"], "failsafe_steps": res["plant"]["failsafe_steps"],
            "command_timeouts": res["plant"]["command_timeouts"], "rejected": res["plant"]["link"]["rejected"]}
    assert 0 <= unanswered <= res["two_hosts"]["netem_counters"]["dropped"] + 1, said
    # Each state whose answer was lost was flown in failsafe (so may one whose answer came late),
    # but for the final state (t = duration): it is published and never flown, so an answer to it
    # lost or still in netem's queue leaves it unanswered without a step (a CI run saw 24 >= 25).
    assert res["plant"]["failsafe_steps"] >= unanswered - 1


def test_can_over_a_vxcan_pair_closes_the_loop(tmp_path):
    res = _run(tmp_path, "can", transport="can", mode="lockstep", duration_s=0.3)
    assert res["loop"]["states_answered"] == res["loop"]["states_sent"] == 301
    assert res["plant"]["link"]["rejected"] == {} and res["autopilot"]["link"]["rejected"] == {}
