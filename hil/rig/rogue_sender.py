"""A rogue MAVLink node for the two-host rehearsal: `python -m hil.rig.rogue_sender HOST PORT SECONDS`.

It heartbeats as system 77 (an autopilot's MAV_TYPE, unsigned) at the plant's address and sprays
full-ish deflection commands for states it guesses, as any other program on the network could.
The plant must count every one of them and apply none. Prints how many it sent.
"""

from __future__ import annotations

import signal
import sys
import threading
import time

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

ROGUE_SYSTEM_ID = 77


def spray(host: str, port: int, seconds: float, rate_hz: float = 200.0,
          stop: threading.Event | None = None) -> int:
    conn = mavutil.mavlink_connection(f"udpout:{host}:{port}", source_system=ROGUE_SYSTEM_ID, source_component=1)
    conn.mav = mavlink2.MAVLink(conn, srcSystem=ROGUE_SYSTEM_ID, srcComponent=1)
    sent, k = 0, 0
    end = time.monotonic() + seconds
    next_beat = 0.0
    try:
        while time.monotonic() < end and not (stop is not None and stop.is_set()):
            now = time.monotonic()
            if now >= next_beat:
                conn.mav.heartbeat_send(mavlink2.MAV_TYPE_GENERIC, mavlink2.MAV_AUTOPILOT_GENERIC, 0, 0,
                                        mavlink2.MAV_STATE_ACTIVE)
                next_beat = now + 0.1
            conn.mav.hil_actuator_controls_send(k * 1000, [0.9, -0.9, 0.9] + [0.0] * 13, 0, 0)
            sent += 1
            k += 1
            time.sleep(1.0 / rate_hz)
    except OSError as exc:  # an unreachable plant: say so, the count stands
        print(f"rogue: {exc}", file=sys.stderr)
    finally:
        conn.close()
    return sent


if __name__ == "__main__":
    host, port, seconds = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
    stopped = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stopped.set())  # stop, then say how many were sent
    print(spray(host, port, seconds, stop=stopped), flush=True)
