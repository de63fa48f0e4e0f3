"""A read-only MAVLink stream for ground stations (MAVProxy, QGroundControl, any MAVLink tool).

The vehicle as a MAVLink system: HEARTBEAT (MAV_TYPE_ROCKET) and SYS_STATUS once a second,
ATTITUDE at a display rate (by sim time, so 25 Hz means every 40 ms of the run), and
STATUSTEXT for the run's events (autopilot connected, failsafe engaged and cleared,
stopped). Fed by the recorder process from what it records; anything received on this
link is counted and never applied. A PARAM_REQUEST_LIST gets the empty set (one PARAM_VALUE with
param_count 0), so a ground station that fetches parameters on connecting settles instead of
retrying: the plant has none (the autopilot's are on its own --gcs link).
"""

from __future__ import annotations

import select
import time

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from protocols.messages import Mode

GCS_SYSTEM_ID = 1
GCS_COMPONENT_ID = 191  # MAV_COMP_ID_ONBOARD_COMPUTER range: not the loop's component 1
_STATUS = {Mode.INIT: mavlink2.MAV_STATE_BOOT, Mode.WAITING: mavlink2.MAV_STATE_STANDBY,
           Mode.RUNNING: mavlink2.MAV_STATE_ACTIVE, Mode.FAILSAFE: mavlink2.MAV_STATE_CRITICAL,
           Mode.STOPPED: mavlink2.MAV_STATE_POWEROFF}
_TEXTS = {  # event kind -> (severity, text)
    "autopilot_connected": (mavlink2.MAV_SEVERITY_INFO, "autopilot connected"),
    "failsafe_engaged": (mavlink2.MAV_SEVERITY_CRITICAL, "failsafe engaged"),
    "failsafe_cleared": (mavlink2.MAV_SEVERITY_NOTICE, "failsafe cleared"),
    "run_end": (mavlink2.MAV_SEVERITY_INFO, "stopped"),
    "model_domain_error": (mavlink2.MAV_SEVERITY_EMERGENCY, "model diverged"),
}


class GcsStream:
    def __init__(self, url: str, rate_hz: float = 25.0) -> None:
        if not rate_hz > 0:
            raise ValueError(f"--gcs-rate-hz must be positive, got {rate_hz!r}")
        try:
            self.conn = mavutil.mavlink_connection(url, source_system=GCS_SYSTEM_ID,
                                                   source_component=GCS_COMPONENT_ID, autoreconnect=False)
        except Exception as exc:  # pymavlink raises a zoo of types for bad URLs
            raise ValueError(f"cannot open the ground-station link {url!r}: {exc}") from exc
        self.url = url
        self._mav = mavlink2.MAVLink(None, srcSystem=GCS_SYSTEM_ID, srcComponent=GCS_COMPONENT_ID)
        self._parser = mavlink2.MAVLink(None)
        self._parser.robust_parsing = True
        self.period_us = round(1e6 / rate_hz)
        self._next_attitude_us = 0
        self._next_beat = 0.0
        self.mode = Mode.WAITING
        self.failsafe = False
        self.sent = 0
        self.received_bytes = 0
        self.received_messages = 0

    def _send(self, msg: mavlink2.MAVLink_message) -> None:
        self.conn.write(msg.pack(self._mav))
        self._mav.seq = (self._mav.seq + 1) % 256
        self.sent += 1

    def on_state(self, sim_time_us: int, phi: float, psi: float, theta: float, wx: float, wy: float,
                 wz: float) -> None:
        if sim_time_us >= self._next_attitude_us:
            self._next_attitude_us = (sim_time_us // self.period_us + 1) * self.period_us
            # ATTITUDE: roll, pitch, yaw and rollspeed (w_x), pitchspeed (w_z), yawspeed (w_y).
            self._send(mavlink2.MAVLink_attitude_message((sim_time_us // 1000) & 0xFFFFFFFF, phi, theta, psi,
                                                         wx, wz, wy))
        if self.mode is not Mode.RUNNING and not self.failsafe:
            self.mode = Mode.RUNNING

    def on_event(self, kind: str, detail: str = "") -> None:
        if kind == "failsafe_engaged":
            self.failsafe = True
        elif kind == "failsafe_cleared":
            self.failsafe = False
        elif kind == "run_end":
            self.mode = Mode.STOPPED
        text = _TEXTS.get(kind)
        if text is not None:
            message = f"{text[1]}: {detail}" if detail else text[1]
            self._send(mavlink2.MAVLink_statustext_message(text[0], message[:50].encode(), 0, 0))
            if kind in ("failsafe_engaged", "failsafe_cleared", "run_end"):
                self._next_beat = 0.0  # say the new state at once

    def poll(self) -> None:
        """Heartbeat and status when due; drain (and count) whatever came in."""
        now = time.monotonic()
        if now >= self._next_beat:
            self._next_beat = now + 1.0
            mode = Mode.FAILSAFE if self.failsafe and self.mode is Mode.RUNNING else self.mode
            self._send(mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_ROCKET, mavlink2.MAV_AUTOPILOT_INVALID, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                int(mode), _STATUS[mode], 3))
            self._send(mavlink2.MAVLink_sys_status_message(0, 0, 0, 0, 0, -1, -1, 0, 0, 0, 0, 0, 0))
        fd = self.conn.fd
        while fd is not None and select.select([fd], [], [], 0)[0]:
            data = self.conn.recv(65535)
            if not data:
                break
            self.received_bytes += len(data)
            for m in self._parser.parse_buffer(bytes(data)) or []:
                if m is None:
                    continue
                self.received_messages += 1
                if m.get_type() == "PARAM_REQUEST_LIST" and m.target_system in (0, GCS_SYSTEM_ID) \
                        and m.target_component in (0, GCS_COMPONENT_ID):
                    # No parameters: index 65535 is the protocol's "none".
                    self._send(mavlink2.MAVLink_param_value_message(b"", 0.0, mavlink2.MAV_PARAM_TYPE_REAL32, 0,
                                                                    65535))

    def counters(self) -> dict[str, int]:
        return {"sent": self.sent, "received_messages": self.received_messages,
                "received_bytes": self.received_bytes}

    def close(self) -> None:
        self.conn.close()
