"""Pressures per mm of aim: the way the feedback's aims go on past the IK's range.

The feedback corrects the chain by moving the aim the IK is given (`tailctl.ppc.feedback`).
On a tail whose chain gain is well below one (a tail of another mechanism on the twin's
models: 0.44–0.6 on continuum tails 3 and 7) the aims it needs are twice the target and more,
far outside what the IK was trained on, where its pressures no longer follow its trend. So
past `FeedbackTuning.max_mm` the rest of an aim goes on as pressures along the IK's own
linear trend: the least-squares fit of its steady-state pressures over a grid of targets well
inside its workspace. For the shipped IK, IKP and GRU IK its rows point 3–4° from the ridge
baseline's (`tailctl.ppc.linear`, fitted on the same data) and are as long within 4 %.
"""

from __future__ import annotations

import numpy as np

from tailctl.ppc.chain import net_stream
from tailctl.ppc.models import LoadedNet, ModelError

#: The grid of targets (mm, both axes) and the ticks each is held for the IK to settle.
GRID_MM = (-40.0, 0.0, 40.0)
SETTLE_TICKS = 150


def kpa_per_mm(ik: LoadedNet) -> np.ndarray:
    """(2, channels): the change of the IK's steady-state pressures per mm of target in Y
    (row 0) and Z (row 1). `ModelError` if the IK does not move its pressures with the target
    (then there is no trend to go on along)."""
    stream = net_stream(ik)
    targets, kpa = [], []
    for y in GRID_MM:
        for z in GRID_MM:
            stream.reset()
            x = np.array([[[y, z]]], dtype=np.float32)
            for _ in range(SETTLE_TICKS):
                (out,) = stream.step({"x": x})
            targets.append((y, z, 1.0))
            kpa.append(out.reshape(-1).astype(np.float64))
    fit, *_ = np.linalg.lstsq(np.array(targets), np.array(kpa), rcond=None)
    slope = fit[:2]
    if not np.isfinite(slope).all() or np.linalg.svd(slope, compute_uv=False).min() < 1e-4:
        raise ModelError(f"{ik.path}: the IK's pressures do not follow the target")
    return slope
