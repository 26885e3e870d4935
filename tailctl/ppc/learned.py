"""What the feedback knows of a tail (`Learned`), and whether a stored one is a state the
feedback can reach (`implausible`): what `tailctl.ppc.feedback_state` keeps across starts."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tailctl.ppc.feedback_tuning import FeedbackTuning

#: Scale of positions in the regression (mm): keeps it well conditioned.
SCALE = 100.0


@dataclass(frozen=True)
class Learned:
    """What the feedback knows of the tail rather than of a path: the identified chain
    (theta, row-major 3 × 2 with rows c_y, c_z, 1, in units of `SCALE`), how sure it is of it
    (the Kalman covariance, row-major 3 × 3: a restored model moves as slowly as the one that
    was running), mocap − estimate (the estimator's error on this tail, for the hand-over),
    whether the loop has rung on it (it learns from low-passed pairs) and how far it needs
    reach (aims past ``max_mm`` go on in pressure space, up to ``reach_mm``; 0: not at all).
    """

    theta: tuple[float, ...]
    cov: tuple[float, ...]
    handover_mm: tuple[float, float]
    ringing: bool = False
    reach_mm: float = 0.0  # 0: no reach yet

    @property
    def reach(self) -> bool:
        return self.reach_mm > 0.0


def implausible(learned: Learned, tuning: FeedbackTuning) -> str | None:
    """Why ``learned`` is not a state `TipFeedback` can reach (a corrupt or foreign file),
    or None: the gains within `FeedbackTuning.gain_range` and ``max_cross``, the covariance
    symmetric and positive definite, every offset inside the workspace."""
    t, cov, handover = learned.theta, learned.cov, learned.handover_mm
    if len(t) != 6 or len(cov) != 9 or len(handover) != 2:
        return "theta needs 6 numbers, cov 9, handover_mm 2"
    if not all(math.isfinite(v) for v in (*t, *cov, *handover)):
        return "a number is not finite"
    lo, hi = tuning.gain_range
    cross = tuning.max_cross + 1e-9
    if not (lo - 1e-9 <= t[0] <= hi + 1e-9 and lo - 1e-9 <= t[3] <= hi + 1e-9):
        return f"gains {t[0]:.3g}, {t[3]:.3g} outside {lo:g}–{hi:g}"
    if abs(t[1]) > cross or abs(t[2]) > cross:
        return f"cross gains {t[1]:.3g}, {t[2]:.3g} beyond ±{tuning.max_cross:g}"
    if learned.reach and not tuning.max_mm < learned.reach_mm <= tuning.reach_mm:
        return (
            f"reach to {learned.reach_mm:g} mm, outside max_mm {tuning.max_mm:g} to "
            f"reach_mm {tuning.reach_mm:g}"
        )
    offsets = (t[4] * SCALE, t[5] * SCALE, *handover)
    if max(abs(v) for v in offsets) > tuning.workspace_mm:
        return f"an offset beyond the workspace's {tuning.workspace_mm:g} mm"
    c = np.array(cov).reshape(3, 3)
    if not np.allclose(c, c.T, rtol=1e-6, atol=1e-12) or np.linalg.eigvalsh(c).min() <= 0.0:
        return "cov is not symmetric positive definite"
    return None
