"""PNG figures of the twin's characterisation runs (matplotlib, headless Agg backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from tailctl.sim.experiments import (
    HysteresisResult,
    StepResult,
    WorkspaceResult,
)


def _save(fig: plt.Figure, path: str | Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_step(result: StepResult, path: str | Path) -> None:
    a = result.arrays
    fig, (ax_p, ax_tip) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    ax_p.plot(a["t"], a["kpa"][:, result.channel], label=f"channel {result.channel} (sensor)")
    ax_p.axhline(result.final_kpa, ls=":", c="grey")
    ax_p.set_ylabel("pressure (kPa abs)")
    ax_p.set_title(f"inflate step, channel {result.channel}: t90 = {result.t90_s:.2f} s")
    ax_p.legend()
    ax_tip.plot(a["t"], a["tip"][:, 0], label="tip y")
    ax_tip.plot(a["t"], a["tip"][:, 1], label="tip z")
    ax_tip.set_xlabel("time (s)")
    ax_tip.set_ylabel("tip (mm)")
    ax_tip.legend()
    _save(fig, path)


def plot_workspace(result: WorkspaceResult, path: str | Path) -> None:
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(result.mocap[:, 1], result.mocap[:, 2], ".", ms=1.5, alpha=0.5, label="mocap tip Q")
    theta = np.linspace(0, 2 * np.pi, 200)
    r = result.diameter_mm / 2
    cy, cz = result.centre_mm
    ax.plot(cy + r * np.cos(theta), cz + r * np.sin(theta), "b-", lw=1.2)
    ax.set_title(f"workspace: circumscribed circle Ø {result.diameter_mm:.0f} mm")
    ax.set_xlabel("Y (mm)")
    ax.set_ylabel("Z (mm)")
    ax.set_aspect("equal")
    ax.legend(loc="upper right")
    _save(fig, path)


def plot_hysteresis(result: HysteresisResult, path: str | Path) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.5))
    rates = {"horizontal": result.horizontal_pct, "vertical": result.vertical_pct}
    for ax, (name, (drive, displacement, _)) in zip(axes, result.loops.items(), strict=True):
        ax.plot(drive, displacement, lw=0.8)
        ax.set_title(f"{name}: hysteresis rate {rates[name]:.1f} %")
        ax.set_xlabel("measured drive pressure (kPa)")
        ax.set_ylabel("tip displacement (mm)")
    _save(fig, path)
