"""Per-tick latency of the full PPC: streaming (this runtime) against the paper's window method.

Streaming: one step of each net per tick with the recurrent state carried (`FusedChain`, one
``run()``; the separate-session chain is timed too, to show what fusion buys). Window: what
the paper's Raspberry Pi did (§V.B) — every tick the last 100 targets go through IK, FK and
P-comp from a zero state (the full-sequence graphs ``<name>.seq.onnx``) and the last sample
is the set-point. Both run interleaved tick by tick in the same process, so machine load
hits them alike; the garbage collector is off while timing, as on the daemon's tick path.
"""

from __future__ import annotations

import gc
import time
from pathlib import Path

import numpy as np

from tailctl.ppc import trajectories
from tailctl.ppc.chain import FusedChain, SeparateChain
from tailctl.ppc.models import LoadedNet, load_net

WINDOW = 100


class WindowPPC:
    """The paper's method: re-run a window of targets through the three nets every tick."""

    def __init__(self, ik: LoadedNet, fk: LoadedNet, pcomp: LoadedNet, lo: float, hi: float):
        self._nets = (ik, fk, pcomp)
        self._zeros = [
            {name: np.zeros(n.state_shape, np.float32) for name in n.state_inputs}
            for n in self._nets
        ]
        self._lo, self._hi = lo, hi

    def step(self, window: np.ndarray) -> np.ndarray:
        """Set-points for the last tick of ``window`` (n, 2) targets."""
        x = np.asarray(window, np.float32)[None]
        (ik, fk, pcomp), (zi, zf, zp) = self._nets, self._zeros
        (p_md,) = ik.session.run(["y"], {"x": x, **zi})
        (t_md,) = fk.session.run(["y"], {"x": p_md, **zf})
        (dp,) = pcomp.session.run(["y"], {"x": x - t_md, **zp})
        return np.clip(p_md[0, -1] + dp[0, -1], self._lo, self._hi).astype(np.float64)


def _summary(ns: list[int]) -> tuple[float, float]:
    us = np.asarray(ns, dtype=float) / 1e3
    return float(np.median(us)), float(np.percentile(us, 99))


def bench(directory: str | Path, ticks: int = 2000, warmup: int = 100,
          min_kpa: float = 40.0, max_kpa: float = 210.0) -> dict[str, float | int | str]:
    """Time ``ticks`` ticks of each method on a circle at 75 mm/s; figures in µs."""
    d = Path(directory)
    stream = {n: load_net(d, n) for n in ("ik", "fk", "pcomp")}
    seq = {n: load_net(d, n, "sequence") for n in ("ik", "fk", "pcomp")}
    fused = FusedChain(stream["ik"], stream["fk"], stream["pcomp"], min_kpa, max_kpa)
    separate = SeparateChain(stream["ik"], stream["fk"], stream["pcomp"], min_kpa, max_kpa)
    window = WindowPPC(seq["ik"], seq["fk"], seq["pcomp"], min_kpa, max_kpa)
    loop = trajectories.circle(repeat=1 + (ticks + warmup + WINDOW) // 250)
    clock = time.perf_counter_ns
    times: dict[str, list[int]] = {"stream": [], "separate": [], "window": []}
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        for i in range(warmup + ticks):
            t = loop[i + WINDOW]
            t0 = clock()
            fused.step(t, t)
            t1 = clock()
            separate.step(t, t)
            t2 = clock()
            window.step(loop[i + 1 : i + 1 + WINDOW])
            t3 = clock()
            if i >= warmup:
                times["stream"].append(t1 - t0)
                times["separate"].append(t2 - t1)
                times["window"].append(t3 - t2)
    finally:
        if was_enabled:
            gc.enable()
    s_med, s_p99 = _summary(times["stream"])
    sep_med, sep_p99 = _summary(times["separate"])
    w_med, w_p99 = _summary(times["window"])
    sizes = {n: f"{net.meta.hidden}/{net.meta.architecture['fc1']}" for n, net in stream.items()}
    return {
        "stream_median_us": round(s_med, 1),
        "stream_p99_us": round(s_p99, 1),
        "window_median_us": round(w_med, 1),
        "window_p99_us": round(w_p99, 1),
        "ratio": round(w_med / s_med, 1),
        "separate_median_us": round(sep_med, 1),
        "separate_p99_us": round(sep_p99, 1),
        "window": WINDOW,
        "ticks": ticks,
        "models": str(d),
        "sizes": ", ".join(f"{k} {v}" for k, v in sizes.items()),
    }
