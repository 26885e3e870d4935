"""The simplest inverse model: a static ridge regression from tip target to pressures.

It is the baseline of the evaluation (modes ``linear`` and ``linear-ahead``, the latter fed
the target 10 ticks ahead): whatever the LSTM nets gain must be gained over this. Fitted on
the same training sets as the nets (`tailctl.learn.ridge`), stored beside them as
``models/linear.json``::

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

from tailctl.ppc.metadata import IKP_LOOKAHEAD, N_CHANNELS, pressure_names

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
