"""Telemetry: structured logs through a background writer, the UDP telemetry stream, and the
crash-safe recorder."""
