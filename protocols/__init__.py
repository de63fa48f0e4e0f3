"""The contract between plant and autopilot: typed messages, MAVLink mapping, CAN database."""
