"""The sequence: every stage not yet done, in order, then the report.

Bad input is refused before anything moves (another tail's folder, a full disk, a missing
extra, no camera frames; a mirrored or turned camera on the first steps). Ctrl-C or SIGTERM
at any point ends the stage where it is: the verbs and checks shut every valve on their way
out (and on hardware one more "all valves off" is written here), the stage's ``.partial``
folder stays for the rerun, and no stage folder is ever half-written.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib.util
import shlex
import shutil
import signal
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import FrameType
from typing import Any, TextIO

from tailctl.commission import stages
from tailctl.commission.progress import Progress
from tailctl.commission.workdir import CommissionError, Workdir, write_json
from tailctl.config import Config, dump, fingerprint, load, with_backend

#: What each stage needs beyond the core install ('sim' only on the twin).
NEEDS: dict[str, tuple[str, ...]] = {
    "precheck": ("sim",),
    "record": ("sim",),
    "train": ("train",),
    "paths": ("sim",),
    "estimator": ("train",),
    "verify": ("sim",),
}
EXTRA_MODULES = {"sim": ("mujoco", "numba"), "train": ("torch",)}
#: Disk a set of 60 cycles takes (measured on the twin: 4.4 MB), and a margin for the data
#: sets, checkpoints and models (measured: 23 MB for 18 + 18 sets).
SET_MB = 5.0
FIXED_MB = 200.0


def identity(args: argparse.Namespace, cfg: Config) -> dict[str, Any]:
    """What the folder commissions: the tail (plant and seed on the twin, the config on
    hardware) and every setting that changes what the stages produce."""
    out: dict[str, Any] = {
        "bench": "twin" if args.sim else "hardware",
        "config": fingerprint(with_backend(cfg, "mock") if args.sim else cfg),
        "sets": args.sets,
        "cycles": args.cycles,
        "seed": args.seed,
        "from": args.start_from or "new nets",
        "leak_seconds": args.leak_seconds,
        "speed_mm_s": args.speed,
        "loops": args.loops,
        **{attr: getattr(args, attr) for _, attr in stages.BUDGETS},
    }
    if args.sim:
        out |= {"plant": args.plant, "tail": "default" if args.tail is None else args.tail}
    else:
        out["mocap_latency_ms"] = args.mocap_latency
    return out


def _missing(stage: str, sim: bool) -> tuple[str, list[str]] | None:
    for extra in NEEDS[stage]:
        if extra == "sim" and not sim:
            continue  # on hardware the twin is not needed, and plots are left out
        gone = [m for m in EXTRA_MODULES[extra] if importlib.util.find_spec(m) is None]
        if gone:
            return extra, gone
    return None


def _free_space(root: Path, args: argparse.Namespace) -> None:
    need_mb = 2 * args.sets * SET_MB * args.cycles / 60 + FIXED_MB
    probe = root if root.exists() else next(p for p in root.parents if p.exists())
    free_mb = shutil.disk_usage(probe).free / 1e6
    if free_mb < need_mb:
        raise CommissionError(
            f"{probe}: {free_mb:.0f} MB free, commissioning {args.sets} sets needs about "
            f"{need_mb:.0f} MB: free some space or give a DIR on another disk"
        )


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM (systemd stop) ends the run like Ctrl-C does."""

    def raise_interrupt(_sig: int, _frame: FrameType | None) -> None:
        raise KeyboardInterrupt

    before = signal.signal(signal.SIGTERM, raise_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, before)


def run_verb(words: list[str], log: Path) -> None:
    """One verb in this process, its output into ``log``; a failure is one line."""
    from tailctl import cli

    with log.open("a") as fh, contextlib.redirect_stdout(fh), contextlib.redirect_stderr(fh):
        print(f"$ {shlex.join(['tailctl', *words])}", flush=True)
        code = cli.main(words)
    if code == 130:
        raise KeyboardInterrupt
    if code != 0:
        lines = [ln for ln in log.read_text().splitlines() if ln.strip()]
        last = lines[-1].strip() if lines else "no output"
        raise CommissionError(f"`tailctl {' '.join(words[:2])} …` exited {code}: {last} ({log})")


def _count_sets(work: Path, n: int) -> Callable[[], float]:
    return lambda: sum(1 for p in work.glob("set-*") if ".partial" not in p.name) / n


def _checkpoints(work: Path, n: int) -> Callable[[], float]:
    return lambda: (
        0.02 * (work / "data.npz").is_file() + 0.98 * len(list((work / "run").glob("*.pt"))) / n
    )


class Commissioning:
    """One run of the sequence into ``args.dir``."""

    def __init__(self, args: argparse.Namespace, cfg: Config, out: TextIO) -> None:
        self.args, self.cfg, self.out = args, cfg, out
        self.root = Path(args.dir).resolve()
        self.lay = stages.Layout(self.root)
        self.wd = Workdir(self.root)
        wanted = stages.ORDER[: stages.ORDER.index(args.until) + 1]
        self.progress = Progress([p for p in stages.plan(args) if p[0] in wanted], out)
        self.fraction = 0.0

    def say(self, line: str) -> None:
        if self.progress.tty and self.progress.stage is not None:
            self.out.write("\r\033[K")
        self.out.write(line + "\n")
        self.out.flush()

    def _set_fraction(self, value: float) -> None:
        self.fraction = value

    def start(self) -> int:
        args = self.args
        _free_space(self.root, args)
        resumed = self.wd.claim(identity(args, self.cfg))
        wanted = self.progress.order
        todo = [s for s in wanted if self.wd.done(s) is None]
        finished = [s for s in wanted if s not in todo]
        if resumed and todo:
            self.say(
                f"commission: {self.root}: {', '.join(finished) or 'no stage'} done; "
                f"continuing from {todo[0]}"
                + (" (its interrupted work kept)" if self.wd.partial(todo[0]).exists() else "")
            )
        elif resumed:
            self.say(f"commission: {self.root}: every stage done; writing the report again")
        for name in finished:
            self.progress.skip(name)
        with _sigterm_as_interrupt():
            try:
                for name in todo:
                    missing = _missing(name, args.sim)
                    if missing is not None:
                        extra, gone = missing
                        self.say(
                            f"tailctl commission: stages {', '.join(todo[todo.index(name) :])} "
                            f"need the '{extra}' extra: pip install 'tailctl[{extra}]' (missing "
                            f"{', '.join(gone)}); done so far is kept in {self.root}, rerun "
                            "there to continue"
                        )
                        return 2
                    self._stage(name)
            except KeyboardInterrupt:
                self.progress.interrupted()
                self._valves_off()
                stage = self.progress.stage or "between stages"
                print(
                    f"tailctl commission: interrupted in {stage}; valves off, {self.root} "
                    "consistent: run the same command again to continue",
                    file=sys.stderr,
                )
                return 130
            except BaseException:
                self.progress.interrupted()
                self._valves_off()
                raise
        if args.until != stages.ORDER[-1]:
            self.say(f"commission: stopped after {args.until} (--until); rerun without it to go on")
            return 0
        from tailctl.commission import report

        path, verdict = report.write(self.lay, self.wd)
        self.say(f"commission: report {path}")
        self.say(verdict)
        return 0

    def _valves_off(self) -> None:
        """On hardware, all valves off once more on the way out (the expanders latch)."""
        if self.args.sim:
            return
        from tailctl.hal.rig import open_hardware

        with contextlib.suppress(Exception), open_hardware(self.cfg):
            pass

    def _stage(self, name: str) -> None:
        resumable = name in ("record", "paths")
        work = self.wd.begin(name, resumable)
        log = work / "log.txt"
        t0 = time.monotonic()
        self.fraction = 0.0
        marker: dict[str, Any]
        if name in ("record", "paths"):
            self.progress.start(name, _count_sets(work, self.args.sets))
            marker = self._verbs(name, work, log)
        elif name in ("train", "estimator"):
            n = stages.TRAIN_ALL_NETS if name == "train" else 1
            self.progress.start(name, _checkpoints(work, n))
            marker = self._verbs(name, work, log)
        else:
            self.progress.start(name, lambda: self.fraction)
            marker = self._precheck(work, log) if name == "precheck" else self._verify(work)
        seconds = time.monotonic() - t0
        marker |= {
            "stage": name,
            "ran_in": self.wd.partial(name).name,
            "wall_s": round(seconds, 1),
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        self.wd.finish(name, marker)
        self.progress.end(seconds)

    def _verbs(self, name: str, work: Path, log: Path) -> dict[str, Any]:
        args, lay = self.args, self.lay
        if name == "record":
            commands = stages.record(args, work)
        elif name == "train":
            commands = stages.train(args, lay, work)
        elif name == "paths":
            config = work / "config.yaml"
            models = dataclasses.replace(self.cfg.ppc, models_dir=str(lay.first_models))
            config.write_text(dump(dataclasses.replace(self.cfg, ppc=models)))
            commands = stages.paths(args, config, work)
        else:
            shutil.copytree(lay.first_models, work / "models", dirs_exist_ok=True)
            commands = stages.estimator(args, lay, work)
        for words in commands:
            run_verb(words, log)
        return {"commands": [shlex.join(["tailctl", *w]) for w in commands]}

    def _tail(self) -> str:
        """The twin tail in `tailctl.evaluation.evaluate.twin_params`' words."""
        return "default" if self.args.tail is None else f"tail-{self.args.tail}"

    def _bench(self) -> Any:
        from tailctl.commission import precheck

        args = self.args
        if args.sim:
            from tailctl.evaluation.evaluate import twin_params

            params = twin_params(self._tail(), args.plant)
            return precheck.SimBench(self.cfg, params, args.seed, args.sim_camera)
        return precheck.live_bench(self.cfg)

    def _precheck(self, work: Path, log: Path) -> dict[str, Any]:
        from tailctl.commission import camera, precheck

        args = self.args
        live = None if args.sim else camera.LiveCamera(self.cfg)
        try:
            bench = self._bench()
            frames = bench.frames if args.sim else live.frames  # type: ignore[union-attr]
            try:
                with log.open("a") as fh:

                    def say(line: str) -> None:
                        fh.write(line + "\n")
                        fh.flush()

                    summary = precheck.run(
                        bench, frames, live, work, args.leak_seconds, say, self._set_fraction
                    )
            finally:
                bench.close()
        finally:
            if live is not None:
                live.close()
        where = f"on the twin (plant {args.plant}, tail {args.tail})" if args.sim else "on the rig"
        calls = [
            "tailctl check bus",
            "camera probe: one step per channel to "
            f"{precheck.PROBE_KPA:g} kPa, the tip's direction against the tail's axes",
            f"tailctl check leak --seconds {args.leak_seconds:g}",
            "tailctl check step",
        ]
        write_json(work / "precheck.json", summary)
        return {"commands": [f"{c} ({where})" for c in calls], "figures": summary}

    def _verify(self, work: Path) -> dict[str, Any]:
        from tailctl.commission import verify
        from tailctl.evaluation import report as eval_report

        args = self.args
        ppc = dataclasses.replace(self.cfg.ppc, models_dir=str(self.lay.models))
        cfg = dataclasses.replace(self.cfg, ppc=ppc)
        if args.sim:
            from tailctl.ppc.pipeline import load_models

            models = load_models(self.lay.models)
            runs = verify.runs_sim(
                cfg, models, self._tail(), args.plant, args.speed, args.loops, self._set_fraction
            )
            how = (
                "tailctl.evaluation.evaluate.closed_loop (as tailctl eval --sim --models "
                f"{self.lay.models} --plant {args.plant}"
                + (f" --tail {args.tail})" if args.tail is not None else ")")
            )
        else:
            from tailctl.commission import live

            todo = verify.cases(args.speed, args.loops)
            try:
                with (
                    (work / "log.txt").open("a") as fh,
                    contextlib.redirect_stdout(fh),
                    contextlib.redirect_stderr(fh),
                ):
                    runs = live.runs_live(cfg, todo, self._set_fraction)
            except live.VerifyError as exc:
                raise CommissionError(str(exc)) from None
            how = "tailctl.commission.live.track (the daemon on the rig, ppc.models_dir set)"
        rows = verify.rows(runs)
        write_json(work / "verify.json", {"rows": rows, "thresholds_pct": verify.THRESHOLDS})
        for r in runs if importlib.util.find_spec("matplotlib") else ():
            eval_report.plot(
                [r],
                work / f"{r.case.shape}_{r.feedback}.png",
                f"{r.case.shape} at {r.case.speed_mm_s:g} mm/s, "
                f"{verify.LABELS[r.feedback]} ({r.row()['nrmse_pct']:.2f} % nRMSE)",
            )
        shapes = ", ".join(verify.SHAPES)
        commands = [
            f"{how}: {shapes} at {args.speed:g} mm/s (aperiodic at its own mean), "
            f"{args.loops} loops, with and without the camera"
        ]
        return {"commands": commands, "figures": rows}


def main(args: argparse.Namespace, out: TextIO) -> int:
    cfg = load(args.config)
    if args.mock or args.sim:
        cfg = with_backend(cfg, "mock")
    return Commissioning(args, cfg, out).start()
