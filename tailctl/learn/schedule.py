"""The rate and the length of a training run, found from the data rather than fixed (issue 25).

Table I's one rate (Adam 0.015) and one clock (120 s) were tuned on the twin's family. On an
underdamped continuum tail the same rate made validation jump between epochs (0.047 → 0.114
→ 0.063 → 0.105) and the clock stopped the FK after 24 epochs, behind its FIR; on a 12 Hz
three-input arm validation exploded. So the ``auto`` schedule:

* finds the peak rate with a short range test (`find_lr`: the rate rises geometrically over
  a few dozen steps from the net's start until the smoothed loss diverges, and a tenth of
  that rate is taken, never above the recipe's rate, which is its ceiling);
* plans the number of epochs from the data (`planned_epochs`: a budget of training ticks
  seen, so 5 sets get more passes than 50, with a floor and the ``max_epochs`` ceiling);
* warms up linearly and decays by a cosine to a small fraction of the peak (`rate_factor`),
  so late epochs refine instead of jumping about.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable

import numpy as np
import torch

#: Training ticks seen over a run, unless the net's spec or ``--ticks`` says otherwise.
#: Measured with the residual FK (test RMSE over the FIR's, Y / Z): on continuum tails 3 and
#: 7, 0.33 / 0.34 and 0.39 / 0.39 with 2e6 (53 epochs of 38 k ticks), 0.35 / 0.35 and
#: 0.44 / 0.42 with 4e6: longer runs fit the paper sets' held states more closely than the
#: validation part can catch.
TICKS_BUDGET = 2_000_000
MIN_EPOCHS = 12
#: The first epochs of the cosine rise linearly from a tenth of the peak (Adam's moments are
#: still unreliable there).
WARMUP_EPOCHS = 2.0
FINAL_FRACTION = 0.04
#: Range test: from LR_LO up to LR_HI over LR_STEPS optimiser steps, stopped where the
#: smoothed loss leaves LR_DIVERGED × its lowest (judged from step LR_JUDGED on: the first
#: windows' losses differ by more than that between themselves). Not the rate of the lowest
#: loss: a net that starts at its ridge FIR barely moves its loss until the rate is too
#: high, so that minimum is noise, while the divergence is sharp.
LR_LO, LR_HI, LR_STEPS = 1e-4, 0.1, 80
LR_SMOOTH = 0.9
LR_DIVERGED, LR_JUDGED = 4.0, 20
#: The rate taken: the divergence's over this.
LR_MARGIN = 10.0


def planned_epochs(train_ticks: int, max_epochs: int, ticks: float = TICKS_BUDGET) -> int:
    """Epochs such that ``ticks`` training ticks are seen, within [MIN_EPOCHS, max_epochs]."""
    want = math.ceil(ticks / max(train_ticks, 1))
    return max(1, min(max_epochs, max(MIN_EPOCHS, want)))


def rate_factor(progress: float, epochs: int) -> float:
    """Fraction of the peak rate at ``progress`` epochs into a run planned for ``epochs``:
    a linear warm-up from 0.1, then a cosine down to FINAL_FRACTION at the planned end."""
    warm = min(WARMUP_EPOCHS, epochs / 4)
    if progress < warm:
        return 0.1 + 0.9 * progress / warm
    t = min(1.0, (progress - warm) / max(epochs - warm, 1e-9))
    return FINAL_FRACTION + (1 - FINAL_FRACTION) * 0.5 * (1 + math.cos(math.pi * t))


def find_lr(
    net: torch.nn.Module,
    opt: torch.optim.Optimizer,
    losses: Iterable[torch.Tensor],
    step: Callable[[torch.Tensor], None],
    ceiling: float,
) -> tuple[float, list[tuple[float, float]]]:
    """(rate, [(rate, smoothed loss)…]) of a range test on ``losses`` (one per optimiser
    step, ``step`` applies it). Each group's rate is scaled by its ratio to the first group's,
    so the linear path keeps its fraction. The net's weights and ``opt``'s moments are put
    back afterwards: the test only measures."""
    kept = {k: v.clone() for k, v in net.state_dict().items()}
    kept_opt = opt.state_dict()
    scale = [g["lr"] / opt.param_groups[0]["lr"] for g in opt.param_groups]
    trace: list[tuple[float, float]] = []
    avg, best, diverged = 0.0, math.inf, LR_HI
    for i, loss in enumerate(losses):
        lr = LR_LO * (LR_HI / LR_LO) ** (i / (LR_STEPS - 1))
        for g, s in zip(opt.param_groups, scale, strict=True):
            g["lr"] = lr * s
        value = loss.item()
        step(loss)
        avg = LR_SMOOTH * avg + (1 - LR_SMOOTH) * value
        smoothed = avg / (1 - LR_SMOOTH ** (i + 1))
        trace.append((lr, smoothed))
        best = min(best, smoothed)
        if not np.isfinite(smoothed) or (i >= LR_JUDGED and smoothed > LR_DIVERGED * best):
            diverged = lr
            break
        if i + 1 >= LR_STEPS:
            break
    net.load_state_dict(kept)
    opt.load_state_dict(kept_opt)
    return float(np.clip(diverged / LR_MARGIN, LR_LO, ceiling)), trace
