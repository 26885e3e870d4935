"""The paper's network (Fig. 3): input → LSTM → FC1 → Dropout(0.5) → FC2, in physical units,
optionally with a Prandtl–Ishlinskii front end.

Normalisation lives inside the module (buffers), so the exported graph takes kPa / mm and
returns kPa / mm, and the metadata's mean/std are exactly the graph's constants. The state is
an explicit input and output: training carries it from window to window and the daemon from
tick to tick, so both run the same computation.

The front end (``NetSpec.play``): play operators of half-widths r (in units of each input's
training std) on every normalised input, ``z_t = max(x_t − r, min(x_t + r, z_{t−1}))``, fed
to the recurrent cell beside the input. A play operator is the building block of the classic
hysteresis model of pneumatic actuators (and its inverse is one too), so the cell is handed
the rate-independent memory it would otherwise have to learn. The play outputs are state: they
ride in the last P entries of ``h`` (``c`` carries zeros there), so the exported graph keeps the
streaming form ``x, h0, c0 → y, h1, c1`` with a state of H + P; the metadata says both.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import nn

Tensor = torch.Tensor


@dataclass(frozen=True)
class NetSpec:
    """Sizes, front end and training rate of one network."""

    hidden: int
    fc1: int
    lr: float
    cell: str = "lstm"
    dropout: float = 0.5
    play: tuple[float, ...] = ()  # play-operator half-widths, input-std units; () = none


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

#: Play half-widths of the default front end: 0.1–0.5 input std (≈ 2–10 kPa of pressure).
PLAY_STD = (0.1, 0.25, 0.5)

#: The default (measured best, issue 11): Table I sizes, a play front end on the recorded
#: nets, Adam 0.003 and no dropout (dropout 0.5 and rate 0.015 learn a smoothed average).
DEFAULT = {
    name: replace(spec, lr=0.003, dropout=0.0, play=PLAY_STD if name != "pcomp" else ())
    for name, spec in TABLE_I.items()
}

#: Named configurations for ``tailctl train --config``.
CONFIGS = {"default": DEFAULT, "table1": TABLE_I}


def _play_sequence(x: Tensor, r: Tensor, z: Tensor) -> tuple[Tensor, Tensor]:
    """Play operators over x [B, T, P] from z [B, P]: (outputs [B, T, P], last [B, P])."""
    outs: list[Tensor] = []
    for t in range(x.shape[1]):
        z = torch.maximum(x[:, t] - r, torch.minimum(x[:, t] + r, z))
        outs.append(z)
    return torch.stack(outs, 1), z


# Scripted so the full-sequence ONNX graph gets a Loop over a dynamic T (the legacy exporter
# needs TorchScript for that; its deprecation notice says nothing about this use).
with warnings.catch_warnings():
    warnings.simplefilter("ignore", DeprecationWarning)
    play_sequence = torch.jit.script(_play_sequence)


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
        self.n_play = len(spec.play) * n_in
        rnn = nn.LSTM if spec.cell == "lstm" else nn.GRU
        self.rnn = rnn(n_in + self.n_play, spec.hidden, batch_first=True)
        self.fc1 = nn.Linear(spec.hidden, spec.fc1)
        self.drop = nn.Dropout(spec.dropout)
        self.fc2 = nn.Linear(spec.fc1, n_out)
        for name, v in (("x_mean", x_mean), ("x_std", x_std), ("y_mean", y_mean), ("y_std", y_std)):
            self.register_buffer(name, torch.as_tensor(np.asarray(v), dtype=torch.float32))
        # Threshold k of input j at k·F + j, the layout of ``x.repeat(…, K)``.
        widths = np.repeat(np.asarray(spec.play, dtype=np.float64), n_in)
        self.register_buffer("play_r", torch.as_tensor(widths, dtype=torch.float32))

    @property
    def n_in(self) -> int:
        return int(self.x_mean.numel())

    @property
    def n_out(self) -> int:
        return int(self.y_mean.numel())

    @property
    def state_size(self) -> int:
        """H + P: the recurrent state and the play operators' outputs."""
        return self.spec.hidden + self.n_play

    def zero_state(self, batch: int) -> tuple[Tensor, ...]:
        h = torch.zeros(1, batch, self.state_size)
        return (h, torch.zeros_like(h)) if self.spec.cell == "lstm" else (h,)

    def _front(self, xn: Tensor, z: Tensor) -> tuple[Tensor, Tensor]:
        """(cell input [B, T, F + P], last play outputs [B, P])."""
        if self.n_play == 0:
            return xn, z
        xr = xn.repeat(1, 1, len(self.spec.play))
        if xn.shape[1] == 1:  # one tick (the streaming graph): no loop
            last = torch.maximum(xr[:, 0] - self.play_r, torch.minimum(xr[:, 0] + self.play_r, z))
            zs = last[:, None]
        else:
            zs, last = play_sequence(xr, self.play_r, z)
        return torch.cat([xn, zs], dim=2), last

    def forward_normalised(
        self, xn: Tensor, state: tuple[Tensor, ...]
    ) -> tuple[Tensor, tuple[Tensor, ...]]:
        """Normalised in, normalised out: what the training loss sees."""
        hidden = self.spec.hidden
        h0 = state[0][..., :hidden]
        inp, play = self._front(xn, state[0][0, :, hidden:])
        if self.spec.cell == "lstm":
            out, (h, c) = self.rnn(inp, (h0, state[1][..., :hidden]))
            pad = torch.zeros_like(play)[None]
            new_state: tuple[Tensor, ...] = (torch.cat([h, play[None]], 2), torch.cat([c, pad], 2))
        else:
            out, h = self.rnn(inp, h0)
            new_state = (torch.cat([h, play[None]], 2),)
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
    spec = spec or DEFAULT[name]
    x_std = np.maximum(x.std(axis=0), 1e-3)
    y_std = np.maximum(y.std(axis=0), 1e-3)
    return SeqNet(spec, x.mean(axis=0), x_std, y.mean(axis=0), y_std)
