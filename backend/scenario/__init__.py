"""Scenarios of spec/metrics.md run in simulated time, their metrics, telemetry and figure."""
