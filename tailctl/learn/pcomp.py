"""P-comp training (paper §III.D): a compensator E_T → ΔP that makes FK(IK(T) + ΔP) follow T.

The paper first finds, per trajectory, the ΔP that minimises the tracking error through the
frozen FK, then fits P-comp to those targets. Those targets are the wrong thing to fit: the
optimum over a whole trajectory looks ahead (a pressure moves the tip for many ticks after
it), and most of its 10 channels lie where the 2-D tip does not see them, so a causal net of
the tip error explains little of it. Measured on the 18 twin sets, through the FK of the
default recipe (its linear path): a FIR on E_T explained 1 % of the targets' variance, and
P-comp trained on them made its own FK-simulated tracking worse, 7.62 → 8.54 mm.

So P-comp is trained for what it is for: its own ΔP(E_T), fed through the frozen FK, scored
by the tip error left, with a small penalty on |ΔP| so that the directions the tip does not
see stay at zero. The pressures are clipped to their limits and ΔP to ±50 kPa on the way, so
nothing is learnt from pressures the valves cannot reach. The baseline, fitted the same way
on the same trajectories, is a linear FIR on the last 32 ticks of E_T.

The trajectories are the paper's shapes (circle, hexagon, square) at non-static (60–85 mm/s)
and quasi-static (12–17 mm/s) speeds (slow polygons dwell 1 s at three points per edge,
paper §IV.C), with radii, centres and phases drawn at random inside the workspace, plus
random smooth curves. Each is a long stream from the zero state; FK, IK and P-comp run over
it whole, as in the daemon.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from tailctl.learn.nets import SeqNet
from tailctl.learn.train import History
from tailctl.ppc import trajectories as tr

FAMILIES = ("circle", "hexagon", "square", "random")
MAX_DP_KPA = 50.0
FAST_SPEED = (60.0, 85.0)
SLOW_SPEED = (12.0, 17.0)


@dataclass(frozen=True)
class Workspace:
    """A disc in the Y–Z plane that the tail reaches comfortably (from recorded data)."""

    centre: tuple[float, float]
    radius_mm: float

    @classmethod
    def from_tips(cls, tip: np.ndarray, quantile: float = 0.8) -> Workspace:
        c = np.median(tip, axis=0)
        r = float(np.quantile(np.linalg.norm(tip - c, axis=1), quantile))
        return cls((float(c[0]), float(c[1])), r)


@dataclass(frozen=True)
class TrajectorySet:
    targets: np.ndarray  # [N, L, 2] mm
    family: np.ndarray  # [N] index into FAMILIES
    speed: np.ndarray  # [N] mm/s


def _window(path: np.ndarray, ticks: int, rng: np.random.Generator) -> np.ndarray:
    """``ticks`` rows of a closed path repeated as needed, from a random phase."""
    reps = math.ceil((ticks + len(path)) / len(path))
    start = int(rng.integers(0, len(path)))
    return np.tile(path, (reps, 1))[start : start + ticks]


def one_trajectory(
    family: str, ticks: int, ws: Workspace, speed: float, rng: np.random.Generator
) -> np.ndarray:
    """One target trajectory of a family, inside the workspace disc."""
    if family == "random":
        curve = tr.random_curve(
            rng,
            ticks * tr.TICK_S,
            ws.radius_mm,
            speed_mm_s=speed,
            wiggle_mm=rng.uniform(30.0, 80.0),
        )
        return curve + np.asarray(ws.centre)
    radius = rng.uniform(0.25, 0.9) * ws.radius_mm
    room = ws.radius_mm - radius
    angle, dist = rng.uniform(0, 2 * np.pi), room * math.sqrt(rng.random())
    centre = (ws.centre[0] + dist * math.cos(angle), ws.centre[1] + dist * math.sin(angle))
    if family == "circle":
        path = tr.circle(radius, speed, centre=centre, start_deg=rng.uniform(0, 360))
    else:
        sides = 6 if family == "hexagon" else 4
        rotation = rng.uniform(0, 360)
        if speed <= SLOW_SPEED[1]:
            # Quasi-static as in the paper §IV.C: three points per edge, 1 s at each.
            path = tr.quasi_static_polygon(
                sides, radius, speed, dwell_s=1.0, centre=centre, rotation_deg=rotation
            )
        else:
            path = tr.polygon(sides, radius, speed, centre=centre, rotation_deg=rotation)
    if rng.random() < 0.5:
        path = path[::-1]
    return _window(path, ticks, rng)


def make_trajectories(
    n: int, ticks: int, ws: Workspace, seed: int = 0, slow_fraction: float = 0.25
) -> TrajectorySet:
    """``n`` trajectories cycling through the families; a quarter quasi-static by default."""
    rng = np.random.default_rng([seed, 7])
    targets, family, speed = [], [], []
    for i in range(n):
        fam = i % len(FAMILIES)
        v = rng.uniform(*(SLOW_SPEED if rng.random() < slow_fraction else FAST_SPEED))
        targets.append(one_trajectory(FAMILIES[fam], ticks, ws, v, rng))
        family.append(fam)
        speed.append(v)
    return TrajectorySet(np.stack(targets), np.array(family), np.array(speed))


@torch.no_grad()
def run_batch(net: SeqNet, x: np.ndarray | torch.Tensor) -> torch.Tensor:
    """A frozen net over a batch of whole sequences [N, L, F] from the zero state."""
    net.eval()
    xt = torch.as_tensor(x, dtype=torch.float32)
    y, _ = net(xt, net.zero_state(xt.shape[0]))
    return y


@dataclass(frozen=True)
class Streams:
    """What P-comp trains on, per trajectory [N, L, ·]: the targets T, the IK's pressures
    P_md = IK(T), and the tip error E_T = T − FK(P_md) the daemon feeds P-comp."""

    targets: torch.Tensor
    p_md: torch.Tensor
    error: torch.Tensor


def ik_streams(fk: SeqNet, ik: SeqNet, trajs: TrajectorySet) -> Streams:
    target = torch.as_tensor(trajs.targets, dtype=torch.float32)
    p_md = run_batch(ik, target)
    return Streams(target, p_md, target - run_batch(fk, p_md))


#: E_T → ΔP (kPa) over whole streams [N, L, 2] → [N, L, C].
Compensator = Callable[[torch.Tensor], torch.Tensor]


def net_compensator(net: SeqNet) -> Compensator:
    return lambda error: net(error, net.zero_state(error.shape[0]))[0]


class FirCompensator(nn.Module):
    """The baseline: ΔP[i] = Σ_k W_k E_T[i − k] + b over the last ``taps`` ticks, on the
    net's normalisation (before the first tick the history repeats the first row, as in
    `tailctl.learn.baseline`). It starts at zero: no compensation."""

    def __init__(self, taps: int, x_mean: torch.Tensor, x_std: torch.Tensor, y_std: torch.Tensor):
        super().__init__()
        self.taps = taps
        self.register_buffer("x_mean", x_mean.clone())
        self.register_buffer("x_std", x_std.clone())
        self.register_buffer("y_std", y_std.clone())
        self.conv = nn.Conv1d(len(x_mean), len(y_std), taps)
        nn.init.zeros_(self.conv.weight)
        nn.init.zeros_(self.conv.bias)

    def forward(self, error: torch.Tensor) -> torch.Tensor:
        xn = ((error - self.x_mean) / self.x_std).transpose(1, 2)
        padded = torch.cat([xn[..., :1].expand(-1, -1, self.taps - 1), xn], 2)
        return self.conv(padded).transpose(1, 2) * self.y_std


@dataclass(frozen=True)
class ThroughFk:
    """How a compensator is fitted through the frozen FK. The rate, batch and penalty were
    measured on the twin's 18 sets with the default recipe's FK: 0.003 and 0.01 reached the
    same tracking (3.5 / 3.4 mm from 5.8), and a penalty of 1e-3 on (ΔP / 10 kPa)² left
    ΔP at 1.3 kPa RMS where the unpenalised optimum through the same FK reaches 8.4."""

    lr: float = 0.003
    batch: int = 20  # trajectories per step
    max_epochs: int = 25
    patience: int = 8
    max_seconds: float = 150.0
    penalty: float = 1e-3
    dp_scale_kpa: float = 10.0
    clip: float = 1.0
    p_limits: tuple[float | torch.Tensor, float | torch.Tensor] = (40.0, 210.0)  # per channel
    max_dp: float = MAX_DP_KPA
    seed: int = 0


def _compensated_tip(
    fk: SeqNet, s: Streams, idx: np.ndarray, comp: Compensator, cfg: ThroughFk
) -> tuple[torch.Tensor, torch.Tensor]:
    """(the FK's normalised tip with the compensator's ΔP, that ΔP) on trajectories ``idx``."""
    dp = comp(s.error[idx])
    lo, hi = (torch.as_tensor(v, dtype=s.p_md.dtype) for v in cfg.p_limits)
    p = torch.clamp(s.p_md[idx] + torch.clamp(dp, -cfg.max_dp, cfg.max_dp), lo, hi)
    yn, _ = fk.forward_normalised(fk.normalise_x(p), fk.zero_state(len(idx)))
    return yn, dp


def tracking_mm(
    fk: SeqNet, s: Streams, idx: np.ndarray, comp: Compensator | None, cfg: ThroughFk
) -> np.ndarray:
    """RMSE (mm) per axis of the FK's tip against the targets, pooled over ``idx``, with the
    compensator's ΔP (None: the IK's pressures alone)."""
    with torch.no_grad():
        if comp is None:
            tip = run_batch(fk, s.p_md[idx])
        else:
            yn, _ = _compensated_tip(fk, s, idx, comp, cfg)
            tip = yn * fk.y_std + fk.y_mean
        return torch.sqrt(((tip - s.targets[idx]) ** 2).mean(dim=(0, 1))).double().numpy()


def fit_through_fk(
    module: nn.Module,
    comp: Compensator,
    fk: SeqNet,
    s: Streams,
    fit_idx: np.ndarray,
    val_idx: np.ndarray,
    cfg: ThroughFk,
    log: Callable[[str], None] = print,
    label: str = "pcomp",
) -> History:
    """Adam on the tracking error through the frozen FK plus the ΔP penalty; the best state on
    validation (tracking alone) is kept, so the compensator as it started (no compensation,
    or the net fine-tuning starts from) stays unless training beats it."""
    for p in fk.parameters():
        p.requires_grad_(False)
    fk.eval()
    t_norm = fk.normalise_y(s.targets)

    def val_mse() -> float:
        module.eval()
        with torch.no_grad():
            yn, _ = _compensated_tip(fk, s, val_idx, comp, cfg)
            return float(((yn - t_norm[val_idx]) ** 2).mean())

    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng([cfg.seed, 13])
    opt = torch.optim.Adam(module.parameters(), lr=cfg.lr)
    hist = History(lr=cfg.lr, planned_epochs=cfg.max_epochs)
    hist.best_val = val_mse()
    best = copy.deepcopy(module.state_dict())
    log(f"{label} epoch   0  as it starts  val {hist.best_val:.4f}")
    t0 = time.monotonic()
    while hist.epochs < cfg.max_epochs:
        module.train()
        order = rng.permutation(fit_idx)
        total = 0.0
        for b in range(0, len(order), cfg.batch):
            idx = order[b : b + cfg.batch]
            yn, dp = _compensated_tip(fk, s, idx, comp, cfg)
            track = ((yn - t_norm[idx]) ** 2).mean()
            loss = track + cfg.penalty * ((dp / cfg.dp_scale_kpa) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(module.parameters(), cfg.clip)
            opt.step()
            total += float(track.detach()) * len(idx)
        hist.epochs += 1
        hist.train.append(total / len(order))
        hist.val.append(val_mse())
        hist.seconds = time.monotonic() - t0
        mark = ""
        if hist.val[-1] < hist.best_val:
            hist.best_val, hist.best_epoch, mark = hist.val[-1], hist.epochs, " *"
            best = copy.deepcopy(module.state_dict())
        log(
            f"{label} epoch {hist.epochs:3d}  train {hist.train[-1]:.4f}  val {hist.val[-1]:.4f}"
            f"  {hist.seconds:6.1f} s{mark}"
        )
        if hist.epochs - hist.best_epoch >= cfg.patience:
            hist.stopped = f"no better validation in {cfg.patience} epochs"
            break
        if hist.seconds >= cfg.max_seconds:
            hist.stopped = f"time budget {cfg.max_seconds:.0f} s"
            break
    else:
        hist.stopped = f"{cfg.max_epochs} epochs (max)"
    module.load_state_dict(best)
    module.eval()
    log(
        f"{label} done: best val {hist.best_val:.4f} at epoch {hist.best_epoch} "
        f"({hist.stopped}, {hist.seconds:.1f} s)"
    )
    return hist
