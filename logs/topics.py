"""Every MCAP topic of a recording, named once (docs/recording.md says what each carries)."""

from __future__ import annotations

STEP_TOPIC = "/plant/step"  # what the plant applied each period
EVENT_TOPIC = "/events"  # rejections, watchdog, failsafe, deadline misses, run_end
TRUE_STATE_TOPIC = "/plant/true_state"  # with a sensor model: the true state beside the measured one sent
INJECTION_TOPIC = "/plant/injection"  # hil margins --measure: the multisine added to each command
def raw_topic(direction: str) -> str:
    """Wire units as they crossed the wire, by direction ("tx" or "rx")."""
    return f"/raw/{direction}"


RAW_TX_TOPIC, RAW_RX_TOPIC = raw_topic("tx"), raw_topic("rx")


def decoded_topic(direction: str, message_type: str) -> str:
    """The decoded view of a message type, e.g. /tx/VehicleState."""
    return f"/{direction}/{message_type}"


STATE_TX_TOPIC = decoded_topic("tx", "VehicleState")
COMMAND_RX_TOPIC = decoded_topic("rx", "SwingCommand")
