"""Small helpers every process of the rig shares that are neither model nor wire contract."""
