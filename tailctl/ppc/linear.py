"""The simplest inverse model: a static ridge regression from tip target to pressures.

It is the baseline of the evaluation (modes ``linear`` and ``linear-ahead``, the latter fed
the target 10 ticks ahead): whatever the LSTM nets gain must be gained over this. Fitted on
the same training sets as the nets, stored beside them as ``models/linear.json``::

    {"format": "tailctl-linear/1", "inputs": ["y_mm", "z_mm"],
     "outputs": ["p0_kpa", …, "p9_kpa"], "coef": [[…10…], […10…]], "intercept": […10…],
     "alpha": float, "lookahead": 10, "n_samples": int, "train_rmse": {"kpa": float},
     "data": {...same as the nets' metadata...}, "command": "…"}

``P = T @ coef + intercept`` with T in mm and P in kPa abs.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tailctl.learn.dataset import Dataset
from tailctl.learn.metadata import IKP_LOOKAHEAD, N_CHANNELS, pressure_names

FORMAT = "tailctl-linear/1"
FILENAME = "linear.json"


class LinearMapError(ValueError):
    """A linear map file that is missing or malformed; names the file."""


@dataclass(frozen=True)
class LinearMap:
    coef: list[list[float]]  # (2, 10)
    intercept: list[float]  # (10,)
    alpha: float
    n_samples: int
    train_rmse: dict[str, float]
    lookahead: int = IKP_LOOKAHEAD
    data: dict[str, Any] = field(default_factory=dict)
    command: str = ""
    format: str = FORMAT
    inputs: list[str] = field(default_factory=lambda: ["y_mm", "z_mm"])
    outputs: list[str] = field(default_factory=pressure_names)

    def __post_init__(self) -> None:
        # Cached as arrays: `predict` runs on the tick.
        object.__setattr__(self, "_w", np.asarray(self.coef, dtype=np.float64))
        object.__setattr__(self, "_b", np.asarray(self.intercept, dtype=np.float64))

    def predict(self, targets: np.ndarray) -> np.ndarray:
        """Pressures (…, 10) kPa for targets (…, 2) mm."""
        return np.asarray(targets, dtype=np.float64) @ self._w + self._b  # type: ignore[attr-defined]

    def write(self, directory: str | Path) -> Path:
        path = Path(directory) / FILENAME
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(asdict(self), indent=2) + "\n")
        tmp.replace(path)
        return path

    @classmethod
    def read(cls, directory: str | Path) -> LinearMap:
        path = Path(directory) / FILENAME
        try:
            d = json.loads(path.read_text())
        except FileNotFoundError as exc:
            raise LinearMapError(f"{path}: linear baseline missing") from exc
        except (OSError, ValueError) as exc:
            raise LinearMapError(f"{path}: {exc}") from exc
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise LinearMapError(f"{path}: not a {FORMAT} file")
        try:
            m = cls(**d)
        except TypeError as exc:
            raise LinearMapError(f"{path}: {exc}") from exc
        w, b = np.asarray(m.coef, dtype=float), np.asarray(m.intercept, dtype=float)
        if w.shape != (2, N_CHANNELS) or b.shape != (N_CHANNELS,):
            raise LinearMapError(f"{path}: coef must be 2×{N_CHANNELS}, intercept {N_CHANNELS}")
        if not (np.isfinite(w).all() and np.isfinite(b).all()):
            raise LinearMapError(f"{path}: non-finite coefficients")
        return m


def fit_ridge(
    targets: np.ndarray, pressures: np.ndarray, alpha: float = 1.0, **info: Any
) -> LinearMap:
    """Least squares with an L2 penalty ``alpha`` on the slopes (not the intercept).

    ``targets`` (n, 2) mm and ``pressures`` (n, 10) kPa are aligned samples (T_i ↔ P_i) of
    the training sets; ``info`` fills the provenance fields (data, command).
    """
    t = np.asarray(targets, dtype=np.float64)
    p = np.asarray(pressures, dtype=np.float64)
    if t.ndim != 2 or t.shape[1] != 2 or p.shape != (t.shape[0], N_CHANNELS):
        raise ValueError(
            f"need targets (n, 2) and pressures (n, {N_CHANNELS}), got {t.shape} and {p.shape}"
        )
    if t.shape[0] < 3:
        raise ValueError("need at least 3 samples to fit")
    if not (np.isfinite(t).all() and np.isfinite(p).all()):
        raise ValueError("targets and pressures must be finite")
    t_mean, p_mean = t.mean(axis=0), p.mean(axis=0)
    tc, pc = t - t_mean, p - p_mean
    w = np.linalg.solve(tc.T @ tc + alpha * np.eye(2), tc.T @ pc)
    b = p_mean - t_mean @ w
    rmse = float(np.sqrt(np.mean((t @ w + b - p) ** 2)))
    return LinearMap(
        coef=w.tolist(),
        intercept=b.tolist(),
        alpha=float(alpha),
        n_samples=int(t.shape[0]),
        train_rmse={"kpa": rmse},
        **info,
    )


def fit_dataset(ds: Dataset, alpha: float = 1.0, command: str = "") -> LinearMap:
    """The baseline on a data set's training sets (aligned T_i ↔ P_i, as the IK net)."""
    train = [ds.sets[i] for i in ds.train]
    if not train:
        raise ValueError("the data set has no training sets")
    targets = np.concatenate([s.tip for s in train])
    pressures = np.concatenate([s.kpa for s in train])
    data = {
        "fingerprint": ds.fingerprint(),
        "train_sets": [s.name for s in train],
        "test_sets": [ds.sets[i].name for i in ds.test],
        "source": ds.source,
    }
    return fit_ridge(targets, pressures, alpha, data=data, command=command)
