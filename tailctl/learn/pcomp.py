"""P-comp training targets (paper §III.D): the ΔP that makes FK(IK(T) + ΔP) follow T.

ΔP cannot be measured, so it is found by gradient descent through the frozen FK net:
minimise the mean ‖FK(IK(T) + ΔP) − T‖² over a trajectory, |ΔP| ≤ 50 kPa (and IK(T) + ΔP
within the pressure limits), Adam, until the loss falls below 1e-4 (in units of FK's output
std, i.e. ~1 % of the tip spread) or after 100 epochs. The trajectories are the paper's
shapes (circle, hexagon, square) at non-static (60–85 mm/s) and quasi-static (12–17 mm/s)
speeds (slow polygons dwell 1 s at three points per edge, paper §IV.C), with radii, centres
and phases drawn at random inside the workspace, plus random smooth curves. Each trajectory
is a long stream from the zero state, cut into sequences of `SEQUENCE_TICKS` for counting;
FK and IK run over it whole, as in the daemon.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from tailctl.learn.nets import SeqNet
from tailctl.ppc import trajectories as tr

FAMILIES = ("circle", "hexagon", "square", "random")
MAX_DP_KPA = 50.0
LOSS_TOL = 1e-4
SEQUENCE_TICKS = 32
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

    @property
    def sequences(self) -> int:
        return self.targets.shape[0] * (self.targets.shape[1] // SEQUENCE_TICKS)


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
class DeltaP:
    dp: np.ndarray  # [N, L, 10] kPa
    p_md: np.ndarray  # [N, L, 10] IK(T)
    error: np.ndarray  # [N, L, 2] E_T = T − FK(IK(T)), the P-comp input
    loss_start: np.ndarray  # [N] per trajectory, FK-std units
    loss_end: np.ndarray  # [N]
    epochs: list[int]  # per batch


def optimise_batch(
    fk: SeqNet,
    p_md: torch.Tensor,
    target: torch.Tensor,
    p_limits: tuple[float, float],
    max_dp: float = MAX_DP_KPA,
    lr: float = 1.0,
    epochs: int = 100,
    tol: float = LOSS_TOL,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]:
    """(ΔP, loss per trajectory at the start, at the end, epochs run) for one batch."""
    for p in fk.parameters():
        p.requires_grad_(False)
    fk.eval()
    lo = torch.clamp(p_limits[0] - p_md, min=-max_dp)
    hi = torch.clamp(p_limits[1] - p_md, max=max_dp)
    dp = torch.zeros_like(p_md, requires_grad=True)
    opt = torch.optim.Adam([dp], lr=lr)
    tn = fk.normalise_y(target)
    zero = fk.zero_state(p_md.shape[0])

    def per_traj() -> torch.Tensor:
        yn, _ = fk.forward_normalised(fk.normalise_x(p_md + dp), zero)
        return ((yn - tn) ** 2).mean(dim=(1, 2))

    start = per_traj().detach()
    ran = 0
    while ran < epochs:
        loss = per_traj().mean()
        if loss.item() < tol:
            break
        opt.zero_grad()
        loss.backward()
        opt.step()
        with torch.no_grad():
            dp.copy_(torch.maximum(torch.minimum(dp, hi), lo))
        ran += 1
    end = per_traj().detach()
    return dp.detach(), start, end, ran


def delta_p_targets(
    fk: SeqNet,
    ik: SeqNet,
    trajs: TrajectorySet,
    p_limits: tuple[float, float] = (40.0, 210.0),
    batch: int = 60,
    log: Callable[[str], None] = print,
    lr: float = 1.0,
    epochs: int = 100,
) -> DeltaP:
    """ΔP for every trajectory, in batches; logs progress per batch."""
    n = trajs.targets.shape[0]
    dps, pmds, errs, l0, l1, eps = [], [], [], [], [], []
    t0 = time.monotonic()
    for b in range(0, n, batch):
        target = torch.as_tensor(trajs.targets[b : b + batch], dtype=torch.float32)
        p_md = run_batch(ik, target)
        t_md = run_batch(fk, p_md)
        dp, start, end, ran = optimise_batch(fk, p_md, target, p_limits, lr=lr, epochs=epochs)
        dps.append(dp.numpy())
        pmds.append(p_md.numpy())
        errs.append((target - t_md).numpy())
        l0.append(start.numpy())
        l1.append(end.numpy())
        eps.append(ran)
        log(
            f"dP batch {b // batch + 1}/{math.ceil(n / batch)}: loss {float(start.mean()):.4f}"
            f" -> {float(end.mean()):.4f} in {ran} epochs ({time.monotonic() - t0:.0f} s)"
        )
    return DeltaP(
        np.concatenate(dps).astype(np.float64),
        np.concatenate(pmds).astype(np.float64),
        np.concatenate(errs).astype(np.float64),
        np.concatenate(l0),
        np.concatenate(l1),
        eps,
    )
