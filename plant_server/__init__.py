"""Plant side of the rig: the vehicle model and (later) the real-time plant server."""
