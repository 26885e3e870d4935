"""What each stage runs: the existing verbs' command lines, built from the options.

A stage that is a verb is its ``tailctl …`` words, run in this process through
`tailctl.cli.main` (the function behind every verb), so the ``done`` marker's commands are
exactly what ran and each can be run again alone. The pre-check and the verification call
the functions behind ``check`` and ``eval --sim`` directly (`precheck`, `verify`): they run
on the commissioned tail, which ``check --sim`` cannot.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from tailctl.ppc.models import models_dir

#: Stage folders, in the order they run.
ORDER = ("precheck", "record", "train", "paths", "estimator", "verify")
#: The nets `train all` trains and exports (fk, estimator, ik, ikp, ik_gru, pcomp).
TRAIN_ALL_NETS = 6
#: Options passed through to both ``train`` runs when given.
BUDGETS = (
    ("--max-epochs", "max_epochs"),
    ("--patience", "patience"),
    ("--max-seconds", "max_seconds"),
    ("--ticks", "ticks"),
    ("--trajectories", "trajectories"),
    ("--traj-ticks", "traj_ticks"),
)
#: Seconds a twin-second takes in lock-step on a shared 2-core host, for the plan.
SIM_SPEEDUP = 20.0


@dataclass(frozen=True)
class Layout:
    """Where the stages read and write, from the commissioning folder."""

    root: Path

    @property
    def recordings(self) -> Path:
        return self.root / "record"

    @property
    def paths(self) -> Path:
        return self.root / "paths"

    @property
    def first_models(self) -> Path:
        return self.root / "train" / "models"

    @property
    def first_run(self) -> Path:
        return self.root / "train" / "run"

    @property
    def models(self) -> Path:
        """The folder that deploys: the train stage's models with the retrained estimator."""
        return self.root / "estimator" / "models"


def common(args: argparse.Namespace) -> list[str]:
    out = ["-c", args.config] if args.config else []
    return out + (["--mock"] if args.mock else [])


def _sim(args: argparse.Namespace) -> list[str]:
    if not args.sim:
        return [] if args.mocap_latency is None else ["--mocap-latency", f"{args.mocap_latency:g}"]
    tail = ["--tail", str(args.tail)] if args.tail is not None else ["--no-randomise"]
    return ["--sim", "--plant", args.plant, *tail]


def test_sets(args: argparse.Namespace) -> int:
    """The test sets of a data set: the verb's 3 of 18, at least one."""
    return max(1, args.sets // 6)


def start_from(args: argparse.Namespace) -> str | None:
    """The models ``train all`` fine-tunes (``--from DIR``, ``--from shipped``), or None:
    new nets, whatever the set count. On a tail unlike the twin, new nets from 3 sets beat
    the shipped ones fine-tuned on them (docs/commissioning.md), and the default recipe's
    FK and estimator start at their ridge FIR, so they are never worse than it."""
    if args.start_from == "shipped":
        return str(models_dir(None))
    return None if args.start_from is None else str(args.start_from)


def _budgets(args: argparse.Namespace) -> list[str]:
    out = ["--seed", str(args.seed), "--threads", str(args.threads)]
    for flag, attr in BUDGETS:
        value = getattr(args, attr)
        if value is not None:
            out += [flag, f"{value:g}"]
    return out


def record(args: argparse.Namespace, work: Path) -> list[list[str]]:
    return [
        [
            "record",
            *common(args),
            "--protocol",
            "paper",
            "--sets",
            str(args.sets),
            "--cycles",
            str(args.cycles),
            "--seed",
            str(args.seed),
            "--out",
            str(work),
            *_sim(args),
        ]
    ]


def train(args: argparse.Namespace, lay: Layout, work: Path) -> list[list[str]]:
    data = work / "data.npz"
    warm = start_from(args)
    return [
        [
            "dataset",
            "build",
            str(lay.recordings),
            "--out",
            str(data),
            "--test-sets",
            str(test_sets(args)),
            *common(args),
        ],
        ["train", "all", "--data", str(data), "--run", str(work / "run")]
        + ["--models", str(work / "models"), *_budgets(args), *common(args)]
        + (["--from", warm] if warm else []),
    ]


def paths(args: argparse.Namespace, config: Path, work: Path) -> list[list[str]]:
    """The paths protocol through the fresh models: ``config`` is the user's config with
    ``ppc.models_dir`` set to them."""
    words = record(args, work)[0]
    words[words.index("paper")] = "paths"
    words[words.index("--seed") + 1] = str(args.seed + 1)
    if "-c" in words:
        words[words.index("-c") + 1] = str(config)
    else:
        words[1:1] = ["-c", str(config)]
    return [words]


def estimator(args: argparse.Namespace, lay: Layout, work: Path) -> list[list[str]]:
    """A new estimator on both protocols' sets (README's recipe: the paths sets teach it the
    tracking motion), exported into a copy of the train stage's models."""
    data = work / "data.npz"
    return [
        [
            "dataset",
            "build",
            str(lay.recordings),
            str(lay.paths),
            "--out",
            str(data),
            "--test-sets",
            str(test_sets(args)),
            *common(args),
        ],
        [
            "train",
            "estimator",
            "--data",
            str(data),
            "--run",
            str(work / "run"),
            *_budgets(args),
            *common(args),
        ],
        [
            "export",
            "--run",
            str(work / "run"),
            "--out",
            str(work / "models"),
            "estimator",
            *common(args),
        ],
    ]


def plan(args: argparse.Namespace) -> list[tuple[str, float]]:
    """Planned seconds per stage: the progress line's shares and its first ETA."""
    scale = 1.0 / SIM_SPEEDUP if args.sim else 1.0
    # Leak: fill, settle 5 s, measure, empty, per channel; step: 3 holds of 3 s per channel.
    precheck = (10 * (20.0 + args.leak_seconds) + 10 * 9.0 + 10 * 4.0 + 5.0) * scale
    recording = args.sets * args.cycles * scale
    capped = args.max_seconds is not None
    # train all: the auto-schedule FK and estimator, then four nets of 120 s (paper schedule).
    train_s = min(700.0, 6 * args.max_seconds) if capped else 700.0
    estimator_s = min(250.0, args.max_seconds) if capped else 250.0
    loop_s = 2.0 + args.loops * 377.0 / args.speed  # settle + loops of a 60 mm circle
    verify = 2 * (3 * loop_s + 40.0) * scale
    return list(
        zip(
            ORDER,
            (precheck, recording, train_s, recording, estimator_s, verify),
            strict=True,
        )
    )
