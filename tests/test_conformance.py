"""`hil conformance`: the Python autopilot passes every clause of the wire contract; an
autopilot broken on purpose fails the clause it breaks (tests/data/broken_autopilot.py)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
AUTOPILOT = f"{sys.executable} -m autopilot.cli --quiet"
BROKEN = f"{sys.executable} {REPO / 'tests' / 'data' / 'broken_autopilot.py'}"
pytestmark = pytest.mark.timeout(180)


def conformance(command: str, port: int) -> tuple[int, dict]:
    p = subprocess.run([sys.executable, "-m", "hil.cli", "conformance", "--autopilot", command, "--port", str(port),
                        "--json"], cwd=REPO, capture_output=True, text=True, timeout=150)
    assert p.returncode in (0, 1), p.stderr
    return p.returncode, json.loads(p.stdout)


def test_the_python_autopilot_passes_every_clause(free_udp_port):
    status, doc = conformance(AUTOPILOT, free_udp_port)
    assert len(doc["clauses"]) == 10
    # The answers' timing is a figure load can move (a busy machine can hold a median answer past
    # a period): that alone may fail; every other clause must pass.
    failed = [c for c in doc["clauses"] if not c["passed"]]
    assert all(c["clause"].startswith("answers every state once") and "; " not in
               c["detail"].split("the median answer takes longer than a period")[0] for c in failed), doc
    assert status == (1 if failed else 0)


@pytest.mark.parametrize(("kind", "clause"), [
    ("answers-twice", "answers every state once"),
    ("no-clip", "honours the announced full scale"),
    ("guidance-at-once", "follows a guidance change"),
    ("binds-to-anyone", "binds to its plant only"),
    ("accepts-duplicates", "survives lost, duplicated and reordered states"),
    ("never-follows-a-restart", "follows a plant restart"),
    ("keep-running", "stops on the plant's STOPPED"),
    ("no-heartbeat", "heartbeats as an autopilot"),
    ("answers-junk", "malformed and foreign packets move no command"),
    ("never-signs", "with a key, signs what it sends"),
    ("allow-unsigned", "with a key, signs what it sends and refuses unsigned input"),
])
def test_a_broken_autopilot_fails_the_clause_it_breaks(free_udp_port, kind, clause):
    from hil.rig.conformance import run_conformance

    command = f"{AUTOPILOT} --{kind}" if kind in ("keep-running", "allow-unsigned") else f"{BROKEN} {kind} --quiet"
    # In process, with 100 states in the every-state clause and the signing clause's second process
    # only where signing is what is broken: the same clauses, a third of the time.
    doc = run_conformance(command, free_udp_port, lockstep_states=100,
                          signing_clause=clause.startswith("with a key")).as_dict()
    assert not doc["passed"]
    failed = [c["clause"] for c in doc["clauses"] if not c["passed"]]
    assert any(name.startswith(clause) for name in failed), doc


def test_an_autopilot_that_does_not_start_is_one_line_and_exit_2(free_udp_port):
    p = subprocess.run([sys.executable, "-m", "hil.cli", "conformance", "--autopilot", "/nonexistent/ap",
                        "--port", str(free_udp_port)], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "does not start" in p.stderr
