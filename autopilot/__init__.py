"""The autopilot: classical PD and fuzzy PD attitude controllers, deployable on its own.

Nothing here imports `plant_server`: the autopilot talks to the plant only through
`protocols`, so it can be replaced by a flight computer on a real bus.
"""
