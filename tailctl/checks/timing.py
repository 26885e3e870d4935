"""Timing and latency on the rig's own buses: the daemon's loop bench plus transfer times.

The loop bench is the one `tailctl bench loop` runs (the real daemon, a local UDP sender of
PRESSURE set-points and a telemetry subscriber), here on the rig the check was given.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from tailctl.bench.loop import bench_loop
from tailctl.checks.bench import Bench
from tailctl.checks.report import CheckResult
from tailctl.hal.rig import Hardware
from tailctl.telemetry import logs

FAST_I2C_HZ = 400_000
TRANSFERS = 200
MAX_LATENESS_FRACTION = 0.10
MAX_WORK_FRACTION = 0.25
MAX_UDP_TICKS = 1.5


def i2c_clock_hz(bus: int, root: Path = Path("/sys/bus/i2c/devices")) -> int | None:
    """The adapter's clock from the device tree (big-endian u32), None where there is none."""
    try:
        raw = (root / f"i2c-{bus}" / "of_node" / "clock-frequency").read_bytes()
    except OSError:
        return None
    return int.from_bytes(raw[:4], "big") if len(raw) >= 4 else None


def _median_us(action: Callable[[], object], n: int = TRANSFERS) -> float:
    times = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        action()
        times[i] = time.perf_counter() - t0
    return round(float(np.median(times)) * 1e6, 1)


def _loop(bench: Bench, seconds: float, hw: Hardware) -> dict[str, Any]:
    """The daemon's loop bench on ``hw`` (which it closes), its log kept to warnings."""
    logs.configure("warning", "console")
    try:
        return bench_loop(bench.cfg, seconds, bench.cfg.control.rate_hz, hardware=hw)
    finally:
        logs.flush()


def run_timing(bench: Bench, seconds: float) -> CheckResult:
    cfg = bench.cfg
    result = CheckResult("timing", passed=True, summary="")
    period_us = 1e6 / cfg.control.rate_hz
    hw = bench.open()
    try:
        expander = hw.expanders[cfg.valves.inflate_address]
        # Rewriting the latched word moves no valve but costs a full transaction.
        result.figures["i2c_write_us"] = _median_us(lambda: expander.write_word(expander.shadow))
        result.figures["spi_frame_us"] = _median_us(hw.adc.read_codes)
        result.figures["sensor_read_us"] = _median_us(hw.read)
    except BaseException:
        hw.close()
        raise
    loop = _loop(bench, seconds, hw)
    result.figures.update(
        {
            k: loop[k]
            for k in (
                "lateness_p50_us",
                "lateness_p99_us",
                "lateness_max_us",
                "overruns",
                "cpu_pct",
                "ticks",
            )
        }
    )
    clock = i2c_clock_hz(cfg.i2c.bus)
    result.figures["i2c_clock_hz"] = clock
    if clock is None:
        result.notes.append(f"I²C clock of i2c-{cfg.i2c.bus} not readable from the device tree")
    elif clock < FAST_I2C_HZ:
        result.notes.append(
            f"WARNING: I²C runs at {clock / 1000:g} kHz; set dtparam=i2c_arm_baudrate=400000 "
            "in config.txt (each expander write takes ~4× longer at 100 kHz)"
        )
    work_us = result.figures["sensor_read_us"] + 2 * result.figures["i2c_write_us"]
    if loop["overruns"]:
        result.problems.append(f"{loop['overruns']} tick overruns in {seconds:g} s")
    if loop["lateness_p99_us"] > MAX_LATENESS_FRACTION * period_us:
        result.problems.append(
            f"tick lateness p99 {loop['lateness_p99_us']:.0f} µs is over "
            f"{MAX_LATENESS_FRACTION:.0%} of the {period_us:.0f} µs period"
        )
    if work_us > MAX_WORK_FRACTION * period_us:
        result.problems.append(
            f"bus work per tick ≈{work_us:.0f} µs (read + 2 expander writes) is over "
            f"{MAX_WORK_FRACTION:.0%} of the period"
        )
    result.passed = not result.problems
    result.summary = (
        f"lateness p99 {loop['lateness_p99_us']:.0f} µs, max {loop['lateness_max_us']:.0f} µs, "
        f"CPU {loop['cpu_pct']:.1f} %, I²C write {result.figures['i2c_write_us']:.0f} µs"
    )
    return result


def run_latency(bench: Bench, seconds: float) -> CheckResult:
    cfg = bench.cfg
    result = CheckResult("latency", passed=True, summary="")
    loop = _loop(bench, seconds, bench.open())
    p50, p99 = loop["udp_to_valve_p50_us"], loop["udp_to_valve_p99_us"]
    period_us = 1e6 / cfg.control.rate_hz
    result.figures.update(
        udp_to_valve_p50_us=p50,
        udp_to_valve_p99_us=p99,
        datagrams=loop["datagrams"],
        period_us=period_us,
    )
    if p99 is None:
        result.problems.append("no datagram reached the valves")
    elif p99 > MAX_UDP_TICKS * period_us:
        result.problems.append(
            f"UDP → valve p99 {p99 / 1000:.1f} ms is over {MAX_UDP_TICKS:g} ticks "
            f"({MAX_UDP_TICKS * period_us / 1000:.0f} ms)"
        )
    result.passed = not result.problems
    result.summary = (
        "no data"
        if p99 is None
        else f"UDP → valve write p50 {p50 / 1000:.2f} ms, p99 {p99 / 1000:.2f} ms "
        f"(a datagram waits for the next tick: ≤ {period_us / 1000:.0f} ms)"
    )
    return result
