"""Busy processes beside a benchmark: the load a shared machine puts on the rig.

Each hog is a Python busy loop at default scheduling, unpinned, as any other user's job would
be; they stop when the benchmark does (also when it raises). `tools/cpu-hog` does the same
around any command, for `make test` under load.
"""

from __future__ import annotations

import subprocess
import sys
from types import TracebackType

BUSY_LOOP = "while True: pass"


class CpuHog:
    """`with CpuHog(n):` runs n busy processes for the block's duration."""

    def __init__(self, n: int) -> None:
        if n < 0:
            raise ValueError(f"a hog count must be >= 0, got {n}")
        self.n = n
        self._procs: list[subprocess.Popen[bytes]] = []

    def __enter__(self) -> CpuHog:
        self._procs = [subprocess.Popen([sys.executable, "-c", BUSY_LOOP], stdin=subprocess.DEVNULL,
                                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                       for _ in range(self.n)]
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        for p in self._procs:
            p.kill()
        for p in self._procs:
            p.wait(10)
        self._procs = []

    def describe(self) -> str:
        return "idle machine" if not self.n else f"{self.n} busy process{'es' if self.n != 1 else ''} beside it"
