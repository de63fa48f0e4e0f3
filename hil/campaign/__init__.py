"""Dispersion campaigns: spec, engine (local and Ray), report, cases, re-flights through the rig, CLI."""
