"""The live view: the recording's decoded topics served over the Foxglove WebSocket protocol.

Runs in the recorder process, which already receives every record, so the loop pays
nothing for it. The same topics, JSON Schemas and log times as the MCAP (raw wire units
stay in the file only). foxglove-sdk (`pip install -e '.[live]'`) queues per client and
drops a slow viewer's oldest messages (its `message_backlog_size`), so no viewer can slow
the recorder; viewers come and go at any time. It never receives: the server advertises
no client-publish capability, so nothing a viewer sends reaches the loop.
"""

from __future__ import annotations

from typing import Any

from logs.schemas import schema_bytes
from logs.topics import EVENT_TOPIC, STEP_TOPIC, decoded_topic

DEFAULT_HOST, DEFAULT_PORT = "127.0.0.1", 8765
BACKLOG_MESSAGES = 4096  # per client, then the oldest is dropped


class LiveUnavailable(RuntimeError):
    pass


def parse_endpoint(text: str) -> tuple[str, int]:
    """'[HOST:]PORT' as given to --live."""
    host, sep, port = text.rpartition(":")
    if not port.isdigit() or not 0 <= int(port) < 65536:
        raise ValueError(f"--live wants [HOST:]PORT, got {text!r}")
    return (host if sep and host else DEFAULT_HOST), int(port)


class LiveView:
    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, name: str = "launch-hil") -> None:
        try:
            import foxglove
        except ImportError:
            raise LiveUnavailable("the live view needs foxglove-sdk: pip install -e '.[live]'") from None
        self._foxglove = foxglove
        self.context = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context,
                                                message_backlog_size=BACKLOG_MESSAGES)
        except Exception as exc:  # the SDK raises its own types for a busy port
            raise LiveUnavailable(f"cannot serve the live view on {host}:{port}: {exc}") from None
        self.host, self.port = host, self.server.port
        self._channels: dict[str, Any] = {}
        self.published = 0
        # Advertised from the start, so a viewer that connects before the run sees all of it.
        from logs.schemas import EVENT_SCHEMA, MESSAGE_SCHEMAS, STEP_SCHEMA

        for direction, name in (("tx", "VehicleState"), ("rx", "SwingCommand"), ("tx", "Guidance"),
                                ("rx", "Heartbeat")):
            topic = decoded_topic(direction, name)
            self._channel(topic, name, MESSAGE_SCHEMAS[name])
        self._channel(EVENT_TOPIC, "Event", EVENT_SCHEMA)
        self._channel(STEP_TOPIC, "PlantStep", STEP_SCHEMA)

    def _channel(self, topic: str, schema_name: str, schema: dict[str, Any]) -> Any:
        channel = self._channels.get(topic)
        if channel is None:
            fg = self._foxglove
            channel = self._channels[topic] = fg.Channel(
                topic, schema=fg.Schema(name=schema_name, encoding="jsonschema", data=schema_bytes(schema)),
                message_encoding="json", context=self.context)
        return channel

    def publish(self, topic: str, schema_name: str, schema: dict[str, Any], data: bytes, log_time_ns: int) -> None:
        self._channel(topic, schema_name, schema).log(data, log_time=log_time_ns)
        self.published += 1

    def close(self) -> None:
        self.server.stop()
