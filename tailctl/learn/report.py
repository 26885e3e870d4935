"""The training report: the paper's Table II for our data, every net against its linear FIR
baseline on the same split, and what every net cost.

Written by `tailctl train all` as ``report.md`` and ``report.json`` in the run folder. Table
II rows: FK Y and Z RMSE (mm), IK RMSE (kPa), on the training sets and on each test set, all
evaluated streaming from the zero state over whole sets.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

PAPER_TABLE_II = {
    "fk_y_mm": [5.2, 9.6, 7.6, 9.2],
    "fk_z_mm": [5.2, 9.8, 4.5, 8.8],
    "ik_kpa": [5.5, 7.0, 8.0, 7.5],
}
GOALS = {"fk_mm": 5.0, "ik_kpa": 7.5}


def _row(info: dict[str, Any], key: str) -> list[float]:
    return [info["train_rmse"][key]] + [s[key] for s in info["test_rmse_sets"]]


def table_ii(infos: dict[str, dict[str, Any]]) -> dict[str, list[float]]:
    rows = {
        "fk_y_mm": _row(infos["fk"], "y_mm"),
        "fk_z_mm": _row(infos["fk"], "z_mm"),
        "ik_kpa": _row(infos["ik"], "kpa"),
    }
    if "estimator" in infos:
        rows["estimator_y_mm"] = _row(infos["estimator"], "y_mm")
        rows["estimator_z_mm"] = _row(infos["estimator"], "z_mm")
    for extra in ("ikp", "ik_gru"):
        if extra in infos:
            rows[f"{extra}_kpa"] = _row(infos[extra], "kpa")
    return rows


def baselines(infos: dict[str, dict[str, Any]]) -> dict[str, dict[str, dict[str, float]]]:
    """Per net and output key: test RMSE of the net, of the FIR, and net / FIR."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for name, info in infos.items():
        base = info["baseline"]
        out[name] = {
            k: {
                "net": sum(s[k] for s in info["test_rmse_sets"]) / len(info["test_rmse_sets"]),
                "fir": base["test_rmse"][k],
                "ratio": base["ratio"][k],
            }
            for k in base["ratio"]
        }
    return out


def ik_floor(infos: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per IK-family net: its pressure RMSE's floor, and its pressures scored in task space."""
    out: dict[str, dict[str, Any]] = {}
    for name, info in infos.items():
        base = info["baseline"]
        if "unseen_kpa" in base:
            out[name] = {"unseen_kpa": base["unseen_kpa"], "task_space": base.get("task_space")}
    return out


def build(
    infos: dict[str, dict[str, Any]], seconds: dict[str, float], command: str
) -> dict[str, Any]:
    rows = table_ii(infos)
    n_test = len(rows["fk_y_mm"]) - 1

    def test_mean(key: str) -> float:
        return sum(rows[key][1:]) / n_test

    fk_test = max(test_mean("fk_y_mm"), test_mean("fk_z_mm"))
    return {
        "command": command,
        "table_ii": rows,
        "columns": ["train", *[f"test{i + 1}" for i in range(n_test)]],
        "test_mean": {k: test_mean(k) for k in rows},
        "paper_table_ii": PAPER_TABLE_II,
        "baselines": baselines(infos),
        "ik_floor": ik_floor(infos),
        "goals": {
            "fk_test_mm_max": GOALS["fk_mm"],
            "ik_test_kpa_max": GOALS["ik_kpa"],
            "fk_met": fk_test <= GOALS["fk_mm"],
            "ik_met": test_mean("ik_kpa") <= GOALS["ik_kpa"],
        },
        "pcomp": {
            k: infos["pcomp"]["data"][k] for k in ("trajectories", "test_trajectories", "fk_sim")
        }
        if "pcomp" in infos
        else None,
        "seconds": seconds,
        "total_seconds": sum(seconds.values()),
        "epochs": {n: i["history"]["epochs"] for n, i in infos.items()},
    }


def _yz(d: dict[str, float]) -> str:
    return f"{d['y_mm']:.2f} / {d['z_mm']:.2f}"


def markdown(rep: dict[str, Any]) -> str:
    cols = rep["columns"]
    labels = {
        "fk_y_mm": ("FK", "Y (mm)"),
        "fk_z_mm": ("", "Z (mm)"),
        "estimator_y_mm": ("Estimator", "Y (mm)"),
        "estimator_z_mm": ("", "Z (mm)"),
        "ik_kpa": ("IK", "P (kPa)"),
        "ikp_kpa": ("IKP", "P (kPa)"),
        "ik_gru_kpa": ("IK-GRU", "P (kPa)"),
    }
    lines = [
        "# Training report",
        "",
        f"Command: `{rep['command']}`",
        "",
        "## Table II (our data; streaming evaluation over whole sets)",
        "",
        "| Network | | " + " | ".join(c.capitalize() for c in cols) + " | Test mean |",
        "|---|---|" + "---|" * (len(cols) + 1),
    ]
    for key, values in rep["table_ii"].items():
        net, unit = labels[key]
        cells = " | ".join(f"{v:.2f}" for v in values)
        lines.append(f"| {net} | {unit} | {cells} | {rep['test_mean'][key]:.2f} |")
    paper = rep["paper_table_ii"]
    lines += [
        "",
        "Paper's Table II for comparison (train, test1–3): "
        f"FK Y {paper['fk_y_mm']}, FK Z {paper['fk_z_mm']}, IK {paper['ik_kpa']}.",
        "",
        f"Goals: FK test ≤ {rep['goals']['fk_test_mm_max']} mm: "
        f"{'met' if rep['goals']['fk_met'] else 'NOT met'}; IK test ≤ "
        f"{rep['goals']['ik_test_kpa_max']} kPa: "
        f"{'met' if rep['goals']['ik_met'] else 'NOT met'}.",
        "",
    ]
    lines += [
        "## Against the linear FIR baseline (same split, test mean)",
        "",
        "| Net | Output | Net | FIR | Net / FIR |",
        "|---|---|---|---|---|",
    ]
    for name, keys in rep["baselines"].items():
        lines += [
            f"| {name} | {k} | {v['net']:.3f} | {v['fir']:.3f} | {v['ratio']:.2f} |"
            for k, v in keys.items()
        ]
    lines.append("")
    floors = rep["ik_floor"]
    if floors:
        lines += [
            "## The IK family: what the tip shows",
            "",
            "A 2-D tip shows two directions of pressure space; along the others the recorded "
            "pressures are noise to any IK. Their spread is the floor of an IK's pressure RMSE "
            "that guesses their mean. In task space, the tip the run's FK gives each "
            "IK's pressures against the recorded tip (Y / Z, mm; the FK on the recorded "
            "pressures is that judge's own error):",
            "",
            "| Net | Floor (kPa) | Net tip (mm) | FIR tip (mm) | Net / FIR | Recorded (mm) |",
            "|---|---|---|---|---|---|",
        ]
        for name, f in floors.items():
            ts = f["task_space"]
            if ts is None:
                lines.append(f"| {name} | {f['unseen_kpa']:.2f} | (no FK) | | | |")
                continue
            lines.append(
                f"| {name} | {f['unseen_kpa']:.2f} | {_yz(ts['net_mm'])} | {_yz(ts['fir_mm'])} "
                f"| {_yz(ts['ratio'])} | {_yz(ts['recorded_mm'])} |"
            )
        lines.append("")
    if rep["pcomp"]:
        pc = rep["pcomp"]
        sim = pc["fk_sim"]
        lines += [
            "## P-comp",
            "",
            f"Fitted through the FK on {pc['trajectories']} target trajectories; the tip the FK "
            f"puts the pressures at on the {pc['test_trajectories']} held out, RMSE Y / Z (mm):",
            "",
            "| IK alone | IK + FIR compensator | IK + P-comp |",
            "|---|---|---|",
            f"| {_yz(sim['ik_only_mm'])} | {_yz(sim['fir_mm'])} | {_yz(sim['ppc_mm'])} |",
            "",
        ]
    lines += ["## Cost", "", "| Net | Epochs | Seconds |", "|---|---|---|"]
    lines += [f"| {n} | {rep['epochs'].get(n, '')} | {s:.0f} |" for n, s in rep["seconds"].items()]
    lines += [f"| total | | {rep['total_seconds']:.0f} |", ""]
    return "\n".join(lines)


def write(rep: dict[str, Any], directory: Path) -> tuple[Path, Path]:
    md_path, json_path = directory / "report.md", directory / "report.json"
    md_path.write_text(markdown(rep))
    json_path.write_text(json.dumps(rep, indent=2) + "\n")
    return md_path, json_path
