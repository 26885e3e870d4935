"""The demo's whole path in wall-clock time: client → UDP → daemon → PPC → drivers → twin."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from ppc_nets import export_set

from tailctl.config import load
from tailctl.evaluation import demo, evaluate


@pytest.fixture(scope="module")
def models_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return export_set(tmp_path_factory.mktemp("models"))


def test_a_square_streamed_over_udp_is_tracked_and_scored(models_dir: Path) -> None:
    ran = demo.run(load(None), models_dir, "ppc", speed_mm_s=85.0, loops=1, shapes=("square",))
    (result,) = ran.shapes
    run = result.run
    p = evaluate.plan(evaluate.Case("square", 85.0, 1))
    n = p.scored.stop - p.scored.start
    assert abs(len(run.target) - n) <= 2  # every scored tick came through the daemon
    # The targets the daemon followed are the square that was sent (tick alignment aside).
    assert np.abs(np.abs(run.target).max(axis=0) - 60 * np.sqrt(0.5)).max() < 0.5
    assert np.ptp(run.achieved, axis=0).max() > 1.0  # the twin moved under the PPC
    assert result.telemetry_frames > 0.8 * len(run.target)  # telemetry reached the client
    assert np.isfinite(result.estimate_rmse_mm).all()
    assert "| square | 85 | ppc |" in demo.table([result])
    # The loop's own figures come back: every tick of the run, its lateness measured.
    assert ran.loop.ticks >= len(run.target)
    assert ran.loop.overruns <= ran.loop.skipped
    assert 0 <= ran.loop.lateness_us["p50"] <= ran.loop.lateness_us["max"]
    assert ran.loop.line().startswith(f"deadline loop: {ran.loop.ticks} ticks")
