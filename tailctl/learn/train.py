"""Training a `SeqNet` so that it is valid when run streaming, tick by tick from a reset.

Truncated back-propagation through time with the state carried: every training set is cut
into streams (at a random offset each epoch) that start from the zero state, as the daemon's
nets do after a reset; a batch of streams is walked in short windows, the state detached but
carried from one window to the next. Validation and test run each held-out sequence whole
from the zero state, i.e. exactly the streaming computation. Adam with gradient clipping and
early stopping on the validation loss, the best weights kept. Two schedules
(``NetSpec.schedule``): ``plateau``, the paper's (Table I's rate, halved on a plateau, a
clock); ``auto`` (`tailctl.learn.schedule`), the rate found by a range test, the epochs
planned from the data, a warm-up and a cosine decay, and a validation spike (above `SPIKE` ×
the best) puts the best weights back and halves the rate.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from tailctl.learn import schedule
from tailctl.learn.nets import SeqNet

Pair = tuple[np.ndarray, np.ndarray]
Log = Callable[[str], None]
LINEAR_LR_FACTOR = 0.01
#: Ridge penalties the linear path's start is chosen from, on validation.
RIDGE_ALPHAS = (1e-3, 1e-2, 0.1, 1.0, 10.0)
#: A validation loss above this many times the best is a spike (issue 25's criterion).
SPIKE = 3.0
#: The paper schedule's clock, when none is given (the ``auto`` schedule plans epochs instead
#: and is stopped by a clock only when one is given).
PLATEAU_SECONDS = 120.0


@dataclass(frozen=True)
class TrainConfig:
    """Training streams start from the play state their set's history built
    (`SeqNet.play_history`); patience is long enough for the slow plateaus of long streams."""

    max_epochs: int = 200
    patience: int = 30
    lr_patience: int = 10
    stream_ticks: int = 1000
    window_ticks: int = 50
    batch: int = 16
    clip: float = 1.0
    max_seconds: float | None = None  # None: PLATEAU_SECONDS for ``plateau``, none for ``auto``
    seed: int = 0
    lr: float | None = None  # None: the net's rate (``auto``: found, the net's is the ceiling)
    ticks: float | None = None  # ``auto``: training ticks seen over the run; None: the net's
    input_noise: float = 0.0  # std of Gaussian noise on the normalised inputs in training
    # Fine-tuning: the net as given is the first candidate (training must beat it on
    # validation to replace it), and its linear path is not refitted.
    keep_start: bool = False


@dataclass
class History:
    epochs: int = 0
    best_epoch: int = 0
    best_val: float = math.inf
    seconds: float = 0.0
    val: list[float] = field(default_factory=list)
    train: list[float] = field(default_factory=list)
    stopped: str = ""
    lr: float = 0.0  # the peak rate trained at
    planned_epochs: int = 0
    spikes: int = 0  # validation spikes rolled back


def _streams(seqs: Sequence[Pair], length: int, rng: np.random.Generator) -> Pair:
    """Cut every sequence into equal streams [S, length, ·] from a random first offset."""
    xs, ys = [], []
    for x, y in seqs:
        n = len(x)
        if n < length:
            xs.append(x[None])
            ys.append(y[None])
            continue
        # A fresh cut every epoch, so stream starts (from the zero state) fall everywhere.
        start = int(rng.integers(0, min(length, n - length + 1)))
        k = (n - start) // length
        xs.append(x[start : start + k * length].reshape(k, length, -1))
        ys.append(y[start : start + k * length].reshape(k, length, -1))
    common = min(a.shape[1] for a in xs)
    return (
        np.concatenate([a[:, :common] for a in xs]),
        np.concatenate([a[:, :common] for a in ys]),
    )


def _tensor(a: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(a, dtype=torch.float32)


@torch.no_grad()
def stream_mse(
    net: SeqNet,
    seqs: Sequence[Pair],
    scored_from: Sequence[int] = (),
    weight: torch.Tensor | None = None,
) -> float:
    """Normalised MSE over whole sequences run from the zero state (the streaming mode),
    sequence i scored from row ``scored_from[i]`` on (0 when not given), the error mapped
    through ``weight`` [O, O] when given (the loss `fit` trains on)."""
    net.eval()
    total, count = 0.0, 0
    for i, (x, y) in enumerate(seqs):
        first = scored_from[i] if scored_from else 0
        yn, _ = net.forward_normalised(net.normalise_x(_tensor(x)[None]), net.zero_state(1))
        err = yn[0, first:] - net.normalise_y(_tensor(y[first:]))
        if weight is not None:
            err = err @ weight
        total += float((err**2).sum())
        count += err.numel()
    return total / max(count, 1)


@torch.no_grad()
def stream_rmse(net: SeqNet, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Per-output RMSE in physical units of one whole sequence run from the zero state."""
    pred = net.run(x)
    return np.sqrt(np.mean((pred - y) ** 2, axis=0))


def fit(
    net: SeqNet,
    train: Sequence[Pair],
    val: Sequence[Pair],
    cfg: TrainConfig,
    log: Log = print,
    label: str = "",
    val_from: Sequence[int] = (),
    output_weight: np.ndarray | None = None,
) -> History:
    """Train ``net`` on ``train``; validate on ``val`` (each scored from ``val_from[i]``, so a
    validation part can run as the continuation of its set, as the daemon would see it).
    ``output_weight`` [O, O]: train and validate on the error mapped through it
    (`tailctl.learn.observable.loss_matrix`); None: plain MSE."""
    weight = None if output_weight is None else _tensor(output_weight)

    def score(seqs: Sequence[Pair], scored_from: Sequence[int] = ()) -> float:
        return stream_mse(net, seqs, scored_from, weight)

    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    auto = net.spec.schedule == "auto"
    lr = cfg.lr or net.spec.lr
    linear = list(net.linear.parameters()) if net.linear is not None else []
    rest = [p for p in net.parameters() if all(p is not q for q in linear)]

    def adam(rate: float) -> torch.optim.Adam:
        # The linear path starts at its ridge solution; at the cell's rate its 10³ weights
        # would leave it in a few steps (measured: validation 0.02 → 0.6 after one epoch).
        groups = [{"params": rest}, {"params": linear, "lr": rate * LINEAR_LR_FACTOR}]
        return torch.optim.Adam([g for g in groups if g["params"]], lr=rate)

    opt = adam(lr)
    hist = History()
    if net.linear is not None and not cfg.keep_start:
        # The ridge start's penalty is chosen on validation (measured: on 2 sets of one tail
        # 0.1 beats 1e-3, test 2.45 / 2.80 mm against 2.91 / 3.54), and that start is a
        # candidate too: training must beat it to replace it.
        starts = net.linear_starts(list(train), RIDGE_ALPHAS)
        scores = []
        for w, b in starts:
            net.set_linear(w, b)
            scores.append(score(val, val_from))
        pick = int(np.argmin(scores))
        net.set_linear(*starts[pick])
        hist.best_val = scores[pick]
        tried = ", ".join(f"{a:g}: {v:.4f}" for a, v in zip(RIDGE_ALPHAS, scores, strict=True))
        log(
            f"{label} epoch   0  linear path at its ridge solution, penalty "
            f"{RIDGE_ALPHAS[pick]:g}  val {hist.best_val:.4f}  (val by penalty {tried})"
        )
    elif cfg.keep_start:
        hist.best_val = score(val, val_from)
        log(f"{label} epoch   0  the net fine-tuning starts from  val {hist.best_val:.4f}")
        if net.linear is None:
            kept = {k: v.clone() for k, v in net.state_dict().items()}
            net.refit_output(list(train))
            refit = score(val, val_from)
            better = refit < hist.best_val
            log(
                f"{label} epoch   0  read-out refitted to this data  val {refit:.4f}"
                + ("  (kept)" if better else "  (not better: the start stays)")
            )
            if better:
                hist.best_val = refit
            else:
                net.load_state_dict(kept)
    best_state = {k: v.clone() for k, v in net.state_dict().items()}
    t_start = time.monotonic()
    # Each row carries the play state it starts from, so a stream cut anywhere inherits the
    # hysteresis its set's history built (the cell state still starts at zero).
    rows = [(np.concatenate([x, net.play_history(x)], axis=1), y) for x, y in train]

    def step(loss: torch.Tensor) -> None:
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.clip)
        opt.step()

    def epoch_losses() -> _Windows:
        net.train()
        return _Windows(net, *_streams(rows, cfg.stream_ticks, rng), cfg, rng, weight)

    epochs, patience, max_seconds = cfg.max_epochs, cfg.patience, cfg.max_seconds
    if auto:
        ticks = cfg.ticks or net.spec.ticks
        epochs = schedule.planned_epochs(sum(len(x) for x, _ in train), cfg.max_epochs, ticks)
        # A quarter of the plan without a better validation: the cosine is not going to help.
        patience = min(cfg.patience, max(8, epochs // 4))
        if cfg.lr is None:
            lr, _ = schedule.find_lr(net, opt, epoch_losses(), step, net.spec.lr)
        log(
            f"{label} schedule: {epochs} epochs planned ({ticks:.3g} training ticks seen), "
            f"peak lr {lr:.3g}" + ("" if cfg.lr else f" (range test, ceiling {net.spec.lr:g})")
        )
    elif max_seconds is None:
        max_seconds = PLATEAU_SECONDS
    hist.lr, hist.planned_epochs = lr, epochs
    peak = lr
    opt = adam(lr)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=cfg.lr_patience)
    scale = [g["lr"] / lr for g in opt.param_groups]
    for epoch in range(1, epochs + 1):
        losses = []
        batches = epoch_losses()
        for k, loss in enumerate(batches):
            if auto:  # per step, so the warm-up is smooth within the first epochs
                f = schedule.rate_factor(epoch - 1 + k / max(len(batches), 1), epochs)
                for g, sc in zip(opt.param_groups, scale, strict=True):
                    g["lr"] = peak * f * sc
            step(loss)
            losses.append(loss.item())
        val_mse = score(val, val_from)
        if not auto:
            sched.step(val_mse)
        hist.epochs = epoch
        hist.train.append(float(np.mean(losses)) if losses else math.nan)
        hist.val.append(val_mse)
        elapsed = time.monotonic() - t_start
        mark = ""
        if val_mse < hist.best_val:
            hist.best_val, hist.best_epoch = val_mse, epoch
            best_state = {k: v.clone() for k, v in net.state_dict().items()}
            mark = " *"
        elif auto and not val_mse <= SPIKE * hist.best_val:
            # Diverging: back to the best weights, fresh moments, half the rate.
            net.load_state_dict(best_state)
            peak *= 0.5
            opt = adam(peak)
            sched = torch.optim.lr_scheduler.ReduceLROnPlateau(
                opt, factor=0.5, patience=cfg.lr_patience
            )
            hist.spikes += 1
            mark = f"  spike (> {SPIKE:g} x best): epoch {hist.best_epoch}'s weights, lr x 0.5"
        log(
            f"{label} epoch {epoch:3d}  train {hist.train[-1]:.4f}  val {val_mse:.4f}  "
            f"lr {opt.param_groups[0]['lr']:.4g}  {elapsed:5.1f} s{mark}"
        )
        if epoch - hist.best_epoch >= patience:
            hist.stopped = f"early stop: no better validation for {patience} epochs"
            break
        if max_seconds is not None and elapsed > max_seconds:
            hist.stopped = f"time budget {max_seconds:.0f} s reached"
            break
    else:
        hist.stopped = f"{epochs} epochs" + (" (planned)" if auto else " (max)")
    net.load_state_dict(best_state)
    net.eval()
    hist.seconds = time.monotonic() - t_start
    log(
        f"{label} done: best val {hist.best_val:.4f} at epoch {hist.best_epoch} "
        f"({hist.stopped}, {hist.seconds:.1f} s)"
    )
    return hist


class _Windows:
    """The training windows of one epoch as losses, one per optimiser step, with their count
    (for the schedule's progress within the epoch)."""

    def __init__(
        self,
        net: SeqNet,
        xs: np.ndarray,
        ys: np.ndarray,
        cfg: TrainConfig,
        rng: np.random.Generator,
        weight: torch.Tensor | None,
    ) -> None:
        self.net, self.xs, self.ys, self.cfg, self.weight = net, xs, ys, cfg, weight
        self.order = rng.permutation(len(xs))
        per_stream = max(xs.shape[1] - net.warmup, 1)
        self.count = math.ceil(len(xs) / cfg.batch) * math.ceil(per_stream / cfg.window_ticks)

    def __len__(self) -> int:
        return self.count

    def __iter__(self) -> Iterator[torch.Tensor]:
        net, cfg = self.net, self.cfg
        for b in range(0, len(self.order), cfg.batch):
            idx = self.order[b : b + cfg.batch]
            xp = _tensor(self.xs[idx])
            xb = net.normalise_x(xp[..., : net.n_in])
            if cfg.input_noise:
                xb = xb + cfg.input_noise * torch.randn_like(xb)
            yb = net.normalise_y(_tensor(self.ys[idx]))
            state = net.start_state(xp[:, 0, net.n_in :])
            for w in range(0, xb.shape[1], cfg.window_ticks):
                pred, state = net.forward_normalised(xb[:, w : w + cfg.window_ticks], state)
                state = tuple(s.detach() for s in state)
                # A stream cut mid-set: no loss until the linear path's history is real.
                skip = max(net.warmup - w, 0)
                if skip >= pred.shape[1]:
                    continue
                err = pred[:, skip:] - yb[:, w + skip : w + cfg.window_ticks]
                if self.weight is not None:
                    err = err @ self.weight
                yield torch.mean(err**2)
