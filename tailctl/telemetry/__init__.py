"""Telemetry: structured logs through a background writer, the UDP telemetry stream, the
crash-safe recorder (MCAP or format-1 NPZ), and the Foxglove live view; `channels` is the
one table of topics the live view and MCAP recordings share."""
