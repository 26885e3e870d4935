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
ride in the last P entries of ``h`` (``c`` carries a copy), so the exported graph keeps the
streaming form ``x, h0, c0 → y, h1, c1`` with a state of H + P; the metadata says both.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from tailctl.learn.schedule import TICKS_BUDGET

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
    taps: int = 0  # linear path: a causal FIR of this many ticks on the cell's inputs; 0 = none
    # IK family: weight of the pressure error along the directions the tip does not show
    # (`tailctl.learn.observable`); 1 = plain mean squared error.
    unseen_weight: float = 1.0
    # "plateau": Table I's rate ``lr``, halved on plateaus, a clock; "auto": the rate found by a
    # range test (``lr`` its ceiling), epochs from the data, a cosine (`tailctl.learn.schedule`)
    schedule: str = "plateau"
    ticks: float = TICKS_BUDGET  # "auto": training ticks seen over the run


#: IK rate measured on the twin: Table I's 0.015 left the IK LSTM in a state whose pressures
#: track a 60 mm circle at 75 mm/s 3x worse in FK simulation (18 mm) than 0.002 (5 mm).
IK_LR = 0.002

#: Paper Table I sizes and FK / P-comp rates; IKP and the GRU variant use the IK sizes.
TABLE_I = {
    "fk": NetSpec(164, 70, 0.015),
    "estimator": NetSpec(164, 70, 0.015),  # Table I has one FK: the estimator is that FK
    "ik": NetSpec(160, 196, IK_LR),
    "ikp": NetSpec(160, 196, IK_LR),
    "ik_gru": NetSpec(160, 196, IK_LR, cell="gru"),
    "pcomp": NetSpec(128, 64, 0.02),
}

#: Play half-widths of the default FK front end, in input std: an octave apart from 0.1 to
#: 1.6 (≈ 1–16 kPa on the twin), so tails with narrow or wide hysteresis bands are covered.
PLAY_STD = (0.1, 0.2, 0.4, 0.8, 1.6)

#: The FK and the estimator of the default recipe (issues 11, 12 and 25; docs/training.md):
#: the play front end feeding both a linear path (a 32-tick FIR on pressures and play
#: outputs: a linear Prandtl–Ishlinskii model with dynamics, started at its ridge solution,
#: so the net starts as a FIR and keeps that start unless it validates better) and a narrow
#: LSTM (64/64, no dropout) that learns the residual, on the auto schedule (the rate found
#: below a ceiling of 0.005, the epochs planned from the data). Measured on continuum tail 3:
#: Table I's FK on Table I's schedule validated at 0.025 against a pressure FIR start's
#: 0.034, Table I's sizes with that linear path and the auto schedule at 0.026 (it overfits:
#: train 0.016), this net at 0.012 by its 5th epoch. The ceiling: at 0.01 (where the range
#: test found no divergence) the FK of chain tail 22 validated at 0.0137 in its 6th epoch,
#: over 3x its ridge start's 0.0044, and on continuum tails 3, 7 and chain tails 21, 22 it
#: tested worse than at 0.005 on 7 of the 8 axes, by up to 10 %. Earlier, on twin tails
#: with hysteresis ×2.2 and ×2.5, as test RMSE over the FIR's (Y/Z): Table I's LSTM
#: 0.83/0.77, with the play front end 0.66–0.73, with the linear path too 0.16–0.18. The IK
#: family and P-comp keep Table I's sizes and schedule: neither the front end nor the linear
#: path moved IK off its FIR. What moved the IK family is its loss: a 2-D tip shows two of
#: the 10 pressure directions, and weighting the error along the other eight by
#: `UNSEEN_WEIGHT` took the tip error of the IK's pressures through the FK from 6.5 to 3.6 mm
#: on the paper's 18 twin sets, its pressure RMSE staying at the floor (docs/models.md).
UNSEEN_WEIGHT = 0.1
RESIDUAL = NetSpec(64, 64, 0.005, dropout=0.0, play=PLAY_STD, taps=32, schedule="auto")
#: The estimator's data has the slow paths sets too, and more passes help it: on 18 paper +
#: 9 paths sets of continuum tails 3 and 7, test RMSE over the FIR's 0.67 / 0.41 and
#: 0.58 / 0.41 with 2e6 ticks, 0.66 / 0.37 and 0.58 / 0.37 with 4e6.
ESTIMATOR_TICKS = 4e6
DEFAULT = {
    **TABLE_I,
    **{
        name: dataclasses.replace(TABLE_I[name], unseen_weight=UNSEEN_WEIGHT)
        for name in ("ik", "ikp", "ik_gru")
    },
    "fk": RESIDUAL,
    "estimator": dataclasses.replace(RESIDUAL, ticks=ESTIMATOR_TICKS),
}

#: Named configurations for ``tailctl train --config``.
CONFIGS = {"default": DEFAULT, "table1": TABLE_I}


def _play_sequence(x: Tensor, r: Tensor, z: Tensor) -> tuple[Tensor, Tensor]:
    """Play operators over x [B, T, P] from z [B, P]: (outputs [B, T, P], last [B, P]).

    ``unbind``, not ``x[:, t]``: the backward of T slices would build T full-size zero
    gradients (measured: 30 s instead of 0.3 s for 100 × 960 ticks of ΔP optimisation).
    """
    outs: list[Tensor] = []
    for xt in x.unbind(1):
        z = torch.maximum(xt - r, torch.minimum(xt + r, z))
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
        n_feat = n_in + self.n_play
        # The linear path keeps the last taps − 1 ticks of cell inputs as state.
        self.n_line = (spec.taps - 1) * n_feat if spec.taps else 0
        rnn = nn.LSTM if spec.cell == "lstm" else nn.GRU
        self.rnn = rnn(n_feat, spec.hidden, batch_first=True)
        self.fc1 = nn.Linear(spec.hidden, spec.fc1)
        self.drop = nn.Dropout(spec.dropout)
        self.fc2 = nn.Linear(spec.fc1, n_out)
        # Over the window [x_{t−D+1} … x_t] flattened oldest first: one MatMul per tick.
        self.linear = nn.Linear(spec.taps * n_feat, n_out) if spec.taps else None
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
    def n_memory(self) -> int:
        """Front-end state: the linear path's last taps − 1 cell inputs, else the play outputs.
        (The newest cell input ends with the play outputs, so the history holds them.)"""
        return self.n_line if self.linear is not None else self.n_play

    @property
    def state_size(self) -> int:
        return self.spec.hidden + self.n_memory

    @property
    def warmup(self) -> int:
        """Ticks after a mid-set stream start before the linear path's history is real."""
        return max(self.spec.taps - 1, 0)

    def zero_state(self, batch: int) -> tuple[Tensor, ...]:
        h = torch.zeros(1, batch, self.state_size)
        return (h, torch.zeros_like(h)) if self.spec.cell == "lstm" else (h,)

    def start_state(self, play: Tensor) -> tuple[Tensor, ...]:
        """Zero cell state and history with the play operators at ``play`` [B, P]."""
        state = self.zero_state(play.shape[0])
        if self.n_play:
            state[0][0, :, -self.n_play :] = play
        return state

    @torch.no_grad()
    def linear_starts(
        self, seqs: list[tuple[np.ndarray, np.ndarray]], alphas: Sequence[float]
    ) -> list[tuple[Tensor, Tensor]]:
        """The linear path's ridge solutions on the cell's inputs (the play front end's
        outputs included: a linear Prandtl–Ishlinskii model with dynamics), one per penalty,
        for `set_linear`. Each sequence runs from the zero state, as the net will."""
        assert self.linear is not None
        taps = self.spec.taps
        n_feat = self.n_in + self.n_play

        def window(x: np.ndarray) -> Tensor:
            inp = self._cell_inputs(self.normalise_x(torch.as_tensor(x, dtype=torch.float32)[None]))
            ext = torch.cat([torch.zeros(1, taps - 1, n_feat), inp], 1)[0]
            # Row t: the window oldest first, tick-major — the layout of the linear weight.
            return ext.unfold(0, taps, 1).transpose(1, 2).reshape(len(x), -1)

        return self._ridge([(window(x), y) for x, y in seqs], alphas)

    @torch.no_grad()
    def set_linear(self, w: Tensor, b: Tensor) -> None:
        """The linear path at (w, b) and the recurrent path at zero output, so training
        refines a model that already fits."""
        assert self.linear is not None
        self.linear.weight.copy_(w)
        self.linear.bias.copy_(b)
        self.fc2.weight.zero_()
        self.fc2.bias.zero_()

    @torch.no_grad()
    def refit_output(self, seqs: list[tuple[np.ndarray, np.ndarray]], alpha: float = 1e-3) -> None:
        """FC2 at the ridge solution on FC1's outputs over these sequences (each run from the
        zero state), the rest as it is: the data-efficient first step of fine-tuning, since a
        trained net's features mostly still hold on a sibling tail while its read-out does not.
        The paper net only (no linear path)."""
        assert self.linear is None
        self.eval()

        def fc1_outputs(x: np.ndarray) -> Tensor:
            xn = self.normalise_x(torch.as_tensor(x, dtype=torch.float32)[None])
            h0 = self.zero_state(1)
            out, _ = self.rnn(xn, h0 if self.spec.cell == "lstm" else h0[0])
            return self.fc1(out)[0]

        ((w, b),) = self._ridge([(fc1_outputs(x), y) for x, y in seqs], [alpha])
        self.fc2.weight.copy_(w)
        self.fc2.bias.copy_(b)

    def _ridge(
        self, rows: list[tuple[Tensor, np.ndarray]], alphas: Sequence[float]
    ) -> list[tuple[Tensor, Tensor]]:
        """(weight [O, N], bias [O]) of the ridge fit from features [T, N] to each sequence's
        normalised outputs for each penalty (per sample, on the weights, not the bias)."""
        n = rows[0][0].shape[1] + 1
        gram = torch.zeros(n, n, dtype=torch.float64)
        cross = torch.zeros(n, self.n_out, dtype=torch.float64)
        count = 0
        for features, y in rows:
            a = torch.cat([features.double(), torch.ones(len(features), 1, dtype=torch.float64)], 1)
            gram += a.T @ a
            cross += a.T @ self.normalise_y(torch.as_tensor(y, dtype=torch.float32)).double()
            count += len(features)
        eye = torch.eye(n, dtype=torch.float64)
        eye[-1, -1] = 0.0
        out = []
        for alpha in alphas:
            w = torch.linalg.solve(gram + alpha * count * eye, cross)
            out.append((w[:-1].T.float(), w[-1].float()))
        return out

    def _cell_inputs(self, xn: Tensor) -> Tensor:
        """Cell inputs [1, T, F + P] of one normalised sequence [1, T, F] from the zero state."""
        if self.n_play == 0:
            return xn
        start = torch.zeros(1, self.n_play)
        zs, _ = play_sequence(xn.repeat(1, 1, len(self.spec.play)), self.play_r, start)
        return torch.cat([xn, zs], 2)

    @torch.no_grad()
    def play_history(self, x: np.ndarray) -> np.ndarray:
        """[n, P]: row i is the play operators' state tick i of x [n, F] starts from, having
        run from the zero state at row 0 (what a stream cut at row i inherits)."""
        xn = self.normalise_x(torch.as_tensor(x, dtype=torch.float32)[None])
        zs = self._cell_inputs(xn)[0, :, self.n_in :]
        return torch.cat([torch.zeros(1, self.n_play), zs[:-1]], 0).double().numpy()

    def forward_normalised(
        self, xn: Tensor, state: tuple[Tensor, ...]
    ) -> tuple[Tensor, tuple[Tensor, ...]]:
        """Normalised in, normalised out: what the training loss sees.

        The state is [cell | memory]; with one tick (the streaming graph) everything stays in
        [B, 1, ·] so the exported graph is a short chain of ops, no loop.
        """
        hidden, n_play = self.spec.hidden, self.n_play
        steps, batch = xn.shape[1], xn.shape[0]
        h0, memory = state[0], None
        if self.n_memory:
            h0, memory = torch.split(state[0], [hidden, self.n_memory], dim=2)
        if memory is None or n_play == 0:
            inp = xn
        elif steps == 1:
            z0 = memory[..., memory.shape[2] - n_play :].reshape(batch, 1, n_play)
            xr = torch.cat([xn] * len(self.spec.play), 2)
            z = torch.maximum(xr - self.play_r, torch.minimum(xr + self.play_r, z0))
            inp = torch.cat([xn, z], 2)
        else:
            z0 = memory[0, :, memory.shape[2] - n_play :]
            zs, _ = play_sequence(xn.repeat(1, 1, len(self.spec.play)), self.play_r, z0)
            # The exporter's Loop output has no known rank: state it for the Concat.
            inp = torch.cat([xn, zs.reshape(batch, steps, n_play)], 2)
        if self.spec.cell == "lstm":
            # The paper's net must export as before (no Slice): `tailctl.ppc.lean` folds it.
            c0 = state[1] if memory is None else state[1][..., :hidden]
            out, (h, c) = self.rnn(inp, (h0, c0))
        else:
            out, h = self.rnn(inp, h0)
        y = self.fc2(self.drop(self.fc1(out)))
        if memory is None:  # the paper's net: the state is the cell's alone
            return y, ((h, c) if self.spec.cell == "lstm" else (h,))
        if self.linear is not None:
            y_lin, memory = self._linear_path(inp, memory)
            y = y + y_lin
        else:
            memory = inp[:, -1:, inp.shape[2] - n_play :].reshape(1, batch, n_play)
        # c carries the same memory as h (read from h only): one Concat, no zeros to make.
        if self.spec.cell == "lstm":
            return y, (torch.cat([h, memory], 2), torch.cat([c, memory], 2))
        return y, (torch.cat([h, memory], 2),)

    def _linear_path(self, inp: Tensor, line: Tensor) -> tuple[Tensor, Tensor]:
        """(FIR output [B, T, O], new history [1, B, L]) from cell inputs [B, T, G] and the
        history [1, B, L] of the last taps − 1 of them, oldest first."""
        assert self.linear is not None
        batch, steps, n_feat = inp.shape
        if steps == 1:  # one tick (the streaming graph): a window, one MatMul
            window = torch.cat([line.reshape(batch, 1, self.n_line), inp], 2)
            new = window[..., n_feat:].reshape(1, batch, self.n_line)
            return self.linear(window), new
        ext = torch.cat([line.reshape(batch, -1, n_feat), inp], 1)
        kernel = self.linear.weight.reshape(self.n_out, self.spec.taps, n_feat).transpose(1, 2)
        y = F.conv1d(ext.transpose(1, 2), kernel, self.linear.bias).transpose(1, 2)
        return y, ext[:, 1 - self.spec.taps :].reshape(1, batch, self.n_line)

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
