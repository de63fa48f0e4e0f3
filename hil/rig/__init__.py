"""The two-process rig: launching the processes, rehearsals (one host or two), the bus logger, review."""
