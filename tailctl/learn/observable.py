"""The pressure directions a tip can show: the IK family's loss and the floor of its RMSE.

N pressures drive a 2-D tip, so N − 2 directions of pressure space hardly move it (equal
pressure in a segment's chambers only stiffens it, and the tip cannot tell which segment
bent). A recording's pressures vary along those directions too, and no IK can read them off
the tip: as targets they are noise. On 18 sets of one held-out twin tail the FIR's IK error
was 8.41 kPa (per channel) along the eight hidden directions and 0.58 along the two that
move the tip, the Table I LSTM's 8.57 and 0.91; on four data sets the FIR comes within 1 %
of the floor below (docs/models.md, *IK, IKP and IK-GRU*).

So the two directions come from a static ridge FK fitted on the training sets, and they are
used twice: the IK family's loss weights its error off them by `NetSpec.unseen_weight` (the
net spends itself on what the tip shows and keeps the rest near its mean), and the recorded
pressures' spread off them is printed beside the IK's RMSE as the floor of a net that can
only guess their mean.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

#: Ridge penalty of the static FK, relative to the data's scale (only its directions are used).
RIDGE = 1e-6


def tip_directions(kpa: np.ndarray, tip: np.ndarray, scale: np.ndarray | None = None) -> np.ndarray:
    """Orthonormal basis [N, k] (k = min(N, tip dims)) of the pressure directions that move
    the tip in a static ridge fit ``tip ≈ kpa · G + b``, in units of ``kpa / scale``."""
    p = np.asarray(kpa, dtype=np.float64)
    t = np.asarray(tip, dtype=np.float64)
    s = np.ones(p.shape[1]) if scale is None else np.asarray(scale, dtype=np.float64)
    centred = (p - p.mean(axis=0)) / s
    gram = centred.T @ centred
    gain = np.linalg.solve(gram + RIDGE * np.trace(gram) * np.eye(len(gram)), centred.T @ t)
    basis, _ = np.linalg.qr(gain)
    return basis


def loss_matrix(basis: np.ndarray, unseen_weight: float) -> np.ndarray:
    """M [N, N] such that ``err @ M`` keeps the error along ``basis`` and scales the rest."""
    seen = basis @ basis.T
    return seen + unseen_weight * (np.eye(len(seen)) - seen)


def unseen_spread(pressures: Sequence[np.ndarray], mean: np.ndarray, basis: np.ndarray) -> float:
    """RMS per channel (kPa) of the pressures' deviation from ``mean`` off the tip's
    directions (``basis`` in kPa units), pooled over the sequences."""
    hidden = np.eye(len(basis)) - basis @ basis.T
    sq = [float(np.sum(((p - mean) @ hidden) ** 2)) for p in pressures]
    count = sum(p.size for p in pressures)
    return float(np.sqrt(sum(sq) / count))
