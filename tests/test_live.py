"""Live views of a run: the Foxglove WebSocket view (checked with an independent client
speaking the protocol over the `websockets` library) and the read-only MAVLink
ground-station stream (checked with a plain pymavlink listener)."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from pymavlink import mavutil
from websockets.sync.client import connect

from hil.rig.processes import free_tcp_port, free_udp_port, wait_until_ready
from logs.recording import read_recording

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(120)
# The published spec names v1 "foxglove.websocket.v1"; foxglove-sdk 0.30 serves the same messages as
# "foxglove.sdk.v1" (what the Foxglove app offers too). Offer both, as a client should.
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01



def start_plant(procs, tmp_path, port, *args):
    ready = tmp_path / "ready"
    p = subprocess.Popen([sys.executable, "-m", "plant_server.cli", "--mavlink", f"udpin:127.0.0.1:{port}",
                          "--record", str(tmp_path / "run.mcap"), "--summary-json", str(tmp_path / "plant.json"),
                          "--ready-file", str(ready), "--quiet", *args], cwd=REPO, stderr=subprocess.PIPE, text=True)
    procs.append(p)
    assert wait_until_ready(p, ready, 60), p.stderr.read() if p.poll() is not None else "no ready file"
    return p


def start_autopilot(procs, port, *args):
    p = subprocess.Popen([sys.executable, "-m", "autopilot.cli", "--mavlink", f"udpout:127.0.0.1:{port}", "--quiet",
                          "--max-runtime-s", "60", *args], cwd=REPO)
    procs.append(p)
    return p


class Viewer(threading.Thread):
    """A Foxglove WebSocket client written against the protocol spec, not the SDK."""

    def __init__(self, url: str, topic: str) -> None:
        super().__init__(daemon=True)
        self.url = url
        self.ws = None
        self.topic = topic
        self.server_info: dict | None = None
        self.channels: dict[int, dict] = {}
        self.messages: list[tuple[int, dict]] = []  # (log time, document)
        self.subscribed = threading.Event()
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            with connect(self.url, subprotocols=SUBPROTOCOLS, open_timeout=10) as ws:
                self.ws = ws
                self._read(ws)
        except Exception as exc:  # connection closed by the server at the end of the run, or a failure
            if "close" not in type(exc).__name__.lower():
                self.error = exc

    def _read(self, ws) -> None:
        for frame in ws:
            if isinstance(frame, str):
                doc = json.loads(frame)
                if doc["op"] == "serverInfo":
                    self.server_info = doc
                elif doc["op"] == "advertise":
                    for ch in doc["channels"]:
                        self.channels[ch["id"]] = ch
                        if ch["topic"] == self.topic and not self.subscribed.is_set():
                            ws.send(json.dumps({"op": "subscribe",
                                                     "subscriptions": [{"id": 7, "channelId": ch["id"]}]}))
                            self.subscribed.set()
            elif frame[0] == MESSAGE_DATA:
                sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
                assert sub_id == 7
                self.messages.append((log_time, json.loads(frame[13:])))

    def close(self) -> None:
        if self.ws is not None:
            self.ws.close()
        self.join(10)


def test_foxglove_live_view_streams_the_recorded_states(procs, tmp_path, free_udp_port):
    ws_port = free_tcp_port()
    start_plant(procs, tmp_path, free_udp_port, "--mode", "lockstep", "--duration-s", "1.5",
                "--live", f"127.0.0.1:{ws_port}")
    viewer = Viewer(f"ws://127.0.0.1:{ws_port}", "/tx/VehicleState")
    viewer.start()
    assert viewer.subscribed.wait(30)  # the rig's topics are advertised before the run starts
    ap = start_autopilot(procs, free_udp_port)
    assert procs[0].wait(60) == 0 and ap.wait(30) == 0
    viewer.close()
    assert viewer.error is None, viewer.error
    assert viewer.server_info is not None and viewer.server_info["op"] == "serverInfo"
    assert "clientPublish" not in viewer.server_info.get("capabilities", [])  # viewers cannot send to the rig
    run = read_recording(tmp_path / "run.mcap")
    by_topic = {ch["topic"]: ch for ch in viewer.channels.values()}
    for topic in ("/tx/VehicleState", "/rx/SwingCommand", "/plant/step", "/events"):
        assert topic in by_topic, sorted(by_topic)
        assert by_topic[topic]["encoding"] == "json" and by_topic[topic]["schemaEncoding"] == "jsonschema"
    schema = json.loads(by_topic["/tx/VehicleState"]["schema"])
    assert viewer.messages, "no message frames"
    recorded = dict(zip(run.states["seq"].tolist(), zip(run.states["theta_rad"].tolist(),
                                                       run.states["tx_ns"].tolist())))
    for log_time, doc in viewer.messages:
        jsonschema.validate(doc, schema)
        theta, tx_ns = recorded[doc["seq"]]
        assert doc["theta_rad"] == theta and log_time == tx_ns  # sample for sample, with the recording's times
    # Subscribed before the loop closed: the whole run came through.
    assert len(viewer.messages) == len(run.states["seq"])


def test_live_view_on_a_busy_port_is_a_clear_error(procs, tmp_path, free_udp_port):
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        p = subprocess.run([sys.executable, "-m", "plant_server.cli", "--mavlink", f"udpin:127.0.0.1:{free_udp_port}",
                            "--record", str(tmp_path / "x.mcap"), "--live", f"127.0.0.1:{port}"],
                           cwd=REPO, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "live view" in p.stderr and "Traceback" not in p.stderr


def test_ground_station_stream_attitude_statustext_and_nothing_applied(procs, tmp_path, free_udp_port):
    gcs_port = free_udp_port_other(free_udp_port)
    listener = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", dialect="common")
    try:
        plant = start_plant(procs, tmp_path, free_udp_port, "--mode", "realtime", "--rate-hz", "250",
                            "--duration-s", "3", "--gcs", f"udpout:127.0.0.1:{gcs_port}",
                            "--fault", "tx:stall=0.4s@1s")
        ap = start_autopilot(procs, free_udp_port, "--summary-json", str(tmp_path / "ap.json"))
        attitude, texts, heartbeats, sent_command = [], [], [], False
        deadline = time.monotonic() + 60
        while plant.poll() is None and time.monotonic() < deadline:
            m = listener.recv_match(blocking=True, timeout=0.2)
            if m is None:
                continue
            kind = m.get_type()
            if kind == "ATTITUDE":
                attitude.append(m)
            elif kind == "STATUSTEXT":
                texts.append(m.text)
            elif kind == "HEARTBEAT":
                heartbeats.append(m)
                if not sent_command:  # a ground station trying to command the vehicle on this link
                    listener.mav.hil_actuator_controls_send(0, [1.0] * 16, 0, 0)
                    sent_command = True
        assert plant.wait(30) == 0 and ap.wait(30) == 0
        while (m := listener.recv_match(blocking=True, timeout=0.5)) is not None:  # what was still in flight
            if m.get_type() == "STATUSTEXT":
                texts.append(m.text)
    finally:
        listener.close()
    assert heartbeats and all(h.type == mavutil.mavlink.MAV_TYPE_ROCKET for h in heartbeats)
    times = np.array([a.time_boot_ms for a in attitude])
    assert len(times) > 50 and np.all(np.diff(times) % 40 == 0)  # 25 Hz of sim time (minus the stall)
    assert np.median(np.diff(times)) == 40
    run = read_recording(tmp_path / "run.mcap")
    # The stream's times are the wire's, counted from the first state sent (the countdown's).
    n = run.countdown.periods if run.countdown is not None else 0
    parts = [run.countdown.states] if run.countdown is not None else []
    by_ms = {(seq + n) * 4: theta for part in [*parts, run.states]  # 250 Hz: 4 ms a period
             for seq, theta in zip(part["seq"].tolist(), part["theta_rad"].tolist())}
    for a in attitude:
        assert a.pitch == pytest.approx(by_ms[a.time_boot_ms], abs=1e-6)  # float32 on the wire
    assert any("failsafe engaged" in t for t in texts) and any("failsafe cleared" in t for t in texts), texts
    assert any("autopilot connected" in t for t in texts)
    gcs = run.metadata["gcs"]
    assert int(gcs["received_messages"]) >= 1  # counted ...
    # ... and never reached the loop: every unit the plant's link received is one the autopilot sent.
    plant_link = json.loads((tmp_path / "plant.json").read_text())["link"]
    ap_link = json.loads((tmp_path / "ap.json").read_text())["link"]
    assert sent_command and plant_link["rx_units"] == ap_link["tx_units"]
    assert plant_link["rejected"] == {}


def free_udp_port_other(taken: int) -> int:
    while (port := free_udp_port()) == taken:
        pass
    return port
