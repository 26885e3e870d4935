"""What aims could do on this tail: iterative learning control over repeated runs of a case.

The task-space feedback corrects its aims online through a model of the chain. To tell the
limit of that model from the tail's, the oracle runs one case again and again through the
daemon on the twin, with mocap: the first run is the feedback itself, and each later run
aims, tick by tick, at the previous run's aims plus a share of that run's tip error. The
error is smoothed and taken a few ticks earlier, as learning control has to be on a loop with
a residual lag: fed back whole-band at its own tick, its high-frequency part grows from run to
run and the learning does not converge (measured on the square at 85 mm/s). The aims stay
within the feedback's bound (`ppc.feedback_max_mm`) of their target.

The oracle knows the whole run before it starts, which no controller does: its figure bounds
what aims within that bound can do on this tail with these nets, it is not a mode.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tailctl.config import Config
from tailctl.evaluation.evaluate import Case, Run, closed_loop, plan
from tailctl.ppc.feedback import TipFeedback, bounded
from tailctl.ppc.pipeline import Models, feedback_from_config


@dataclass(frozen=True)
class OracleTuning:
    """The learning law (measured on the default twin's circle and square at 85 mm/s)."""

    runs: int = 14
    gain: float = 0.3  # share of the smoothed error added to the aim
    smooth_ticks: int = 13  # width of the centred moving average of the error
    shift_ticks: int = 2  # the error of tick j − shift corrects the aim of tick j


class ReplayedAims(TipFeedback):
    """The feedback, except that the aims of the ticks in `table` are replayed from it
    (bounded like the feedback's own); every aim sent is kept in `sent`. The model underneath
    goes on identifying the chain from its own aims: only a run with an empty table uses it."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.table: dict[int, np.ndarray] = {}
        self.sent: dict[int, np.ndarray] = {}

    def aim(self, tick: int, target: np.ndarray) -> np.ndarray:
        own = super().aim(tick, target)
        wanted = self.table.get(tick)
        if wanted is None:
            self.sent[tick] = own
            return own
        ty, tz = float(target[0]), float(target[1])
        self.sent[tick] = np.array(bounded(ty, tz, *map(float, wanted), self.tuning.max_mm))
        return self.sent[tick]


def learn_aims(
    aims: np.ndarray,
    targets: np.ndarray,
    achieved: np.ndarray,
    scored: slice,
    tuning: OracleTuning,
) -> np.ndarray:
    """The next run's aims (n, 2): the scored ticks' aims plus ``gain`` times the tip error
    smoothed over ``smooth_ticks`` and taken ``shift_ticks`` earlier; the others unchanged.
    ``achieved`` is the tip over the scored ticks only."""
    error = np.asarray(targets, dtype=float)[scored] - np.asarray(achieved, dtype=float)
    half = tuning.smooth_ticks // 2
    kernel = np.ones(2 * half + 1) / (2 * half + 1)
    padded = np.pad(error, ((half, half), (0, 0)), mode="edge")
    smooth = np.stack([np.convolve(padded[:, c], kernel, mode="valid") for c in range(2)], 1)
    out = np.array(aims, dtype=float)
    k = tuning.shift_ticks
    start = scored.start or 0
    out[start + k : start + len(error)] += tuning.gain * smooth[: len(error) - k]
    return out


@dataclass
class OracleResult:
    """Every run's figure of one case: run 0 is the feedback's, the rest the learned aims'."""

    case: Case
    nrmse_pct: list[float] = field(default_factory=list)  # one per run; [0] the feedback's
    tail: str = "default"

    def row(self) -> dict[str, object]:
        """The feedback's figure (run 0), the learned aims' best and last, and every run's."""
        return {
            "where": "oracle",
            "shape": self.case.shape,
            "speed_mm_s": round(self.case.speed_mm_s, 2),
            "tail": self.tail,
            "feedback_nrmse_pct": self.nrmse_pct[0],
            "oracle_best_nrmse_pct": min(self.nrmse_pct),
            "oracle_last_nrmse_pct": self.nrmse_pct[-1],
            "runs_nrmse_pct": self.nrmse_pct,
        }


def iterate(
    cfg: Config,
    models: Models,
    case: Case,
    tuning: OracleTuning | None = None,
    tail: str = "default",
    seed: int = 0,
    progress: Callable[[int, Run], None] | None = None,
    plant: str = "chain",
) -> OracleResult:
    """``tuning.runs`` runs of ``case`` in the default mode with mocap feedback, learning the
    aims from run to run; the figures of every run (on a tail of the ``plant`` family)."""
    tuning = tuning or OracleTuning()
    if tuning.runs < 1:
        raise ValueError(f"the oracle needs at least one run, got {tuning.runs}")
    auto = dataclasses.replace(cfg, ppc=dataclasses.replace(cfg.ppc, feedback="auto"))
    p = plan(case)
    result = OracleResult(case, tail=tail)
    table: dict[int, np.ndarray] = {}
    for k in range(tuning.runs):
        fb = feedback_from_config(auto, ReplayedAims)
        assert isinstance(fb, ReplayedAims)
        fb.table = table
        run = closed_loop(
            cfg,
            models,
            case,
            cfg.ppc.mode,
            feedback="mocap",
            tail=tail,
            seed=seed,
            tip_feedback=fb,
            plant=plant,
        )
        result.nrmse_pct.append(float(run.row()["nrmse_pct"]))
        if progress is not None:
            progress(k, run)
        aims = np.array([fb.sent.get(j, p.targets[j]) for j in range(len(p.targets))])
        aims = learn_aims(aims, p.targets, run.achieved, p.scored, tuning)
        table = {j: aims[j] for j in range(len(p.targets))}
    return result
