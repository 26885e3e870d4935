"""Benchmarks that run on the Pi with the core install and print figures.

- `loop`   `tailctl bench loop`: the daemon's deadline loop, CPU and UDP → valve latency
- `ppc`    `tailctl bench ppc`: streaming PPC per tick against the paper's 100-sample window
"""
