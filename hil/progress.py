"""One progress bar for the operator's long commands (benches, campaigns), drawn by tqdm."""

from __future__ import annotations

import sys

from tqdm import tqdm


class ProgressBar:
    """A `progress(i, n, label)` callback: i of n done, now working on `label`."""

    def __init__(self, unit: str = "run") -> None:
        self.unit = unit
        self._bar: tqdm | None = None

    def __call__(self, i: int, n: int, label: str) -> None:
        if self._bar is None:
            self._bar = tqdm(total=n, file=sys.stderr, unit=self.unit, dynamic_ncols=True)
        self._bar.set_description_str(label[:40])
        self._bar.update(i - self._bar.n)
        if i >= n:
            self._bar.close()
            self._bar = None
