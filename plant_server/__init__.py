"""Plant side of the rig: the vehicle model, the plant core and the real-time plant server."""
