"""A lossy link (Wi-Fi between the quadruped and its tail): the daemon follows its plan.

Lock-step on the twin with the real drivers. The link loses a burst of 4 datagrams (80 ms)
once a second plus 5 % at random (`lossy.LossyLink`); chunks carry 10 samples (200 ms).
"""

from __future__ import annotations

import numpy as np
import pytest
from lossy import LossyLink

from tailctl.config import load, with_backend
from tailctl.control.safety import Command, State
from tailctl.daemon import Daemon, LockStep
from tailctl.evaluation import evaluate
from tailctl.ppc import trajectories
from tailctl.ppc.models import SHIPPED_MODELS
from tailctl.ppc.pipeline import load_models, pipeline_from_config
from tailctl.sim import SimRig

CHUNK = 10


@pytest.fixture(scope="module")
def models():  # type: ignore[no-untyped-def]
    return load_models(SHIPPED_MODELS)


def test_circle_over_a_lossy_link_never_holds_and_tracks_like_lossless(models) -> None:  # type: ignore[no-untyped-def]
    cfg = with_backend(load(None), "mock")
    case = evaluate.Case("circle", 75.0, loops=2)
    link = LossyLink(seed=0)
    # closed_loop raises as soon as the daemon leaves RUN: zero HOLDs while plan remains.
    lossless = evaluate.closed_loop(cfg, models, case, "ppc-ahead", chunk=CHUNK)
    lossy = evaluate.closed_loop(cfg, models, case, "ppc-ahead", chunk=CHUNK, lost=link.lost)
    n = len(evaluate.plan(case).targets)
    assert link.lost_count > 0.1 * n  # the link really lost that much (4/50 + 5 %)
    a, b = lossless.row()["nrmse_pct"], lossy.row()["nrmse_pct"]
    assert abs(b - a) <= 0.2, (a, b)
    assert not np.allclose(lossless.achieved, lossy.achieved)  # the loss did change the run


def _stream_then_stop(daemon: Daemon, steps: LockStep, put, seconds: float) -> list:  # type: ignore[no-untyped-def]
    """Chunks through the lossy link for ``seconds``, then none; every record, and the time
    the plan of the last delivered chunk ran out (its last row's tick + one period)."""
    link = LossyLink(seed=3)
    daemon.inputs.put_command(Command.RESUME, steps.now)
    records, plan_end = [], None
    for i in range(round(seconds / daemon.period)):
        if not link.lost(i):
            put(i, steps.now)
            plan_end = steps.now + CHUNK * daemon.period
        records.append(steps.tick())
    assert plan_end is not None
    after = steps.run(seconds=3.0, until=lambda r: r.state is State.SAFE)
    return [records, after, plan_end]


@pytest.mark.parametrize("kind", ["pressure", "target"])
def test_hold_comes_within_100_ms_after_the_plan_runs_out_and_not_before(kind: str) -> None:
    cfg = with_backend(load(None), "mock")
    path = trajectories.circle(radius_mm=40.0)
    levels = 100.0 + 20.0 * np.sin(np.arange(4000) / 25.0)
    with SimRig(cfg) as rig:
        pipeline = pipeline_from_config(rig.cfg) if kind == "target" else None
        daemon = Daemon(rig.cfg, rig.hardware, pipeline=pipeline)
        steps = LockStep(daemon, rig.twin.step)

        def put(i: int, now: float) -> None:
            if kind == "target":
                daemon.inputs.put_targets(path[np.arange(i, i + CHUNK) % len(path)], now, i)
            else:
                rows = np.repeat(levels[i : i + CHUNK, None], 10, axis=1)
                daemon.inputs.put_pressure(rows, now, i)

        streaming, after, plan_end = _stream_then_stop(daemon, steps, put, seconds=4.0)
        assert {r.state for r in streaming[1:]} == {State.RUN}
        sup = daemon.supervisor
        assert sup.gaps_bridged > 0 and sup.longest_gap_s >= 0.1  # 80 ms burst + one tick
        hold = next(r for r in after if r.state is State.HOLD)
        assert all(r.state is State.RUN for r in after if r.t < plan_end)
        assert 0.0 < hold.t - plan_end <= 0.100, hold.t - plan_end
        assert hold.reason.startswith("targets stale: ")
        assert "ms past the plan's last row" in hold.reason
        safe = after[-1]
        assert safe.state is State.SAFE and safe.valves == 0
        assert safe.t - hold.t == pytest.approx(cfg.safety.stale_safe_s, abs=0.021)
