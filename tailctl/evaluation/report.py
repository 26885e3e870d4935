"""The evaluation report: Markdown tables, a JSON file and target-vs-achieved plots (PNG).

Tables follow the paper: Table III (RMSE Y, Z per shape, IK-only vs PPC, in FK-simulation
and closed loop), the reduction PPC vs IK-only, the hysteresis rate of the reciprocating
sweeps (§IV.E), IK LSTM vs GRU (§IV.D) and the two linear baselines.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tailctl.evaluation import scoring
from tailctl.evaluation.evaluate import (
    APERIODIC,
    NON_STATIC,
    QUASI_STATIC,
    SWEEPS,
    Run,
    hysteresis_pct,
)
from tailctl.ppc.feedback import SOURCES
from tailctl.ppc.trajectories import TICK_S

#: The compensated modes whose gain over IK-only the report states.
AIMED = ("ppc", "ppc-ahead", "ppc-ikp")
#: The groups of shapes the feedback summary states apart.
KINDS = (
    ("non-static", NON_STATIC),
    ("quasi-static", QUASI_STATIC),
    ("non-repeating", (APERIODIC,)),
)
WHERE_TITLE = {
    "fk_sim": "FK-simulation (FK net as simulator)",
    "closed_loop": "Closed loop on the twin (daemon, real drivers, mock buses)",
}


def _label(row: dict[str, Any]) -> str:
    label = f"{row['mode']} (GRU)" if row["ik"] == "ik_gru" else str(row["mode"])
    if row.get("feedback", "off") != "off":
        label += f" + {row['feedback']}"
    if row.get("tail", "default") != "default":
        label += f" [{row['tail']}]"
    if row.get("noise", 0):
        label += f" (noise {row['noise']})"
    return label


def _open_loop(r: Run) -> bool:
    """The paper's comparison: no task-space feedback, the default twin, its first noise
    draw."""
    return r.feedback == "off" and r.tail == "default" and r.noise == 0


def feedback_summary(runs: Sequence[Run]) -> list[dict[str, Any]]:
    """Worst nRMSE of the feedback runs' mode per tail and feedback, non-static,
    quasi-static and non-repeating apart (the acceptance figures of the closed loop): over
    every noise draw, and the mean over the draws of each draw's worst."""
    modes = {r.mode for r in runs if r.feedback != "off"}
    out = []
    tails = sorted({r.tail for r in runs}, key=lambda t: (t != "default", t))
    for tail in tails:
        for feedback in SOURCES:
            for kind, shapes in KINDS:
                got = [
                    (r.noise, float(r.row()["nrmse_pct"]))
                    for r in runs
                    if r.where == "closed_loop"
                    and r.mode in modes
                    and r.tail == tail
                    and r.feedback == feedback
                    and r.case.shape in shapes
                ]
                if got:
                    per_draw: dict[int, float] = {}
                    for noise, v in got:
                        per_draw[noise] = max(v, per_draw.get(noise, v))
                    worsts = list(per_draw.values())
                    out.append(
                        {
                            "tail": tail,
                            "feedback": feedback,
                            "shapes": kind,
                            "worst_nrmse_pct": round(max(worsts), 2),
                            "mean_worst_nrmse_pct": round(float(np.mean(worsts)), 2),
                            "draws": len(per_draw),
                            "runs": len(got),
                        }
                    )
    return out


def reductions(runs: Sequence[Run], mode: str = "ppc") -> list[dict[str, Any]]:
    """``mode`` vs IK-only (LSTM) per place, shape and speed, on the non-static shapes."""
    by: dict[tuple[str, str, float], dict[str, tuple[float, float]]] = defaultdict(dict)
    for r in runs:
        if r.case.shape in NON_STATIC and r.ik != "ik_gru" and _open_loop(r):
            by[(r.where, r.case.shape, r.case.speed_mm_s)][r.mode] = scoring.rmse_yz(
                r.target, r.achieved
            )
    out = []
    for (where, shape, speed), modes in by.items():
        if "ik-only" in modes and mode in modes:
            out.append(
                {
                    "where": where,
                    "shape": shape,
                    "speed_mm_s": speed,
                    "mode": mode,
                    "reduction_pct": round(scoring.reduction_pct(modes["ik-only"], modes[mode]), 1),
                }
            )
    return out


def summary(runs: Sequence[Run]) -> dict[str, Any]:
    """Headline figures: worst PPC nRMSE, mean reductions, hysteresis rates."""
    result: dict[str, Any] = {}
    for where in ("fk_sim", "closed_loop"):
        mine = [r for r in runs if r.where == where and _open_loop(r)]
        if not mine:
            continue
        ppc = [r.row()["nrmse_pct"] for r in mine if r.mode == "ppc" and r.case.shape in NON_STATIC]
        red = {m: [x["reduction_pct"] for x in reductions(mine, m)] for m in AIMED}
        hyst = {
            f"{r.case.shape} {r.mode}": round(hysteresis_pct(r), 1)
            for r in mine
            if r.case.shape in SWEEPS
        }
        result[where] = {
            "ppc_nrmse_max_pct": round(max(ppc), 2) if ppc else None,
            **{
                f"{m.replace('-', '_')}_reduction_mean_pct": round(float(np.mean(red[m])), 1)
                if red[m]
                else None
                for m in AIMED
            },
            "hysteresis_pct": hyst,
        }
    fb = feedback_summary(runs)
    if fb:
        result["feedback"] = fb
    return result


def markdown(runs: Sequence[Run], bench: dict[str, Any] | None = None) -> str:
    lines = ["# PPC evaluation", ""]
    s = summary(runs)
    for where in ("fk_sim", "closed_loop"):
        if where not in s:
            continue
        figures = s[where]
        cuts = ", ".join(
            f"{m} {figures[m.replace('-', '_') + '_reduction_mean_pct']} %" for m in AIMED
        )
        lines.append(
            f"- **{WHERE_TITLE[where]}**: worst PPC nRMSE "
            f"{figures['ppc_nrmse_max_pct']} % of 200 mm; mean RMSE reduction vs "
            f"IK-only: {cuts}"
        )
    lines.append("")
    for where in ("fk_sim", "closed_loop"):
        rows = [r.row() for r in runs if r.where == where]
        if not rows:
            continue
        lines += [
            f"## {WHERE_TITLE[where]}",
            "",
            "| shape | mm/s | mode | RMSE Y mm | RMSE Z mm | nRMSE % |",
            "|---|---:|---|---:|---:|---:|",
        ]
        lines += [
            f"| {r['shape']} | {r['speed_mm_s']:g} | {_label(r)} | {r['rmse_y_mm']:.2f} | "
            f"{r['rmse_z_mm']:.2f} | {r['nrmse_pct']:.2f} |"
            for r in rows
            if r["shape"] not in SWEEPS
        ]
        lines += [
            "",
            "Reduction of the mean (Y, Z) RMSE vs IK-only (%):",
            "",
            "| shape | mm/s | " + " | ".join(AIMED) + " |",
            "|---|---:|" + "---:|" * len(AIMED),
        ]
        mine = [r for r in runs if r.where == where]
        red = {
            (x["shape"], x["speed_mm_s"], x["mode"]): x["reduction_pct"]
            for m in AIMED
            for x in reductions(mine, m)
        }
        for shape, speed in sorted({(k[0], k[1]) for k in red}):
            cells = " | ".join(str(red.get((shape, speed, m), "–")) for m in AIMED)
            lines.append(f"| {shape} | {speed:g} | {cells} |")
        # A report of feedback runs alone has no open-loop figures for this place.
        hyst = s[where]["hysteresis_pct"] if where in s else {}
        if hyst:
            lines += ["", "Hysteresis rate of the reciprocating sweeps (paper §IV.E):", ""]
            lines += [f"- {k}: {v} %" for k, v in hyst.items()]
        lines.append("")
    if "feedback" in s:
        lines += [
            "## Task-space feedback (closed loop, the default mode)",
            "",
            "| tail | feedback | shapes | noise draws | runs | worst nRMSE % | "
            "mean of each draw's worst % |",
            "|---|---|---|---:|---:|---:|---:|",
        ]
        lines += [
            f"| {x['tail']} | {x['feedback']} | {x['shapes']} | {x['draws']} | {x['runs']} | "
            f"{x['worst_nrmse_pct']:.2f} | {x['mean_worst_nrmse_pct']:.2f} |"
            for x in s["feedback"]
        ]
        lines.append("")
    if bench is not None:
        lines += ["## Latency (`tailctl bench ppc`)", "", "```", json.dumps(bench), "```", ""]
    lines += [
        "nRMSE = the worse axis' RMSE / 200 mm workspace. Non-static shapes: radius 60 mm; "
        f"quasi-static: {', '.join(QUASI_STATIC)} at 15 mm/s with 1 s dwells; "
        f"non-repeating: {APERIODIC}, incommensurate sines at 50 mm/s mean from rest, scored "
        "from its first tick.",
        "",
    ]
    return "\n".join(lines)


def plot(runs: Iterable[Run], path: Path, title: str) -> Path:
    """Target vs achieved in the Y–Z plane for the given runs (paper Fig. 6(d)/(f))."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = list(runs)
    fig = plt.figure(figsize=(11, 5))
    ax = fig.add_subplot(1, 2, 1)
    ax.plot(*runs[0].target.T, "k--", lw=1.2, label="target")
    for r in runs:
        ax.plot(*r.achieved.T, lw=1, label=_label(r.row()))
    ax.set_xlabel("Y (mm)")
    ax.set_ylabel("Z (mm)")
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    t = np.arange(len(runs[0].target)) * TICK_S
    for row, axis in enumerate("YZ"):
        over = fig.add_subplot(2, 2, 2 * row + 2)
        over.plot(t, runs[0].target[:, row], "k--", lw=1.2)
        for r in runs:
            over.plot(t[: len(r.achieved)], r.achieved[:, row], lw=1)
        over.set_ylabel(f"{axis} (mm)")
        if row == 1:
            over.set_xlabel("time in the scored part (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write(runs: Sequence[Run], out: Path, bench: dict[str, Any] | None = None) -> list[Path]:
    """eval.md, eval.json and one PNG per place and non-static shape at its middle speed, the
    non-repeating path and the sweeps."""
    out.mkdir(parents=True, exist_ok=True)
    rows = [r.row() for r in runs]
    data = {
        "rows": rows,
        "reductions": [x for m in AIMED for x in reductions(runs, m)],
        "summary": summary(runs),
        "bench": bench,
    }
    written = [out / "eval.md", out / "eval.json"]
    written[0].write_text(markdown(runs, bench))
    written[1].write_text(json.dumps(data, indent=1) + "\n")
    for where in ("fk_sim", "closed_loop"):
        for shape in (*NON_STATIC, APERIODIC, *SWEEPS):
            mine = [
                r
                for r in runs
                if r.where == where
                and r.tail == "default"
                and r.noise == 0
                and r.case.shape == shape
                and r.mode in ("ik-only", *AIMED)
                and r.ik != "ik_gru"
            ]
            if not mine:
                continue
            speeds = sorted({r.case.speed_mm_s for r in mine})
            speed = speeds[len(speeds) // 2]
            chosen = [r for r in mine if r.case.speed_mm_s == speed]
            written.append(
                plot(
                    chosen,
                    out / f"{where}_{shape}.png",
                    f"{WHERE_TITLE[where]}\n{shape} at {speed:g} mm/s",
                )
            )
    return written
