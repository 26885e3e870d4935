"""The linear FIR baseline every net is scored against (issue 11).

A net earns its place only by beating the simplest causal model on the same split: a ridge
regression from the last ``taps`` ticks of the net's own input (pressure history for FK, tip
history for IK/IKP) to its output. Before the first tick the history repeats the first row,
the FIR analogue of a net starting from its zero state. Fitted on the whole training sets
(validation parts included: the FIR has no early stopping to feed), scored like the nets,
per test set over the whole set.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

Pair = tuple[np.ndarray, np.ndarray]

#: 32 ticks = 0.64 s of history at 50 Hz, the baseline the issue measured.
FIR_TAPS = 32
FIR_ALPHA = 1e-3


def lagged(x: np.ndarray, taps: int) -> np.ndarray:
    """[n, F] → [n, taps·F]: row i holds x[i], x[i-1], …, x[i-taps+1] (first row repeated)."""
    padded = np.concatenate([np.repeat(x[:1], taps - 1, axis=0), x])
    n = len(x)
    return np.concatenate([padded[taps - 1 - k : taps - 1 - k + n] for k in range(taps)], axis=1)


@dataclass(frozen=True)
class Fir:
    """y[i] = Σ_k W_k x[i-k] + b, on standardised inputs."""

    taps: int
    x_mean: np.ndarray
    x_std: np.ndarray
    coef: np.ndarray  # [taps·F + 1, O]

    def predict(self, x: np.ndarray) -> np.ndarray:
        z = lagged((x - self.x_mean) / self.x_std, self.taps)
        return np.column_stack([z, np.ones(len(z))]) @ self.coef


def fit_fir(train: Sequence[Pair], taps: int = FIR_TAPS, alpha: float = FIR_ALPHA) -> Fir:
    """Ridge fit over every training sequence (normal equations: one pass, little memory)."""
    xs = np.concatenate([x for x, _ in train])
    mean, std = xs.mean(axis=0), np.maximum(xs.std(axis=0), 1e-6)
    n_feat = taps * xs.shape[1] + 1
    gram = np.zeros((n_feat, n_feat))
    cross = np.zeros((n_feat, train[0][1].shape[1]))
    count = 0
    for x, y in train:
        z = lagged((x - mean) / std, taps)
        a = np.column_stack([z, np.ones(len(z))])
        gram += a.T @ a
        cross += a.T @ y
        count += len(a)
    reg = alpha * count * np.eye(n_feat)
    reg[-1, -1] = 0.0  # the bias is not shrunk
    return Fir(taps, mean, std, np.linalg.solve(gram + reg, cross))


def rmse_per_output(pred: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean((pred - y) ** 2, axis=0))
