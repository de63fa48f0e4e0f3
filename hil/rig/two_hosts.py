"""`hil two-hosts`: the two-process rehearsal with the plant and the autopilot on two network stacks.

Four network namespaces stand in for a bench: the plant's host, the flight computer, a third
host for a rogue sender, all three joined by veth links to a bridge in the fourth (the LAN
switch). MAVLink runs between their own addresses (never loopback): the autopilot is given the
plant's address, the plant obeys only the autopilot's host (any source port, so a restarted
autopilot re-binds), and the link is signed with a key handed to both as a file. CAN runs over a
vxcan pair, one end in each host, instead of a shared vcan0. `--netem` impairs the autopilot's
egress only (tc netem: delay, jitter, loss), one way, as a real network would.

All namespaces share the kernel's CLOCK_MONOTONIC, so latency is exact here; on two real
machines it is still measured on the plant's clock alone (a state's send time to the receive
time of its answer), which needs no clock sync (docs/two-hosts.md).

Needs root and a kernel with veth, bridge, vxcan and sch_netem: `tools/two-hosts` runs this
command in the project's VM (tools/vcan-vm) where the kernel lacks them.
"""

from __future__ import annotations

import contextlib
import os
import re
import secrets
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from hil.rig.processes import python_module, start, stop
from hil.rig.rehearse import Rehearsal, run_rehearsal
from protocols.peer_binding import parse_address

ADDRESS = {"plant": "10.77.0.1", "autopilot": "10.77.0.2", "rogue": "10.77.0.3"}
PORT = 14560
HOSTS = ("plant", "autopilot", "rogue")
ROUTE = "run it in the project's VM: tools/two-hosts ARGS (or a kernel with veth, bridge, vxcan, sch_netem)"


class LanError(RuntimeError):
    """The emulated LAN could not be built (not root, or the kernel lacks a feature)."""


def missing_features() -> list[str]:
    """Which of the LAN's kernel features this machine lacks (all of them without root)."""
    if os.geteuid() != 0:
        return ["root"]
    probe = f"hilprobe{os.getpid()}"
    if subprocess.run(["ip", "netns", "add", probe], capture_output=True, timeout=30).returncode != 0:
        return ["netns"]
    tries = {"bridge": ["ip", "-n", probe, "link", "add", "b0", "type", "bridge"],
             "veth": ["ip", "-n", probe, "link", "add", "v0", "type", "veth", "peer", "name", "v1"],
             "vxcan": ["ip", "-n", probe, "link", "add", "x0", "type", "vxcan", "peer", "name", "x1"],
             "sch_netem": ["ip", "netns", "exec", probe, "tc", "qdisc", "add", "dev", "lo", "root", "netem",
                           "delay", "1ms"]}
    try:
        return [name for name, argv in tries.items()
                if subprocess.run(argv, capture_output=True, timeout=30).returncode != 0]
    finally:
        subprocess.run(["ip", "netns", "del", probe], capture_output=True, timeout=30)


def _run(argv: list[str], what: str) -> str:
    try:
        done = subprocess.run(argv, capture_output=True, text=True, timeout=30)
    except FileNotFoundError:
        raise LanError(f"{argv[0]} not found (apt-get install iproute2)") from None
    if done.returncode != 0:
        raise LanError(f"{what}: {done.stderr.strip() or done.stdout.strip()}")
    return done.stdout


def _ip(ns: str | None, *args: str, what: str) -> str:
    return _run(["ip", *(["-n", ns] if ns else []), *args], what)


@contextlib.contextmanager
def emulated_lan(netem: str | None = None, can: bool = False) -> Iterator[dict[str, str]]:
    """The namespaces (by role, and "lan" for the switch); all removed on the way out."""
    if os.geteuid() != 0:
        raise LanError("network namespaces need root")
    names = {role: f"hil{os.getpid()}-{role}" for role in ("lan", *HOSTS)}
    made: list[str] = []
    try:
        for ns in names.values():
            _ip(None, "netns", "add", ns, what=f"ip netns add {ns}")
            made.append(ns)
        lan = names["lan"]
        _ip(lan, "link", "add", "br0", "type", "bridge", what=f"a bridge (kernel module bridge); {ROUTE}")
        _ip(lan, "link", "set", "br0", "up", what="bridge up")
        for role in HOSTS:
            ns = names[role]
            _ip(lan, "link", "add", f"p-{role}", "type", "veth", "peer", "name", "eth0", "netns", ns,
                what=f"a veth pair (kernel module veth); {ROUTE}")
            _ip(lan, "link", "set", f"p-{role}", "master", "br0", "up", what="bridge port")
            _ip(ns, "link", "set", "lo", "up", what="loopback up")
            _ip(ns, "addr", "add", f"{ADDRESS[role]}/24", "dev", "eth0", what="address")
            _ip(ns, "link", "set", "eth0", "up", what="eth0 up")
        if can:
            _ip(names["plant"], "link", "add", "vxcan0", "type", "vxcan", "peer", "name", "vxcan0", "netns",
                names["autopilot"], what=f"a vxcan pair (kernel module vxcan); {ROUTE}")
            for role in ("plant", "autopilot"):
                _ip(names[role], "link", "set", "vxcan0", "up", what="vxcan0 up")
        if netem:
            _run(["ip", "netns", "exec", names["autopilot"], "tc", "qdisc", "add", "dev", "eth0", "root", "netem",
                  *netem.split()], f"tc netem {netem} (kernel module sch_netem; {ROUTE})")
        yield names
    finally:
        for ns in reversed(made):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)


def netem_counters(ns: str) -> dict[str, int]:
    """What the autopilot's egress qdisc passed and dropped (tc -s)."""
    out = _run(["ip", "netns", "exec", ns, "tc", "-s", "qdisc", "show", "dev", "eth0"], "tc -s qdisc")
    m = re.search(r"Sent (\d+) bytes (\d+) pkt \(dropped (\d+)", out)
    return {} if m is None else {"bytes": int(m[1]), "packets": int(m[2]), "dropped": int(m[3])}


def run_two_hosts(transport: str = "mavlink", mode: str = "lockstep", scenario: str = "paper-nominal",
                  controller: str = "pd", duration_s: float | None = None, rate_hz: float | None = None,
                  netem: str | None = None, rogue: bool = True, out: str | None = None,
                  autopilot_address: str | None = None, plant_address: str | None = None,
                  plant_args: tuple[str, ...] = ()) -> dict[str, Any]:
    """One rehearsal across the emulated LAN. autopilot_address / plant_address override what the
    plant obeys and where the autopilot sends (a wrong one shows what the operator then sees);
    a malformed one, or one given with CAN, is a ValueError before anything is built."""
    if transport != "mavlink" and (autopilot_address is not None or plant_address is not None):
        raise ValueError("--autopilot-address and --plant-address are MAVLink's; CAN has no addresses")
    for address in (autopilot_address, plant_address):
        if address is not None:
            parse_address(address)
    with emulated_lan(netem, can=transport == "can") as ns, tempfile.TemporaryDirectory(prefix="hil-2h-") as tmp:
        key_file = None
        if transport == "mavlink":
            key_file = Path(tmp) / "mavlink.key"  # as an operator would copy it to the flight computer
            key_file.touch(mode=0o600)
            key_file.write_text(secrets.token_hex(32) + "\n", encoding="ascii")
            plant_args = ("--autopilot-address", autopilot_address or ADDRESS["autopilot"], *plant_args)
        sprayer = None
        if rogue and transport == "mavlink":
            sprayer = start(["ip", "netns", "exec", ns["rogue"],
                             *python_module("hil.rig.rogue_sender", [ADDRESS["plant"], str(PORT), "3600"])],
                            stdout=subprocess.PIPE, text=True)
        r = Rehearsal(scenario, transport, mode, controller, out, PORT, can_interface="socketcan" if transport == "can"
                      else None, can_channel="vxcan0" if transport == "can" else None, duration_s=duration_s,
                      rate_hz=rate_hz, quiet=True, signing=False,
                      plant_wrapper=("ip", "netns", "exec", ns["plant"]),
                      autopilot_wrapper=("ip", "netns", "exec", ns["autopilot"]),
                      plant_host=ADDRESS["plant"], autopilot_sends_to=plant_address, plant_args=plant_args,
                      signing_key_file=None if key_file is None else str(key_file))
        try:
            results = run_rehearsal(r)
        finally:
            rogue_sent = None
            if sprayer is not None:
                stop(sprayer)
                with contextlib.suppress(ValueError, IndexError):
                    rogue_sent = int((sprayer.stdout.read() if sprayer.stdout else "").split()[0])
        results["two_hosts"] = {
            "addresses": dict(ADDRESS), "port": PORT if transport == "mavlink" else None,
            "can": "vxcan0 pair" if transport == "can" else None, "netem": netem,
            "netem_counters": netem_counters(ns["autopilot"]) if netem else None,
            "rogue_sent": rogue_sent, "signing_key": "file, mode 600" if key_file else None,
        }
        return results


def format_two_hosts(res: dict[str, Any]) -> str:
    t = res["two_hosts"]
    lines = [f"two hosts: plant {t['addresses']['plant']}, autopilot {t['addresses']['autopilot']}, "
             f"rogue {t['addresses']['rogue']} (network namespaces joined by a bridge); "
             + (f"MAVLink UDP {t['port']}, signed with a key file" if t["port"] else f"CAN over a {t['can']}")]
    if t["netem"]:
        c = t["netem_counters"] or {}
        lines.append(f"netem on the autopilot's egress: {t['netem']}; passed {c.get('packets', '?')} packets, "
                     f"dropped {c.get('dropped', '?')}")
    if t["rogue_sent"] is not None:
        rejected = (res.get("plant") or {}).get("link", {}).get("rejected", {})
        lines.append(f"rogue sent {t['rogue_sent']} packets; the plant rejected {sum(rejected.values())} "
                     f"({', '.join(f'{k} {v}' for k, v in sorted(rejected.items())) or 'none'})")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit("use: hil two-hosts --help")
