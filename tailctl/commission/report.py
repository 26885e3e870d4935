"""``DIR/report.md``: what was commissioned, how each stage went, and whether it is good.

For a person: the stages with their wall times and commands, the pre-check's figures with
the pressures against their set-points for one step per channel, each net's test RMSE
beside its linear FIR (from each exported ``<name>.json``'s ``baseline``) with the FK's test
fit, and the tracking runs with their thresholds. The last line is the config line that
deploys the models and whether every figure met its threshold. matplotlib (the ``sim``
extra) is imported here only; without it the report is written without plots and says so.
"""

from __future__ import annotations

import importlib.util
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from tailctl.commission import stages, verify
from tailctl.commission.workdir import Workdir

PLOTS = "plots"


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_steps(probe: Path, path: Path) -> Path:
    """Pressure against its set-point, one step per channel (the camera probe's steps)."""
    plt = _pyplot()
    with np.load(probe) as z:
        t, kpa, target, start = z["t_s"], z["kpa"], z["setpoint_kpa"], z["start_kpa"]
    fig, axes = plt.subplots(2, 5, figsize=(13, 5), sharex=True, sharey=True)
    for k, ax in enumerate(axes.flat):
        ax.plot(t, kpa[:, k], lw=1, label="measured")
        ax.axhline(target[k], color="k", ls="--", lw=1, label="set-point")
        ax.axhline(start[k], color="grey", ls=":", lw=1)
        ax.set_title(f"channel {k}", fontsize=9)
        if k >= 5:
            ax.set_xlabel("s")
    axes[0, 0].set_ylabel("kPa abs")
    axes[1, 0].set_ylabel("kPa abs")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def fk_fit(models: Path, data: Path) -> tuple[np.ndarray, np.ndarray]:
    """The FK's tip over the first test set of ``data`` beside the camera's, streamed tick
    by tick from the zero state as the daemon runs it."""
    from tailctl.learn.dataset import Dataset
    from tailctl.ppc.chain import net_stream
    from tailctl.ppc.pipeline import load_models

    ds = Dataset.load(data)
    test = ds.sets[ds.test[0]]
    stream = net_stream(load_models(models).nets["fk"])
    out = np.empty_like(test.tip)
    for i, p in enumerate(test.kpa):
        (y,) = stream.step({"x": p.astype(np.float32).reshape(1, 1, -1)})
        out[i] = y.reshape(-1)
    return test.tip, out


def plot_fk(tip: np.ndarray, fk: np.ndarray, path: Path) -> Path:
    plt = _pyplot()
    t = np.arange(len(tip)) * 0.02
    fig, axes = plt.subplots(2, 1, figsize=(11, 5), sharex=True)
    for i, ax in enumerate(axes):
        ax.plot(t, tip[:, i], "k", lw=1, label="camera")
        ax.plot(t, fk[:, i], lw=1, label="FK")
        ax.set_ylabel(f"{'YZ'[i]} (mm)")
    axes[0].legend(fontsize=8)
    axes[0].set_title("FK on the first test set (new data of this tail)", fontsize=9)
    axes[1].set_xlabel("s")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def versus_fir(models: Path) -> list[dict[str, Any]]:
    """Every exported net's test RMSE beside its FIR's, from its ``<name>.json``."""
    rows = []
    for meta_path in sorted(models.glob("*.json")):
        meta = json.loads(meta_path.read_text())
        base = meta.get("baseline") or {}
        if "test_rmse" not in meta or "test_rmse" not in base:
            continue
        for key, net in meta["test_rmse"].items():
            fir = base["test_rmse"].get(key)
            if fir is not None:
                rows.append({"net": meta["name"], "key": key, "net_rmse": net, "fir_rmse": fir})
    return rows


def plot_fir(rows: list[dict[str, Any]], path: Path) -> Path:
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    for ax, unit in zip(axes, ("mm", "kpa"), strict=True):
        mine = [r for r in rows if r["key"].endswith(unit)]
        x = np.arange(len(mine))
        ax.bar(x - 0.2, [r["net_rmse"] for r in mine], 0.4, label="net")
        ax.bar(x + 0.2, [r["fir_rmse"] for r in mine], 0.4, label="FIR")
        ax.set_xticks(x, [f"{r['net']} {r['key']}" for r in mine], rotation=30, fontsize=8)
        ax.set_ylabel(f"test RMSE ({'mm' if unit == 'mm' else 'kPa'})")
        ax.legend(fontsize=8)
    fig.suptitle("each net beside its linear FIR (0.64 s of its inputs)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _clock(seconds: float) -> str:
    return f"{seconds / 60:.1f} min" if seconds >= 60 else f"{seconds:.0f} s"


def markdown(lay: stages.Layout, wd: Workdir, plots: dict[str, str], why_no_plots: str) -> str:
    manifest = json.loads((lay.root / "commission.json").read_text())
    lines = [
        "# Commissioning report",
        "",
        f"Folder `{lay.root}`, fingerprint `{manifest['fingerprint']}`: "
        + ", ".join(f"{k} {v}" for k, v in manifest["identity"].items()),
        "",
        "## Stages",
        "",
        "| stage | wall time | finished | commands |",
        "|---|---|---|---|",
    ]
    total = 0.0
    for name in stages.ORDER:
        marker = wd.done(name) or {}
        total += marker.get("wall_s", 0.0)
        cmds = "<br>".join(f"`{c}`" for c in marker.get("commands", []))
        lines.append(
            f"| {name} | {_clock(marker.get('wall_s', 0.0))} | {marker.get('finished', '')} | "
            f"{cmds} |"
        )
    lines += ["", f"All stages: {_clock(total)} of wall time.", ""]
    if why_no_plots:
        lines += [f"No plots: {why_no_plots}.", ""]
    pre = (wd.done("precheck") or {}).get("figures", {})
    lines += ["## Pre-check", ""]
    for check in ("bus", "leak", "step"):
        got = pre.get(check, {})
        verdict = "PASS" if got.get("passed") else "FAIL"
        lines.append(f"- {check}: {verdict}, {got.get('summary', '')}")
        lines += [f"  - {p}" for p in got.get("problems", [])]
    lines.append(
        f"- camera: {pre.get('camera_frames')} frames in the first 2 s; its frame agrees "
        f"with the tail's axes (turned {pre.get('camera_turn_deg')}°, within ±45°)"
    )
    if "steps" in plots:
        lines += ["", f"![pressure against set-point, a step per channel]({plots['steps']})"]
    lines += ["", "## Nets against their FIR", ""]
    lines += ["| net | output | test RMSE | FIR | ratio |", "|---|---|---|---|---|"]
    for r in versus_fir(lay.models):
        lines.append(
            f"| {r['net']} | {r['key']} | {r['net_rmse']:.3g} | {r['fir_rmse']:.3g} | "
            f"{r['net_rmse'] / r['fir_rmse']:.2f} |"
        )
    report_json = lay.first_run / "report.json"
    if report_json.is_file():
        train = json.loads(report_json.read_text())
        lines += ["", f"`train all`: {_clock(train['total_seconds'])}; {lay.first_run}/report.md"]
    for key in ("fir", "fk"):
        if key in plots:
            lines += ["", f"![{key}]({plots[key]})"]
    rows = (wd.done("verify") or {}).get("figures", [])
    lines += [
        "",
        "## Tracking",
        "",
        "The default config with the new models, each path once from a fresh start, scored on "
        "the tip. Thresholds (issue 26): with the camera ≤ "
        f"{verify.THRESHOLDS['mocap']:g} % nRMSE on every path, without ≤ "
        f"{verify.THRESHOLDS['estimate']:g} %.",
        "",
        "| path | speed mm/s | camera | RMSE Y / Z mm | nRMSE % | threshold % | met |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['shape']} | {r['speed_mm_s']:g} | {verify.LABELS[r['feedback']]} | "
            f"{r['rmse_y_mm']:.2f} / {r['rmse_z_mm']:.2f} | {r['nrmse_pct']:.2f} | "
            f"{r['threshold_pct']:g} | {'yes' if r['met'] else 'NO'} |"
        )
    for r in rows:
        key = f"{r['shape']}_{r['feedback']}"
        if key in plots:
            lines += ["", f"![{key}]({plots[key]})"]
    lines += ["", verdict_line(lay, rows)]
    return "\n".join(lines) + "\n"


def verdict_line(lay: stages.Layout, rows: list[dict[str, Any]]) -> str:
    missed = [
        f"{r['shape']} {verify.LABELS[r['feedback']]} {r['nrmse_pct']:.2f} % > "
        f"{r['threshold_pct']:g} %"
        for r in rows
        if not r["met"]
    ]
    deploy = f"`ppc.models_dir: {lay.models}`"
    if not rows:
        return f"Deploy with {deploy}; tracking not verified."
    if missed:
        met = len(rows) - len(missed)
        return (
            f"Deploy with {deploy}: {met} of {len(rows)} figures met their threshold; "
            f"missed: {'; '.join(missed)}."
        )
    return f"Deploy with {deploy}: all {len(rows)} figures met their thresholds."


def write(lay: stages.Layout, wd: Workdir) -> tuple[Path, str]:
    """Plots into ``DIR/plots``, then ``DIR/report.md`` atomically (every figure read from
    the stage folders); returns its path and its last line."""
    plots: dict[str, str] = {}
    why = ""
    if importlib.util.find_spec("matplotlib") is None:
        why = "matplotlib is missing (pip install 'tailctl[sim]')"
    else:
        out = lay.root / PLOTS
        out.mkdir(exist_ok=True)
        probe = lay.root / "precheck" / "probe.npz"
        if probe.is_file():
            plots["steps"] = str(plot_steps(probe, out / "steps.png").relative_to(lay.root))
        rows = versus_fir(lay.models)
        if rows:
            plots["fir"] = str(plot_fir(rows, out / "nets_vs_fir.png").relative_to(lay.root))
        data = lay.root / "train" / "data.npz"
        if data.is_file():
            tip, fk = fk_fit(lay.models, data)
            plots["fk"] = str(plot_fk(tip, fk, out / "fk_test_fit.png").relative_to(lay.root))
        for png in sorted((lay.root / "verify").glob("*.png")):
            plots[png.stem] = str(png.relative_to(lay.root))
    text = markdown(lay, wd, plots, why)
    path = lay.root / "report.md"
    tmp = path.with_name(".report.md.tmp")
    with tmp.open("w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    return path, text.rstrip().splitlines()[-1]
