"""The verification: the default config with the new models tracks the shapes on this tail.

Circle, hexagon and square at ``speed`` and the non-repeating path (eval's `APERIODIC`, its
own mean of 50 mm/s, scored from its first tick), each with the camera and without one (the
tip estimate), in the default PPC mode with every other default: `evaluate.closed_loop`,
the run behind ``tailctl eval --sim``, on the commissioned tail (on hardware `live.track`:
the daemon on the rig, scored from the camera's frames). The thresholds are issue 26's:
with a camera ≤ 1.0 % nRMSE on every path, without ≤ 1.8 % (the estimator's floor).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from tailctl.config import Config

if TYPE_CHECKING:
    from tailctl.evaluation.evaluate import Case, Run
    from tailctl.ppc.pipeline import Models

SHAPES = ("circle", "hexagon", "square", "aperiodic")
#: nRMSE thresholds, %, by feedback source.
THRESHOLDS = {"mocap": 1.0, "estimate": 1.8}
LABELS = {"mocap": "with camera", "estimate": "without camera"}


def cases(speed: float, loops: int) -> list[tuple[str, Case]]:
    """(feedback, case) of every verification run, with the camera first."""
    from tailctl.evaluation import evaluate

    out = []
    for feedback in THRESHOLDS:
        for shape in SHAPES:
            if shape == evaluate.APERIODIC:
                out.append((feedback, evaluate.Case(shape, evaluate.APERIODIC_SPEED_MM_S, 1)))
            else:
                out.append((feedback, evaluate.Case(shape, speed, loops)))
    return out


def runs_sim(
    cfg: Config,
    models: Models,
    tail: str,
    plant: str,
    speed: float,
    loops: int,
    done: Callable[[float], None],
) -> list[Run]:
    """Every verification run on the twin."""
    from tailctl.evaluation import evaluate

    out = []
    todo = cases(speed, loops)
    for i, (feedback, case) in enumerate(todo):
        out.append(
            evaluate.closed_loop(
                cfg, models, case, cfg.ppc.mode, feedback=feedback, tail=tail, plant=plant
            )
        )
        done((i + 1) / len(todo))
    return out


def rows(runs: list[Run]) -> list[dict[str, Any]]:
    """Each run's figures with its threshold and verdict."""
    out = []
    for run in runs:
        row = run.row()
        limit = THRESHOLDS[run.feedback]
        row["threshold_pct"] = limit
        row["met"] = bool(float(row["nrmse_pct"]) <= limit)  # type: ignore[arg-type]
        out.append(row)
    return out
