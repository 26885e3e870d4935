"""The PPC pipeline the daemon runs each tick in TARGET mode: target(s) in, set-points out.

Modes (paper §II.A, §V.B and two baselines):

- ``ik-only``       P = IK(T)
- ``ppc``           P = IK(T) + Pcomp(T − FK(IK(T)))
- ``ppc-ahead``     the same for the target ``ahead_ticks`` on (T ← T_{i+k}): the nets map
                    *measured* pressure to the tip, so the lag from set-point to chamber
                    pressure (≈ 8 ticks on the twin at 75 mm/s) is otherwise not made up
- ``ppc-ikp``       PPC with IKP, whose input is the target 10 ticks ahead
- ``linear``        P = ridge map(T)
- ``linear-ahead``  P = ridge map(T 10 ticks ahead)

always clipped to the configured pressure limits. The recurrent state of every net is reset
on `reset` (the daemon calls it on resume), on a mode change, and when the tick numbers
passed to `step` are not consecutive (a gap in targets): a state built on a different
trajectory would otherwise steer the first ticks after the gap.

`estimate` runs a separate FK stream on the measured pressures: a live end-point estimate
(a proprioceptive "virtual mocap"), through the ``estimator`` net when the models folder has
one, else through the chain's ``fk``, folded where that reproduces the net (`lean_stream`).
They are two roles: the chain's FK is the one P-comp was trained against (its errors are
P-comp's input), while the estimator only has to be right about the tip, and without a camera
it is the floor of the closed loop. With a `TipFeedback`, every aim is corrected by the online
model of the chain, and `observe` / `mocap` feed it the tip (`tailctl.ppc.feedback`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tailctl.config import N_CHANNELS, Config
from tailctl.ppc.chain import Chain, FusedChain, SeparateChain, TickOutput, lean_stream
from tailctl.ppc.feedback import TipFeedback
from tailctl.ppc.feedback_tuning import FeedbackTuning
from tailctl.ppc.laps import LapLearner, LapTuning
from tailctl.ppc.linear import LinearMap, LinearMapError
from tailctl.ppc.models import LoadedNet, ModelError, load_net, models_dir
from tailctl.ppc.reach import kpa_per_mm

MODES = ("ik-only", "ppc", "ppc-ahead", "ppc-ikp", "linear", "linear-ahead")
#: Networks each mode needs (``ik`` may be swapped for ``ik_gru`` by the evaluation).
NEEDS: dict[str, tuple[str, ...]] = {
    "ik-only": ("ik",),
    "ppc": ("ik", "fk", "pcomp"),
    "ppc-ahead": ("ik", "fk", "pcomp"),
    "ppc-ikp": ("ikp", "fk", "pcomp"),
    "linear": (),
    "linear-ahead": (),
}
NET_NAMES = ("ik", "ikp", "fk", "pcomp", "ik_gru", "estimator")
#: Nets a folder may leave out without that being an error (the FK estimates instead).
OPTIONAL = ("estimator",)


class PipelineError(Exception):
    """A mode that cannot run (its models failed to load) or a non-finite result."""


@dataclass
class Models:
    """What loaded from a models folder, and why the rest did not."""

    directory: Path
    nets: dict[str, LoadedNet] = field(default_factory=dict)
    linear: LinearMap | None = None
    errors: dict[str, str] = field(default_factory=dict)

    def why_not(self, mode: str, ik: str = "ik") -> str | None:
        """None if ``mode`` can run, else the reason (first failing model)."""
        if mode not in MODES:
            return f"unknown mode {mode!r} (modes: {', '.join(MODES)})"
        if mode.startswith("linear"):
            return None if self.linear is not None else self.errors.get("linear", "no linear map")
        for name in _needs(mode, ik):
            if name not in self.nets:
                return self.errors.get(name, f"model {name} not loaded")
        return None


def _chain_of(mode: str) -> str:
    """ppc-ahead runs the ppc chain on shifted targets."""
    return "ppc" if mode == "ppc-ahead" else mode


def _needs(mode: str, ik: str) -> tuple[str, ...]:
    return tuple(ik if n == "ik" else n for n in NEEDS[mode])


def load_models(directory: str | Path, names: tuple[str, ...] = NET_NAMES) -> Models:
    """Load every net it can; failures are kept as reasons, not raised."""
    models = Models(directory=Path(directory))
    for name in names:
        if name in OPTIONAL and not (models.directory / f"{name}.json").is_file():
            continue
        try:
            net = load_net(models.directory, name)
        except ModelError as exc:
            models.errors[name] = str(exc)
            continue
        if net.meta.channels != N_CHANNELS:
            # The file format takes any channel count; this valve bank has exactly 10.
            models.errors[name] = (
                f"{net.path}: {net.meta.channels} pressure channels, the valve bank drives "
                f"{N_CHANNELS}"
            )
        else:
            models.nets[name] = net
    try:
        models.linear = LinearMap.read(models.directory)
    except LinearMapError as exc:
        models.errors["linear"] = str(exc)
    return models


class Pipeline:
    """Set-points for one tick from the target now and the target ``lookahead`` ticks ahead."""

    def __init__(
        self,
        models: Models,
        mode: str,
        min_kpa: float,
        max_kpa: float,
        fused: bool = True,
        ik: str = "ik",
        ahead_ticks: int = 8,
        feedback: TipFeedback | None = None,
    ) -> None:
        self.models = models
        self.ahead_ticks = ahead_ticks
        self.feedback = feedback
        self.min_kpa, self.max_kpa = float(min_kpa), float(max_kpa)
        self.fused = fused
        self.ik = ik
        self._chains: dict[str, Chain] = {}
        #: Pressures per mm of aim past the IK's part (`TipFeedback.beyond`), by chain, and
        #: why a chain has none (an IK whose pressures do not follow the target).
        self._reach: dict[str, np.ndarray] = {}
        self.reach_error: str | None = None
        self._mode = ""
        self._last_tick: int | None = None
        self.estimator = "estimator" if "estimator" in models.nets else "fk"
        #: Why an estimator file that is there did not load (the estimate then uses the FK).
        self.estimator_error = models.errors.get("estimator")
        net = models.nets.get(self.estimator)
        self._estimator = lean_stream(net) if net is not None else None
        self.set_mode(mode)

    @property
    def mode(self) -> str:
        return self._mode

    @property
    def lookahead(self) -> int:
        """Ticks ahead of now the ``ahead`` target of `step` must be."""
        if self._mode == "ppc-ikp":
            return int(self.models.nets["ikp"].meta.lookahead)
        if self._mode == "ppc-ahead":
            return self.ahead_ticks
        if self._mode == "linear-ahead":
            assert self.models.linear is not None
            return int(self.models.linear.lookahead)
        return 0

    def set_mode(self, mode: str) -> None:
        """Switch mode (state reset); `PipelineError` with the reason if it cannot run."""
        reason = self.models.why_not(mode, self.ik)
        if reason is not None:
            raise PipelineError(f"mode {mode} unavailable: {reason}")
        chain = _chain_of(mode)
        if not mode.startswith("linear") and chain not in self._chains:
            self._chains[chain] = self._build(mode)
            try:
                self._reach[chain] = kpa_per_mm(self.models.nets[_needs(mode, self.ik)[0]])
            except ModelError as exc:  # aims then stay within the IK's bound, as without reach
                self.reach_error = str(exc)
        if mode.startswith("linear"):
            assert self.models.linear is not None
            self._reach[chain] = np.asarray(self.models.linear.coef, dtype=np.float64)
        self._mode = mode
        self.reset()

    def _build(self, mode: str) -> Chain:
        nets = [self.models.nets[n] for n in _needs(mode, self.ik)]
        ik, fk, pcomp = [*nets, None, None][:3]
        kind = FusedChain if self.fused else SeparateChain
        return kind(ik, fk, pcomp, self.min_kpa, self.max_kpa)

    def reset(self) -> None:
        chain = self._chains.get(_chain_of(self._mode))
        if chain is not None:
            chain.reset()
        if self._estimator is not None:
            self._estimator.reset()
        if self.feedback is not None:
            self.feedback.reset()
        self._last_tick = None

    @property
    def uses(self) -> tuple[str, ...]:
        """The models the mode's chain and the tip estimate run through (``linear``: the
        ridge map): what the feedback's model of the chain was learned through."""
        chain = ("linear",) if self._mode.startswith("linear") else _needs(self._mode, self.ik)
        estimate = (self.estimator,) if self._estimator is not None else ()
        return tuple(dict.fromkeys((*chain, *estimate)))

    @property
    def feedback_source(self) -> str:
        """What the aims are corrected from now: off, estimate or mocap."""
        return "off" if self.feedback is None else self.feedback.source

    def step(self, tick: int, target: np.ndarray, ahead: np.ndarray) -> TickOutput:
        """Set-points for ``tick``; ``ahead`` is the target for ``tick + lookahead``."""
        target = np.asarray(target, dtype=np.float64)
        ahead = np.asarray(ahead, dtype=np.float64)
        if not (np.isfinite(target).all() and np.isfinite(ahead).all()):
            # Checked before running: a NaN would also poison the recurrent state.
            raise PipelineError(f"non-finite target at tick {tick}: {target}, ahead {ahead}")
        if self._last_tick is not None and tick != self._last_tick + 1:
            self.reset()
        self._last_tick = tick
        fb, aim_tick = self.feedback, 0
        if fb is not None:
            # The aim is the target the tip should reach when these set-points have acted:
            # the look-ahead target, or (no look-ahead) the target now, reached a lag later.
            k = self.lookahead
            aim_tick = tick + (k or fb.tuning.lag_ticks)
            aimed = ahead if k else target
            shift = fb.aim(aim_tick, aimed) - aimed
            target, ahead = target + shift, ahead + shift
        if self._mode.startswith("linear"):
            assert self.models.linear is not None
            src = ahead if self._mode == "linear-ahead" else target
            p = self.models.linear.predict(src)
            out = TickOutput(np.clip(p, self.min_kpa, self.max_kpa), p, np.full(2, np.nan))
        elif self._mode == "ppc-ahead":
            out = self._chains["ppc"].step(ahead, ahead)
        else:
            ik_in = ahead if self._mode == "ppc-ikp" else target
            out = self._chains[self._mode].step(target, ik_in)
        if fb is not None and fb.beyond != (0.0, 0.0):
            out = self._reached(out, fb.beyond)
        if not np.isfinite(out.p_cp).all():
            raise PipelineError(f"mode {self._mode}: non-finite set-point at tick {tick}")
        if fb is not None and (out.p_cp.min() <= self.min_kpa or out.p_cp.max() >= self.max_kpa):
            fb.clipped(aim_tick)
        return out

    def _reached(self, out: TickOutput, beyond: tuple[float, float]) -> TickOutput:
        """Reach: the set-points with the aim's part past the IK's bound along the IK's trend
        (none when the IK has no trend: the aim then stops at the bound)."""
        trend = self._reach.get(_chain_of(self._mode))
        if trend is None:
            return out
        p = np.clip(out.p_cp + np.array(beyond) @ trend, self.min_kpa, self.max_kpa)
        return TickOutput(p, out.p_md, out.t_md)

    def estimate(self, measured_kpa: np.ndarray) -> np.ndarray:
        """FK of the measured pressures: the end-point estimate (NaN without an FK net)."""
        if self._estimator is None:
            return np.full(2, np.nan)
        (y,) = self._estimator.step({"x": np.asarray(measured_kpa, np.float32).reshape(1, 1, -1)})
        return y.reshape(-1).astype(np.float64)

    def observe(
        self, tick: int, estimate: np.ndarray, mocap: tuple[np.ndarray, int] | None
    ) -> None:
        """The tip at ``tick``: the FK estimate, and a new mocap frame with the tick it was
        captured at (None when no new frame arrived)."""
        if self.feedback is None:
            return
        self.feedback.observe(tick, estimate)
        if mocap is not None:
            self.feedback.mocap(mocap[1], mocap[0], tick)


def open_pipeline(
    directory: str | Path,
    mode: str,
    min_kpa: float,
    max_kpa: float,
    fused: bool = True,
    ahead_ticks: int = 8,
    feedback: TipFeedback | None = None,
) -> Pipeline:
    """Load a models folder and start in ``mode``: `PipelineError` naming what is wrong."""
    return Pipeline(
        load_models(directory),
        mode,
        min_kpa,
        max_kpa,
        fused=fused,
        ahead_ticks=ahead_ticks,
        feedback=feedback,
    )


def feedback_from_config(cfg: Config, kind: type[TipFeedback] = TipFeedback) -> TipFeedback | None:
    """``ppc.feedback`` (None when off), aimed with the look-ahead of ``ppc.ahead_ticks``;
    ``kind``: a subclass to build instead (the evaluation's oracle)."""
    ppc = cfg.ppc
    if ppc.feedback == "off":
        return None
    period = 1.0 / cfg.control.rate_hz
    return kind(
        ppc.feedback,
        FeedbackTuning(
            lag_ticks=ppc.ahead_ticks,
            max_mm=ppc.feedback_max_mm,
            reach_mm=ppc.feedback_reach_mm,
        ),
        mocap_timeout_ticks=max(1, round(ppc.mocap_timeout_ms / 1000.0 / period)),
        period_s=period,
        laps=LapLearner(LapTuning(max_mm=ppc.feedback_max_mm)) if ppc.lap_learning else None,
    )


def pipeline_from_config(cfg: Config, models: Models | None = None) -> Pipeline:
    """The daemon's pipeline: ``ppc.models_dir`` (unset: the shipped models; ``models``: that
    folder already loaded, for another start in one process), ``ppc.mode``,
    ``ppc.ahead_ticks``, clipped to ``limits``; `PipelineError` names what is wrong."""
    if models is None:
        directory = models_dir(cfg.resolve(cfg.ppc.models_dir) if cfg.ppc.models_dir else None)
        models = load_models(directory)
    return Pipeline(
        models,
        cfg.ppc.mode,
        cfg.limits.min_kpa,
        cfg.limits.max_kpa,
        ahead_ticks=cfg.ppc.ahead_ticks,
        feedback=feedback_from_config(cfg),
    )


def pipeline_or_reason(cfg: Config) -> tuple[Pipeline | None, str | None]:
    """`pipeline_from_config`, or None and why not: the daemon runs PRESSURE mode either way."""
    try:
        return pipeline_from_config(cfg), None
    except (PipelineError, ModelError, OSError) as exc:
        return None, f"ppc unavailable: {exc}"
