"""The latency floor: a raw UDP ping-pong between two Python processes on 127.0.0.1.

No MAVLink, no recording, no control law: what any Python loop over loopback UDP
pays on this machine. The rig's loop latency is reported against it.
"""

from __future__ import annotations

import socket
import struct
import subprocess
import sys
import time
from collections.abc import Callable

import numpy as np

from rig_support.process_tuning import RtPlan, hold_cpu_latency, release_cpu_latency, tune_process

PAYLOAD = struct.Struct("<Q52x")  # 60 bytes, the size of a HIL_STATE_QUATERNION packet


def echo(port: int, count: int) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", port))
        s.settimeout(30)
        print("ready", flush=True)
        for _ in range(count):
            data, addr = s.recvfrom(2048)
            s.sendto(data, addr)


def pingpong(count: int = 5000, rate_hz: float = 1000.0, rt: RtPlan | None = None) -> np.ndarray:
    """Round-trip times (ns) of `count` pings paced at `rate_hz`; with `rt`, the two ends get
    the plant's and the autopilot's settings (priority, CPU)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    tuning = [] if rt is None else [str(rt.autopilot_priority),
                                    str(-1 if rt.autopilot_cpu is None else rt.autopilot_cpu)]
    child = subprocess.Popen([sys.executable, "-m", "hil.bench.udp_pingpong", str(port), str(count), *tuning],
                             stdout=subprocess.PIPE, text=True)
    restore = _tune_self(rt)
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "ready"
        rtt = np.empty(count, dtype=np.int64)
        period = round(1e9 / rate_hz)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(5)
            next_t = time.monotonic_ns()
            for i in range(count):
                t0 = time.monotonic_ns()
                s.sendto(PAYLOAD.pack(i), ("127.0.0.1", port))
                s.recvfrom(2048)
                rtt[i] = time.monotonic_ns() - t0
                next_t += period
                while time.monotonic_ns() < next_t:
                    time.sleep(max(0.0, (next_t - time.monotonic_ns()) / 1e9 - 100e-6))
        child.wait(10)
        return rtt
    finally:
        restore()
        if child.poll() is None:
            child.kill()
            child.wait()


def _tune_self(rt: RtPlan | None) -> Callable[[], None]:
    """Give this (the bench's) process the plant's settings for the ping-pong, undone after."""
    import os

    if rt is None:
        return lambda: None
    policy, param, cpus = os.sched_getscheduler(0), os.sched_getparam(0), os.sched_getaffinity(0)
    tune_process(rt.plant_priority, rt.plant_cpu, False)
    if rt.cpu_latency_us is not None:
        hold_cpu_latency(rt.cpu_latency_us)  # as the plant holds it for a run

    def undo() -> None:
        release_cpu_latency()
        try:
            os.sched_setscheduler(0, policy, param)
            os.sched_setaffinity(0, cpus)
        except OSError:
            pass

    return undo


if __name__ == "__main__":
    if len(sys.argv) > 3:  # the echo end takes the autopilot's settings
        cpu = int(sys.argv[4])
        tune_process(int(sys.argv[3]), None if cpu < 0 else cpu, True)
    echo(int(sys.argv[1]), int(sys.argv[2]))
