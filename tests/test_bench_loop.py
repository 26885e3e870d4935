"""`tailctl bench loop`: the daemon's own loop with a local sender, figures printed as JSON.

Only the figures' presence and the loop's bookkeeping are asserted (timing targets are
benchmark figures, not test assertions).
"""

from __future__ import annotations

import json

import pytest

from tailctl.cli import main


@pytest.mark.parametrize("kind", ["pressure", "target"])
def test_bench_loop_prints_its_figures(kind: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "loop", "--json", "--seconds", "1.5", "--input", kind]) == 0
    figures = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert figures["input"] == kind
    for key in ("lateness_p50_us", "lateness_p99_us", "lateness_max_us", "overruns", "cpu_pct"):
        assert figures[key] is not None and figures[key] >= 0
    assert figures["ticks"] >= 60 and figures["datagrams"] > 30
    assert figures["telemetry_received"] >= figures["ticks"] // 2
    if kind == "pressure":
        assert 0 < figures["udp_to_valve_p50_us"] <= figures["udp_to_valve_p99_us"]
    else:  # TARGET input goes through the PPC, not straight to a set-point
        assert figures["udp_to_valve_p50_us"] is None
