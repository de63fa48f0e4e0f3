"""Real-time settings of the rig's processes: SCHED_FIFO priority, CPU placement, frozen GC,
and the kernel's CPU latency QoS.

Shared by the plant server, the autopilot, the recorder and the benches' floor, each of
which applies its own settings at start and says what took effect. `--rt` (hil rehearse,
hil bench) gives the plant the highest priority, the autopilot the next and the recorder the
lowest, and places them as measured best on this 2-core machine (`hil bench placement`;
docs/realtime.md): the plant alone on one core, the autopilot and the recorder on the other. The
plant's core is the busy one (it integrates, spins the last 200 us of each period, and takes the
most work per period); a recorder below it there was starved whenever the plant needed most of
its core (a slow machine), and its records then piled up in the plant (issue 31). The
plant also holds the CPU latency QoS at 0 us for the run, so an idle CPU polls instead of
halting and a wake-up (a datagram, a deadline) is not delayed by the way back out of idle.
"""

from __future__ import annotations

import gc
import os
import struct
from dataclasses import dataclass


@dataclass(frozen=True)
class RtPlan:
    """Priorities (SCHED_FIFO, 1-99) and CPUs of each process of a run."""

    plant_priority: int = 50
    autopilot_priority: int = 40
    recorder_priority: int = 30
    plant_cpu: int | None = 1
    autopilot_cpu: int | None = 0
    recorder_cpu: int | None = 0  # the autopilot's core: it has the slack (see the docstring)
    cpu_latency_us: int | None = 0

    def describe(self) -> str:
        def cpu(n: int | None) -> str:
            return "unpinned" if n is None else f"CPU {n}"

        qos = "" if self.cpu_latency_us is None else f"; CPU latency QoS {self.cpu_latency_us} us"
        return (f"SCHED_FIFO plant {self.plant_priority} > autopilot {self.autopilot_priority} > recorder "
                f"{self.recorder_priority}; plant {cpu(self.plant_cpu)}, autopilot {cpu(self.autopilot_cpu)}, "
                f"recorder {cpu(self.recorder_cpu)}; garbage collector frozen{qos}")

    def plant_args(self) -> list[str]:
        return ["--sched-fifo", str(self.plant_priority), "--freeze-gc",
                *(["--cpu-latency-us", str(self.cpu_latency_us)] if self.cpu_latency_us is not None else []),
                *(["--cpu", str(self.plant_cpu)] if self.plant_cpu is not None else []),
                "--recorder-sched-fifo", str(self.recorder_priority),
                *(["--recorder-cpu", str(self.recorder_cpu)] if self.recorder_cpu is not None else [])]

    def autopilot_args(self) -> list[str]:
        return ["--sched-fifo", str(self.autopilot_priority), "--freeze-gc",
                *(["--cpu", str(self.autopilot_cpu)] if self.autopilot_cpu is not None else [])]


def spin_s(requested_us: int | None, realtime: bool, default_s: float) -> float:
    """How long a lockstep process polls its link before blocking (protocols/link.py): as asked,
    else `default_s`, or none when it runs under a real-time policy (`running_realtime()`). A
    real-time process that polls yields its core to nothing of lower priority, so the recorder
    sharing it (RtPlan) would wait out every run; and --rt's CPU latency QoS already spares the
    wake-up (idle CPUs poll). Measured under --rt, lockstep at 1 kHz: 4.1-5.7x as shipped; both
    ends polling 6.6-6.9x, with the recorder's backlog 2.5-3.2 MiB after 10 s and growing."""
    if requested_us is not None:
        return requested_us / 1e6
    return 0.0 if realtime else default_s


def polling_note(spin_s: float, what: str) -> str:
    """The line a lockstep process prints about its polling (every run says how it waited)."""
    if spin_s > 0.0:
        return f"lockstep: polls {spin_s * 1e6:.0f} us for {what} before it blocks"
    return f"lockstep: blocks at once for {what}" + (" (a real-time policy: see --spin-us)" if running_realtime()
                                                     else "")


def running_realtime() -> bool:
    """Whether this process runs under a real-time policy (SCHED_FIFO or SCHED_RR): what was
    granted, not what was asked for."""
    try:
        return os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR)
    except (OSError, AttributeError):
        return False


def rt_permitted() -> tuple[bool, str]:
    """Whether this process may use SCHED_FIFO (tried, then undone), and why not."""
    if not hasattr(os, "sched_setscheduler"):
        return False, "no sched_setscheduler on this platform"
    try:
        before = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, before[0], before[1])
        return True, "SCHED_FIFO permitted"
    except OSError as exc:
        return False, f"SCHED_FIFO not permitted ({exc.strerror}: needs root, CAP_SYS_NICE or an rtprio limit)"


def tune_process(realtime_priority: int | None, cpu: int | None, freeze_gc: bool) -> list[str]:
    """Optional real-time settings; returns one line per setting saying what happened."""
    notes = []
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            notes.append(f"pinned to CPU {cpu}")
        except (OSError, AttributeError) as exc:
            notes.append(f"could not pin to CPU {cpu}: {exc}")
    if realtime_priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(realtime_priority))
            notes.append(f"SCHED_FIFO priority {realtime_priority}")
        except (OSError, AttributeError) as exc:
            notes.append(f"SCHED_FIFO not permitted ({exc}); running SCHED_OTHER "
                         "(needs root or CAP_SYS_NICE / an rtprio limit)")
    if freeze_gc:
        gc.collect()
        gc.freeze()
        gc.disable()
        notes.append("garbage collector frozen and disabled for the run")
    return notes


CPU_LATENCY_QOS = "/dev/cpu_dma_latency"
_held_qos: list[int] = []  # the open requests: the kernel drops one when its descriptor closes


def hold_cpu_latency(max_us: int, path: str = CPU_LATENCY_QOS) -> str:
    """Ask the kernel to keep every CPU's wake-up latency under max_us for as long as this
    process lives (PM QoS: the request lasts while the file stays open); says what happened."""
    try:
        fd = os.open(path, os.O_WRONLY)
    except OSError as exc:
        return f"CPU latency QoS not held ({path}: {exc.strerror}; needs root)"
    try:
        os.write(fd, struct.pack("i", max_us))
    except OSError as exc:
        os.close(fd)
        return f"CPU latency QoS not held ({path}: {exc.strerror})"
    _held_qos.append(fd)
    return f"CPU latency QoS held at {max_us} us (idle CPUs poll) for the run"


def release_cpu_latency() -> None:
    """Drop every CPU latency request this process holds."""
    while _held_qos:
        os.close(_held_qos.pop())
