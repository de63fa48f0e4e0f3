"""Stability margins: analysis, the report and timing budget, the rig and measured checks."""
