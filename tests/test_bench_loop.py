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


def test_bench_loop_with_a_foxglove_client_prints_both_windows(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["bench", "loop", "--json", "--seconds", "4", "--viz-client"]) == 0
    figures = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    viz = figures["viz"]
    for window in ("without_client", "with_client"):
        assert viz[window]["seconds"] >= 1.5
        assert viz[window]["lateness_p99_us"] >= viz[window]["lateness_p50_us"] >= 0
        assert viz[window]["cpu_pct"] > 0
        parts = viz[window]["tick_thread_cpu_pct"] + viz[window]["event_loop_cpu_pct"]
        assert 0 < parts <= viz[window]["cpu_pct"] + 0.5  # the threads' shares of the total
    # The client was really there: 8 tick topics (the mock buses have no mocap) in the two
    # client windows, half the run; half of that is the floor.
    assert viz["client_messages"] >= 8 * 0.5 * figures["ticks"] * 0.5
    assert viz["server"]["sent"] >= viz["client_messages"]
    assert isinstance(viz["p99_change_pct"], float) and isinstance(viz["cpu_change_pct"], float)
    # flushes came from the client windows' ticks (viz.update_hz 5: about one in 10 ticks)
    assert viz["flushes"] >= 0.5 * 5 * viz["with_client"]["seconds"]
    assert 0 < viz["flush_ms_p50"] <= viz["flush_ms_max"]
    assert 0 <= viz["ticks_woken_during_a_flush"] <= viz["flushes"]
