"""A minimal Foxglove WebSocket viewer for the benches: connects (retrying until the run's
server is up), subscribes to one topic and counts what arrives, as a real viewer would load
the server."""

from __future__ import annotations

import json
import threading
import time

from logs.topics import STATE_TX_TOPIC

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


class CountingViewer(threading.Thread):
    def __init__(self, url: str, topic: str = STATE_TX_TOPIC, connect_within_s: float = 60.0) -> None:
        super().__init__(daemon=True)
        self.url, self.topic, self.connect_within_s = url, topic, connect_within_s
        self.messages = 0
        self.connected = threading.Event()
        self._halt = threading.Event()

    def run(self) -> None:
        from websockets.sync.client import connect

        deadline = time.monotonic() + self.connect_within_s
        while not self._halt.is_set() and time.monotonic() < deadline:
            try:
                with connect(self.url, subprotocols=SUBPROTOCOLS, open_timeout=2) as ws:
                    self.connected.set()
                    for frame in ws:
                        if isinstance(frame, str):
                            doc = json.loads(frame)
                            if doc.get("op") == "advertise":
                                ids = [c["id"] for c in doc["channels"] if c["topic"] == self.topic]
                                if ids:
                                    ws.send(json.dumps({"op": "subscribe",
                                                        "subscriptions": [{"id": 1, "channelId": ids[0]}]}))
                        else:
                            self.messages += 1
                        if self._halt.is_set():
                            return
                return
            except OSError:
                time.sleep(0.1)  # the server is not up yet
            except Exception:
                return  # closed by the server at the end of the run

    def stop(self) -> None:
        self._halt.set()
        self.join(10)
