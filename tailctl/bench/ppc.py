"""Per-tick latency of the full PPC: streaming (this runtime) against the paper's window method.

Streaming: one step of each net per tick with the recurrent state carried (`FusedChain`, one
``run()`` of the folded graph; the separate-session chain is timed too, to show what fusion
buys), alone and with the task-space feedback's work of a tick (`TipFeedback` with its lap
learner: aim, observe).
The tip estimate (the estimator net, else the FK, on the measured pressures, folded as the
pipeline runs it: `lean_stream`) is timed on its own: the daemon runs it after the valve
write, so it is not in the set-point latency.
Window: what the paper's Raspberry Pi did (§V.B) — every tick the last 100 targets go
through IK, FK and P-comp from a zero state (the full-sequence graphs ``<name>.seq.onnx``)
and the last sample is the set-point. All run in the same process, taking turns; the garbage
collector is off while timing, as on the daemon's tick path.
"""

from __future__ import annotations

import gc
import time
from pathlib import Path

import numpy as np

from tailctl.ppc import trajectories
from tailctl.ppc.chain import FusedChain, SeparateChain, lean_stream
from tailctl.ppc.feedback import TipFeedback
from tailctl.ppc.laps import LapLearner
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


#: Ticks per turn, and how many of them settle the caches before timing starts: after the
#: window's turn the first streaming ticks take 2-4x longer, steady by about the tenth.
BLOCK = 100
SETTLE = 10
TICK_S = trajectories.TICK_S


def bench(
    directory: str | Path,
    ticks: int = 2000,
    cold: int = 150,
    min_kpa: float = 40.0,
    max_kpa: float = 210.0,
) -> dict[str, float | int | str]:
    """Time ``ticks`` ticks of each method on a circle at 75 mm/s; figures in µs.

    The methods take turns in blocks of `BLOCK` ticks (the first `SETTLE` untimed), so
    machine load hits them alike and each runs with its weights in cache, as a tick loop
    that runs nothing else would. ``cold`` more streaming ticks are timed each after a tick
    period of sleep, as in the daemon, where whatever else runs meanwhile evicts the weights
    from the caches.
    """
    d = Path(directory)
    stream = {n: load_net(d, n) for n in ("ik", "fk", "pcomp")}
    seq = {n: load_net(d, n, "sequence") for n in ("ik", "fk", "pcomp")}
    fused = FusedChain(stream["ik"], stream["fk"], stream["pcomp"], min_kpa, max_kpa)
    separate = SeparateChain(stream["ik"], stream["fk"], stream["pcomp"], min_kpa, max_kpa)
    window = WindowPPC(seq["ik"], seq["fk"], seq["pcomp"], min_kpa, max_kpa)
    n_blocks = max(1, -(-ticks // (BLOCK - SETTLE)))
    loop = trajectories.circle(repeat=2 + (n_blocks * BLOCK + cold + WINDOW) // 250)
    clock = time.perf_counter_ns
    estimator = "estimator" if (d / "estimator.json").is_file() else "fk"
    est_net = stream["fk"] if estimator == "fk" else load_net(d, estimator)
    estimate = lean_stream(est_net)
    kpa = np.full((1, 1, est_net.meta.channels), 101.3, np.float32)
    feedback = TipFeedback("estimate", laps=LapLearner())  # as the daemon runs it: the loop repeats
    lag = feedback.tuning.lag_ticks

    def with_feedback(i: int) -> None:
        """The daemon's TARGET tick with task-space feedback: aim, the chain, observe."""
        aim = feedback.aim(i + lag, loop[i + WINDOW])
        fused.step(aim, aim)
        feedback.observe(i, loop[i + WINDOW - lag])

    methods = {
        "stream": lambda i: fused.step(loop[i + WINDOW], loop[i + WINDOW]),
        "feedback": with_feedback,
        "separate": lambda i: separate.step(loop[i + WINDOW], loop[i + WINDOW]),
        "estimate": lambda i: estimate.step({"x": kpa}),
        "window": lambda i: window.step(loop[i + 1 : i + 1 + WINDOW]),
    }
    times: dict[str, list[int]] = {name: [] for name in (*methods, "cold")}
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        for b in range(n_blocks):
            for name, step in methods.items():
                for k in range(BLOCK):
                    i = b * BLOCK + k
                    t0 = clock()
                    step(i)
                    t1 = clock()
                    if k >= SETTLE:
                        times[name].append(t1 - t0)
        for i in range(cold):
            time.sleep(TICK_S)
            t0 = clock()
            methods["stream"](i)
            times["cold"].append(clock() - t0)
    finally:
        if was_enabled:
            gc.enable()
    figures = {name: _summary(ns) for name, ns in times.items()}
    sizes = {n: f"{net.meta.hidden}/{net.meta.architecture['fc1']}" for n, net in stream.items()}
    return {
        "stream_median_us": round(figures["stream"][0], 1),
        "stream_p99_us": round(figures["stream"][1], 1),
        "stream_feedback_median_us": round(figures["feedback"][0], 1),
        "stream_feedback_p99_us": round(figures["feedback"][1], 1),
        "estimate_median_us": round(figures["estimate"][0], 1),
        "estimate_p99_us": round(figures["estimate"][1], 1),
        "estimator": estimator,
        "window_median_us": round(figures["window"][0], 1),
        "window_p99_us": round(figures["window"][1], 1),
        "ratio": round(figures["window"][0] / figures["stream"][0], 1),
        "separate_median_us": round(figures["separate"][0], 1),
        "separate_p99_us": round(figures["separate"][1], 1),
        "stream_cold_median_us": round(figures["cold"][0], 1),
        "stream_cold_p99_us": round(figures["cold"][1], 1),
        "folded": ",".join(fused.folded) or "none",
        "window": WINDOW,
        "ticks": len(times["stream"]),
        "models": str(d),
        "sizes": ", ".join(f"{k} {v}" for k, v in sizes.items()),
    }
