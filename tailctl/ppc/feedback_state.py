"""The feedback's model of the tail, kept across starts: no warm-up after every start.

`tailctl.ppc.feedback` identifies the chain online and starts from the identity, so the first
path after a start used to be worse than the same path later (a path or two to learn it).
What it learned of the tail (`Learned`: the model, its covariance, the hand-over offset) is
written to a state file and taken up again at the next start; what it learned of a path (the
lap corrections, the aims in flight) is not, since the next path is another one.

A state is only valid for the chain it was learned through, so the file carries the basis it
was learned on: the models the chain and the estimate run through (each net's ONNX digest and
its data fingerprint), the config keys the chain's response depends on (`CONFIG_KEYS`) and the
feedback's tuning. A file whose basis differs, that does not parse or whose numbers are not a
state the feedback can reach is ignored with one warning naming why: the start is then cold,
as it was before the file existed. The file is written atomically (temp file, fsync, rename,
fsync of the folder), off the tick thread; see `tailctl.daemon.runtime` for when.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import structlog

from tailctl.config import Config
from tailctl.ppc.feedback import TipFeedback
from tailctl.ppc.feedback_tuning import FeedbackTuning
from tailctl.ppc.learned import Learned, implausible
from tailctl.ppc.metadata import sha256_file
from tailctl.telemetry.recorder import write_atomic

if TYPE_CHECKING:
    from tailctl.ppc.pipeline import Pipeline

log = structlog.get_logger("tailctl.ppc")

FORMAT = "tailctl-feedback-state/1"
FILENAME = "feedback.json"
#: Where ``auto`` keeps it when the models folder cannot take it (the shipped models are
#: package data): the service's StateDirectory.
STATE_DIR = Path("/var/lib/tailctl")
#: What the chain from aim to tip depends on besides the nets: the mode and its look-ahead,
#: the pressure limits and the valve controller (the bang-bang's damping is part of the
#: chain), the tick rate, the camera's latency (which tick a frame is paired with), and
#: whether the buses are the tail's or the twin's.
CONFIG_KEYS = (
    "ppc.mode",
    "ppc.ahead_ticks",
    "ppc.feedback_max_mm",
    "ppc.feedback_reach_mm",
    "ppc.mocap_latency_ms",
    "limits.min_kpa",
    "limits.max_kpa",
    "control.rate_hz",
    "control.deadband_kpa",
    "control.min_dwell_ms",
    "hardware.backend",
)


def state_path(cfg: Config) -> Path | None:
    """The file ``ppc.feedback_state`` names; None when it is not kept (null, no feedback,
    or ``auto`` on mock buses: what emulated chips or the twin teach is not the tail's, and
    must not overwrite what the tail taught)."""
    setting = cfg.ppc.feedback_state
    if setting is None or cfg.ppc.feedback == "off":
        return None
    if setting == "auto" and cfg.hardware.backend == "mock":
        return None
    if setting != "auto":
        return cfg.resolve(setting)
    if cfg.ppc.models_dir:
        beside = cfg.resolve(cfg.ppc.models_dir)
        if os.access(beside, os.W_OK):
            return beside / FILENAME
    return STATE_DIR / FILENAME


def basis(cfg: Config, pipeline: Pipeline, tuning: FeedbackTuning) -> dict[str, Any]:
    """What a learned state is of (plain JSON: the file keeps it to say what differs)."""
    models: dict[str, dict[str, Any]] = {}
    for name in pipeline.uses:
        if name == "linear":
            m = pipeline.models.linear
            assert m is not None
            weights = json.dumps([m.coef, m.intercept, m.lookahead]).encode()
            models[name] = {"sha256": hashlib.sha256(weights).hexdigest(), "data": m.data}
            continue
        net = pipeline.models.nets[name]
        digest = net.meta.onnx.get("sha256", {}).get(net.path.name) or sha256_file(net.path)
        models[name] = {"sha256": digest, "data": net.meta.data.get("fingerprint")}
    config = {}
    for key in CONFIG_KEYS:
        section, name = key.split(".")
        config[key] = getattr(getattr(cfg, section), name)
    return {"models": models, "config": config, "tuning": dataclasses.asdict(tuning)}


def _digest(data: Any) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def _numbers(value: Any, n: int) -> tuple[float, ...] | None:
    if not isinstance(value, list) or len(value) != n:
        return None
    if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
        return None
    return tuple(float(v) for v in value)


class FeedbackMemory:
    """One state file for one `TipFeedback` on one basis: load, save, and what status says.

    `load` and `reload_if_changed` run before the tick starts or on the asyncio thread, `save`
    there or in a worker thread (one at a time), never on the tick.
    """

    def __init__(self, path: Path, feedback: TipFeedback, basis: dict[str, Any]) -> None:
        self.path = path
        self.feedback = feedback
        self.basis = json.loads(json.dumps(basis))  # as the file will give it back
        self.fingerprint = _digest(self.basis)
        self.loaded = False
        self.why_not = "not read yet"
        self.saved_at: float | None = None  # wall clock of the state on disk, if any
        self.save_error: str | None = None
        self._last = feedback.learned()  # what the file holds, or the start: unchanged → no write
        self._seen: tuple[int, int, int] | None = None  # the file as last read or written
        self._lock = threading.Lock()

    @classmethod
    def for_pipeline(cls, cfg: Config, pipeline: Pipeline) -> FeedbackMemory | None:
        """The daemon's memory (`state_path`); None without feedback or without a file."""
        fb = pipeline.feedback
        path = state_path(cfg)
        if fb is None or path is None:
            return None
        return cls(path, fb, basis(cfg, pipeline, fb.tuning))

    # ------------------------------------------------------------------- reading

    def load(self) -> bool:
        """Restore the feedback from the file (before the tick runs); False, and one warning
        naming why unless there is simply no file yet, when it cannot be used."""
        learned = self._read()
        self.loaded = learned is not None
        if learned is not None:
            self.feedback.restore(learned)
        return self.loaded

    def reload_if_changed(self) -> bool:
        """On resume: a file that is not the one last read or written here (copied in while
        paused, or put right after a refusal) is taken up at the tick's reset."""
        if self._stat() == self._seen:
            return False
        learned = self._read()
        if learned is None:
            return False  # what is in effect stays, and so does whether it was loaded
        self.feedback.restore_at_reset(learned)
        self.loaded = True
        return True

    def _stat(self) -> tuple[int, int, int] | None:
        try:
            st = self.path.stat()
        except OSError:
            return None
        return (st.st_ino, st.st_mtime_ns, st.st_size)

    def _read(self) -> Learned | None:
        self._seen = self._stat()
        try:
            text = self.path.read_bytes()
        except FileNotFoundError:
            return self._refuse("none yet", warn=False)
        except OSError as exc:
            return self._refuse("unreadable", str(exc.strerror or exc))
        try:
            data = json.loads(text)
        except ValueError:  # UnicodeDecodeError is one
            return self._refuse("corrupt", "not JSON")
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            return self._refuse("corrupt", f"not a {FORMAT} file")
        if data.get("fingerprint") != self.fingerprint or data.get("basis") != self.basis:
            return self._refuse(*self._difference(data.get("basis")))
        got = data.get("learned")
        got = got if isinstance(got, dict) else {}
        theta, cov, handover = (
            _numbers(got.get(key), n) for key, n in (("theta", 6), ("cov", 9), ("handover_mm", 2))
        )
        if theta is None or cov is None or handover is None:
            return self._refuse("corrupt", "learned needs theta[6], cov[9], handover_mm[2]")
        ringing = got.get("ringing")
        if not isinstance(ringing, bool):
            return self._refuse("corrupt", "learned.ringing is not true or false")
        reach = got.get("reach_mm")
        if isinstance(reach, bool) or not isinstance(reach, int | float) or not reach >= 0.0:
            return self._refuse("corrupt", "learned.reach_mm is not a distance in mm")
        saved_at = data.get("saved_at")
        if not isinstance(saved_at, int | float) or not math.isfinite(saved_at):
            return self._refuse("corrupt", "saved_at is not a time")
        learned = Learned(theta, cov, (handover[0], handover[1]), ringing, float(reach))
        why = implausible(learned, self.feedback.tuning)
        if why is not None:
            return self._refuse("corrupt", why)
        self.why_not, self.saved_at, self._last = "", float(saved_at), learned
        log.info("feedback.state_loaded", path=str(self.path), age_s=round(self.age_s() or 0.0))
        return learned

    def _difference(self, theirs: Any) -> tuple[str, str]:
        """Which part of the basis differs first (for status) and all of it (for the log):
        the nets, the config keys (old → new), the tuning."""
        if not isinstance(theirs, dict):
            return "corrupt", "no basis in the file"
        out: list[tuple[str, str]] = []
        mine_models, their_models = self.basis["models"], theirs.get("models")
        if not isinstance(their_models, dict):
            their_models = {}
        nets = sorted(
            n for n in {*mine_models, *their_models} if mine_models.get(n) != their_models.get(n)
        )
        if nets:
            out.append(("other models", ", ".join(nets)))
        their_config = theirs.get("config")
        if not isinstance(their_config, dict):
            their_config = {}
        keys = [
            f"{k} {their_config.get(k)!r} → {v!r}"
            for k, v in self.basis["config"].items()
            if their_config.get(k) != v
        ]
        if keys:
            out.append(("other config", ", ".join(keys)))
        if theirs.get("tuning") != self.basis["tuning"]:
            out.append(("other tuning", "tailctl.ppc.feedback_tuning.FeedbackTuning"))
        if not out:
            return "corrupt", "the fingerprint does not match the basis"
        (first, detail), rest = out[0], out[1:]
        return first, "; ".join([detail, *(f"{what}: {more}" for what, more in rest)])

    def _refuse(self, why: str, detail: str = "", warn: bool = True) -> None:
        """Not loaded: ``why`` in a word or two for status, ``detail`` in the one warning."""
        self.why_not = why
        if warn:
            log.warning(
                "feedback.state_refused",
                path=str(self.path),
                reason=f"{why}: {detail}" if detail else why,
                effect="the feedback starts from the identity",
            )

    # ------------------------------------------------------------------- writing

    def save(self, now: float | None = None) -> bool:
        """Write what the feedback has learned if it changed since the file was last read or
        written; a failure is one warning (until it changes), never an exception."""
        with self._lock:
            learned = self.feedback.learned()
            if learned == self._last:
                return False
            at = time.time() if now is None else now
            data = {
                "format": FORMAT,
                "saved_at": at,
                "fingerprint": self.fingerprint,
                "basis": self.basis,
                "learned": {
                    "theta": list(learned.theta),
                    "cov": list(learned.cov),
                    "handover_mm": list(learned.handover_mm),
                    "ringing": learned.ringing,
                    "reach_mm": learned.reach_mm,
                },
            }
            text = (json.dumps(data, indent=1) + "\n").encode()
            try:
                write_atomic(self.path, lambda f: f.write(text))
            except OSError as exc:
                error = str(exc.strerror or exc)
                if error != self.save_error:
                    log.warning(
                        "feedback.state_unsaved",
                        path=str(self.path),
                        reason=error,
                        hint="set ppc.feedback_state to a file the daemon may write",
                    )
                self.save_error = error
                return False
            self.save_error = None
            self._last, self.saved_at, self._seen = learned, at, self._stat()
            return True

    # -------------------------------------------------------------------- status

    def age_s(self, now: float | None = None) -> float | None:
        """Seconds since the state on disk was written (None: there is none)."""
        if self.saved_at is None:
            return None
        return max(0.0, (time.time() if now is None else now) - self.saved_at)

    def status(self, now: float | None = None) -> dict[str, Any]:
        """For `tailctl status`, in few bytes (a busy daemon's STATUS reply nearly fills its
        one datagram): loaded or why not, the age of the state on disk, whether the last save
        failed. The log has the details."""
        out: dict[str, Any] = {"loaded": self.loaded}
        if not self.loaded:
            out["why"] = self.why_not
        age = self.age_s(now)
        if age is not None:
            out["age_s"] = round(age)
        if self.save_error is not None:
            out["unsaved"] = True
        return out
