"""Benchmarks: scripts that print figures (``python -m zoo.benchmark.<name>``)."""
