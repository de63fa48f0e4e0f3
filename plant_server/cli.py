"""`plant-server`: the real-time plant process (the two-process rehearsal is issue #4)."""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    print("plant-server: the networked plant server is not implemented yet; "
          "run the offline loop with `hil simulate`", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
