"""Wake-up lateness of the two ways to run a 50 Hz tick: asyncio timers vs a thread.

The evidence behind `tailctl.daemon.DeadlineLoop`: run with
``.venv/bin/python tests/bench/wakeup.py --seconds 10`` on a quiet machine; prints one JSON
object with p50/p99/max lateness in µs for

* ``asyncio``: ``await asyncio.sleep(deadline - now)`` on absolute deadlines;
* ``thread_sleep``: a thread with ``time.sleep`` to the absolute deadline;
* ``thread_spin``: the same, sleeping to 300 µs before the deadline and spinning the rest
  (what the daemon does).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import threading
import time

import numpy as np


def _figures(late_s: list[float]) -> dict[str, float]:
    lat = np.asarray(late_s[5:]) * 1e6
    return {
        "p50_us": round(float(np.percentile(lat, 50)), 1),
        "p99_us": round(float(np.percentile(lat, 99)), 1),
        "max_us": round(float(lat.max()), 1),
    }


async def _asyncio(n: int, period: float) -> list[float]:
    late = []
    deadline = time.monotonic() + period
    for _ in range(n):
        await asyncio.sleep(max(0.0, deadline - time.monotonic()))
        late.append(time.monotonic() - deadline)
        deadline += period
    return late


def _thread(n: int, period: float, spin_s: float) -> list[float]:
    late: list[float] = []

    def run() -> None:
        deadline = time.monotonic() + period
        for _ in range(n):
            wait = deadline - spin_s - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            while time.monotonic() < deadline:
                pass
            late.append(time.monotonic() - deadline)
            deadline += period

    t = threading.Thread(target=run)
    t.start()
    t.join()
    return late


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--rate", type=float, default=50.0)
    args = parser.parse_args()
    period = 1.0 / args.rate
    n = int(args.seconds * args.rate)
    out = {
        "rate_hz": args.rate,
        "ticks": n,
        "asyncio": _figures(asyncio.run(_asyncio(n, period))),
        "thread_sleep": _figures(_thread(n, period, 0.0)),
        "thread_spin": _figures(_thread(n, period, 300e-6)),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
