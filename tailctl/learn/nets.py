"""The paper's network (Fig. 3): input → LSTM → FC1 → Dropout(0.5) → FC2, in physical units.

Normalisation lives inside the module (buffers), so the exported graph takes kPa / mm and
returns kPa / mm, and the metadata's mean/std are exactly the graph's constants. The state is
an explicit input and output: training carries it from window to window and the daemon from
tick to tick, so both run the same computation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

Tensor = torch.Tensor


@dataclass(frozen=True)
class NetSpec:
    """Sizes and training rate of one network (paper Table I)."""

    hidden: int
    fc1: int
    lr: float
    cell: str = "lstm"
    dropout: float = 0.5


#: IK rate measured on the twin: Table I's 0.015 left the IK LSTM in a state whose pressures
#: track a 60 mm circle at 75 mm/s 3x worse in FK simulation (18 mm) than 0.002 (5 mm).
IK_LR = 0.002

#: Paper Table I sizes and FK / P-comp rates; IKP and the GRU variant use the IK sizes.
TABLE_I = {
    "fk": NetSpec(164, 70, 0.015),
    "ik": NetSpec(160, 196, IK_LR),
    "ikp": NetSpec(160, 196, IK_LR),
    "ik_gru": NetSpec(160, 196, IK_LR, cell="gru"),
    "pcomp": NetSpec(128, 64, 0.02),
}


class SeqNet(nn.Module):
    """One recurrent layer plus two linear layers; ``forward(x, state) -> (y, state)``."""

    def __init__(
        self,
        spec: NetSpec,
        x_mean: np.ndarray,
        x_std: np.ndarray,
        y_mean: np.ndarray,
        y_std: np.ndarray,
    ) -> None:
        super().__init__()
        n_in, n_out = len(x_mean), len(y_mean)
        self.spec = spec
        rnn = nn.LSTM if spec.cell == "lstm" else nn.GRU
        self.rnn = rnn(n_in, spec.hidden, batch_first=True)
        self.fc1 = nn.Linear(spec.hidden, spec.fc1)
        self.drop = nn.Dropout(spec.dropout)
        self.fc2 = nn.Linear(spec.fc1, n_out)
        for name, v in (("x_mean", x_mean), ("x_std", x_std), ("y_mean", y_mean), ("y_std", y_std)):
            self.register_buffer(name, torch.as_tensor(np.asarray(v), dtype=torch.float32))

    @property
    def n_in(self) -> int:
        return int(self.x_mean.numel())

    @property
    def n_out(self) -> int:
        return int(self.y_mean.numel())

    def zero_state(self, batch: int) -> tuple[Tensor, ...]:
        h = torch.zeros(1, batch, self.spec.hidden)
        return (h, torch.zeros_like(h)) if self.spec.cell == "lstm" else (h,)

    def forward_normalised(
        self, xn: Tensor, state: tuple[Tensor, ...]
    ) -> tuple[Tensor, tuple[Tensor, ...]]:
        """Normalised in, normalised out: what the training loss sees."""
        if self.spec.cell == "lstm":
            out, (h, c) = self.rnn(xn, (state[0], state[1]))
            new_state: tuple[Tensor, ...] = (h, c)
        else:
            out, h = self.rnn(xn, state[0])
            new_state = (h,)
        return self.fc2(self.drop(self.fc1(out))), new_state

    def normalise_x(self, x: Tensor) -> Tensor:
        return (x - self.x_mean) / self.x_std

    def normalise_y(self, y: Tensor) -> Tensor:
        return (y - self.y_mean) / self.y_std

    def forward(self, x: Tensor, state: tuple[Tensor, ...]) -> tuple[Tensor, tuple[Tensor, ...]]:
        yn, new_state = self.forward_normalised(self.normalise_x(x), state)
        return yn * self.y_std + self.y_mean, new_state

    @torch.no_grad()
    def run(self, x: np.ndarray) -> np.ndarray:
        """A whole sequence [T, F] from the zero state, as the daemon would stream it."""
        self.eval()
        xt = torch.as_tensor(x, dtype=torch.float32)[None]
        y, _ = self(xt, self.zero_state(1))
        return y[0].double().numpy()


def build(
    name: str,
    x: np.ndarray,
    y: np.ndarray,
    spec: NetSpec | None = None,
) -> SeqNet:
    """A fresh net for ``name`` whose normalisation comes from training data x [n,F], y [n,O]."""
    spec = spec or TABLE_I[name]
    x_std = np.maximum(x.std(axis=0), 1e-3)
    y_std = np.maximum(y.std(axis=0), 1e-3)
    return SeqNet(spec, x.mean(axis=0), x_std, y.mean(axis=0), y_std)
