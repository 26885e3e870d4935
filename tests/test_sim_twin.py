"""The twin's API contract: determinism, state save/restore, mocap stream, clocks, CLI."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from tailctl.cli import main
from tailctl.config import Config
from tailctl.hal.valves import ValveState
from tailctl.sim import Randomisation, SimRig, TwinParams, WallClockRunner, randomised


def _drive(rig: SimRig, seconds: float, seed: int) -> dict[str, np.ndarray]:
    """Random valve states each 20 ms tick, through the drivers; everything observable."""
    rng = np.random.default_rng(seed)
    frames: list[tuple[float, float, float]] = []
    rig.twin.on_mocap(lambda t, y, z: frames.append((t, y, z)))
    kpa, tip = [], []
    for _ in range(round(seconds / 0.02)):
        rig.hardware.valves.write([ValveState(int(s)) for s in rng.integers(0, 3, 10)])
        rig.twin.step(0.02)
        kpa.append(rig.hardware.read().kpa)
        tip.append(rig.twin.tip_mm)
    return {"kpa": np.array(kpa), "tip": np.array(tip), "mocap": np.array(frames)}


def test_same_seed_and_inputs_give_identical_outputs():
    with SimRig(Config(), seed=11) as a, SimRig(Config(), seed=11) as b:
        run_a, run_b = _drive(a, 1.5, seed=5), _drive(b, 1.5, seed=5)
    for name in run_a:
        np.testing.assert_array_equal(run_a[name], run_b[name])
    with SimRig(Config(), seed=12) as c:
        run_c = _drive(c, 1.5, seed=5)
    assert not np.array_equal(run_a["kpa"], run_c["kpa"])  # the seed reaches the noise


def test_restore_replays_a_run_bit_for_bit():
    with SimRig(Config(), seed=2) as rig:
        _drive(rig, 0.5, seed=1)
        saved = rig.twin.state()
        first = _drive(rig, 1.0, seed=9)
        rig.twin.restore(saved)
        rig.twin.mocap.listeners.clear()
        second = _drive(rig, 1.0, seed=9)
    for name in first:
        np.testing.assert_array_equal(first[name], second[name])


def test_mocap_frames_come_at_120_hz_late_by_the_latency_and_near_the_true_tip():
    params = TwinParams()
    with SimRig(Config(), params=params) as rig:
        delivered: list[tuple[float, float, float, float]] = []
        rig.twin.on_mocap(lambda t, y, z: delivered.append((rig.twin.time, t, y, z)))
        rig.twin.step(2.0)
        rest = rig.twin.tip_mm
    frames = np.array(delivered)
    assert len(frames) == pytest.approx(2.0 * params.mocap_rate_hz, abs=3)
    np.testing.assert_allclose(np.diff(frames[:, 1]), 1.0 / params.mocap_rate_hz, atol=1e-9)
    lateness = frames[:, 0] - frames[:, 1]
    assert np.all(lateness >= params.mocap_latency_s - 1e-9)
    assert np.all(lateness < params.mocap_latency_s + 0.0011)
    settled = frames[frames[:, 1] > 1.5, 2:]
    assert np.abs(settled - rest).max() < 1.2  # ~0.2 mm noise around the settled tip
    assert 0.1 < settled.std(axis=0).mean() < 0.3


def test_wall_clock_runner_keeps_pace_with_real_time():
    with SimRig(Config()) as rig:
        # Load the compiled kernels first: a first step of ~0.2 s would be dropped as lateness
        # (the test failed when run on its own, passed after other twin tests had warmed up).
        rig.twin.step(rig.twin.dt)
        with WallClockRunner(rig.twin) as runner:
            start, twin0 = time.monotonic(), rig.twin.time
            rig.hardware.valves.write([ValveState.INFLATE] + [ValveState.HOLD] * 9)
            time.sleep(0.4)
            with runner.lock:
                elapsed, twin_time = time.monotonic() - start, rig.twin.time - twin0
            reading = rig.hardware.read().kpa[0]
    assert twin_time == pytest.approx(elapsed, abs=0.05)
    assert reading > 104.0  # the daemon-side read sees air arriving in real time


def test_wall_clock_runner_publishes_the_tip_without_its_lock():
    with SimRig(Config()) as rig:
        runner = WallClockRunner(rig.twin)
        rest = runner.tip_mm
        np.testing.assert_array_equal(rest, rig.twin.tip_mm)
        with runner:
            rig.hardware.valves.write([ValveState.INFLATE] * 5 + [ValveState.HOLD] * 5)
            time.sleep(0.5)
            with runner.lock:
                seen, truth = runner.tip_mm, rig.twin.tip_mm
        # A snapshot of the last burst, replaced rather than written in place.
        np.testing.assert_array_equal(seen, truth)
        assert seen is not rest and np.abs(seen - rest).max() > 1.0


def test_randomised_parameters_stay_plausible_and_differ_by_seed():
    base = TwinParams()
    a = randomised(base, np.random.default_rng(1), Randomisation())
    b = randomised(base, np.random.default_rng(2), Randomisation())
    assert a != b
    for p in (a, b):
        ratio = p.inflate_conductance_m3_spa / base.inflate_conductance_m3_spa
        assert 0.7 < ratio < 1.35
        assert abs(p.supply_kpa - base.supply_kpa) <= 10.0
    with SimRig(Config(), params=a) as rig:
        rig.hardware.valves.write([ValveState.INFLATE] + [ValveState.HOLD] * 9)
        rig.twin.step(1.0)
        assert rig.hardware.read().kpa[0] > 120.0


def test_bad_step_duration_is_refused():
    with SimRig(Config()) as rig, pytest.raises(ValueError, match="finite non-negative"):
        rig.twin.step(float("nan"))


def test_bad_plumbing_is_refused():
    with pytest.raises(ValueError, match="permutation"):
        TwinParams(plumbing=(0, 0, 2, 3, 4, 5, 6, 7, 8, 9))


def test_sim_step_verb_prints_one_json_object_and_writes_a_plot(tmp_path, capsys):
    png = tmp_path / "step.png"
    assert main(["sim", "step", "3", "--seconds", "2.5", "--json", "--plot", str(png)]) == 0
    figures = json.loads(capsys.readouterr().out)
    assert figures["channel"] == 3
    assert 0.5 < figures["t90_s"] < 2.0
    assert figures["final_kpa"] > 150.0
    assert png.stat().st_size > 10_000


def test_sim_verbs_reject_a_bad_channel(capsys):
    assert main(["sim", "step", "12"]) == 2
    assert "channel 12" in capsys.readouterr().err
