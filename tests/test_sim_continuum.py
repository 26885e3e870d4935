"""The continuum plant family behind the mock buses: driven through the real drivers (valves
written to the mock PCF8575s, pressures read from the mock AD7606s), as the daemon drives it."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from tailctl.cli import main
from tailctl.config import Config
from tailctl.hal.valves import ValveState
from tailctl.learn.dataset import Dataset
from tailctl.sim.continuum import ContinuumTail
from tailctl.sim.continuum_params import (
    ContinuumParams,
    chamber_angles_rad,
    continuum_tail,
    leaking_channels,
)
from tailctl.sim.params import TwinParams
from tailctl.sim.rig import SimRig
from tailctl.sim.twin import TailTwin
from tailctl.telemetry.recorder import read_recording

TICK = 0.02
CFG = Config()


def _valves(rig: SimRig, channel: int | None, state: ValveState) -> None:
    states = [ValveState.HOLD] * 10
    if channel is not None:
        states[channel] = state
    rig.hardware.valves.write(states)


def _pulse(rig: SimRig, channel: int, seconds: float, sample_s: float) -> np.ndarray:
    """Inflate ``channel`` for ``seconds``, then hold; the tip (y, z) every ``sample_s``."""
    rest = rig.twin.tip_mm
    _valves(rig, channel, ValveState.INFLATE)
    rig.twin.step(seconds)
    _valves(rig, None, ValveState.HOLD)
    tips = []
    for _ in range(round(4.0 / sample_s)):
        rig.twin.step(sample_s)
        tips.append(rig.twin.tip_mm - rest)
    return np.array(tips)


def test_the_rig_picks_the_family_from_its_parameters() -> None:
    low = dataclasses.replace(CFG, safety=dataclasses.replace(CFG.safety, supply_kpa=130.0))
    with SimRig(low, continuum_tail(0)) as rig:
        assert isinstance(rig.twin, ContinuumTail) and rig.twin.params == continuum_tail(0)
        assert np.allclose(rig.hardware.read().kpa, 101.325, atol=1.0)  # at rest: ambient
        rig.hardware.valves.write([ValveState.INFLATE] * 5 + [ValveState.DEFLATE] * 5)
        rig.twin.step(4.0)
        kpa = rig.hardware.read().kpa  # supply and vacuum are the config's
    assert np.allclose(kpa[:5], 130.0, atol=1.0) and np.allclose(kpa[5:], 40.0, atol=1.0)
    with SimRig(CFG) as rig, SimRig(CFG, TwinParams()) as default:
        assert isinstance(rig.twin, TailTwin) and isinstance(default.twin, TailTwin)


@pytest.mark.parametrize("channel", [0, 3, 6])
def test_a_chamber_bends_the_tip_away_from_itself_on_the_rotated_ring(channel: int) -> None:
    params = continuum_tail(0)
    rotation = params.ring_rotation_deg[channel // 5]
    assert abs(rotation) > 20.0  # else the nominal angle would pass too
    with SimRig(CFG, params) as rig:
        shift = _pulse(rig, channel, 0.3, TICK)[-50:].mean(axis=0)  # the last second
        kpa = rig.hardware.read().kpa
    assert kpa[channel] > 115.0 and np.argmax(kpa) == channel
    psi = chamber_angles_rad(params)[channel]
    away = -np.array([np.cos(psi), np.sin(psi)])
    bearing = np.degrees(np.arccos(shift @ away / np.linalg.norm(shift)))
    assert np.linalg.norm(shift) > 5.0 and bearing < 12.0
    nominal = np.radians(72.0 * (channel % 5))
    naive = -np.array([np.cos(nominal), np.sin(nominal)])
    off = np.degrees(np.arccos(shift @ naive / np.linalg.norm(shift)))
    assert off > bearing + 10.0


def test_a_pressure_step_overshoots_and_rings() -> None:
    with SimRig(CFG, ContinuumParams()) as rig:
        tips = _pulse(rig, 0, 0.06, 0.005)
    final = tips[-100:].mean(axis=0)  # the last 0.5 s
    along = tips @ final / np.linalg.norm(final)
    overshoot = (along.max() - np.linalg.norm(final)) / np.linalg.norm(final)
    assert overshoot > 0.4
    residual = along - np.linalg.norm(final)
    crossings = np.count_nonzero(np.diff(np.sign(residual[:400])) != 0)  # first 2 s
    assert crossings >= 6  # 3.5 Hz ringing, not a slow first-order creep


def _loop_area(params: ContinuumParams) -> float:
    """Area between the rising and the falling branch of tip (along the bend) vs measured
    pressure, channel 0 ramped slowly (20 s) 0 → 45 → 0 kPa gauge while the other chambers
    stay shut, over the product of the ranges."""
    with SimRig(CFG, params, seed=1) as rig:
        up = np.linspace(101.3, 146.3, 500)
        kpa, tip = [], []
        for target in np.concatenate([up, up[::-1]]):
            p = rig.hardware.read().kpa[0]
            state = ValveState.INFLATE if p < target - 0.4 else ValveState.HOLD
            _valves(rig, 0, ValveState.DEFLATE if p > target + 0.4 else state)
            kpa.append(p)
            tip.append(-rig.twin.tip_mm[0])  # channel 0 bends the nominal tail towards −Y
            rig.twin.step(TICK)
    kpa_a, tip_a = np.array(kpa), np.array(tip)
    edges = np.linspace(105.0, 142.0, 15)
    half = len(up)

    def branch(part: slice) -> np.ndarray:
        which = np.digitize(kpa_a[part], edges)
        return np.array([tip_a[part][which == i].mean() for i in range(1, len(edges))])

    gap = branch(slice(half, None)) - branch(slice(0, half))  # falling above rising
    return float(np.sum(gap) * (edges[1] - edges[0]) / (np.ptp(kpa_a) * np.ptp(tip_a)))


def test_a_slow_pressure_ramp_draws_a_hysteresis_loop() -> None:
    hysteretic = _loop_area(ContinuumParams())
    linear = _loop_area(ContinuumParams(bw_friction_fraction=0.0))
    assert hysteretic > 0.05 and hysteretic > 4 * linear


def _drain_kpa(params: ContinuumParams, channel: int) -> float:
    """Pressure lost in 3 s by ``channel``'s chamber, inflated alone and then shut."""
    with SimRig(CFG, params) as rig:
        _valves(rig, channel, ValveState.INFLATE)
        rig.twin.step(0.25)
        _valves(rig, None, ValveState.HOLD)
        rig.twin.step(1.0)  # the ringing dies down
        before = rig.hardware.read().kpa[channel]
        rig.twin.step(3.0)
        assert before > 120.0
        return float(before - rig.hardware.read().kpa[channel])


def test_only_the_leaking_channels_drain_a_closed_chamber() -> None:
    seed = next(s for s in range(20) if leaking_channels(continuum_tail(s)))
    params = continuum_tail(seed)
    leaking = leaking_channels(params)
    tight = [k for k in range(10) if k not in leaking][:3]
    assert len(leaking) == 2
    assert all(_drain_kpa(params, k) > 5.0 for k in leaking)
    assert all(abs(_drain_kpa(params, k)) < 1.0 for k in tight)


def test_state_and_restore_continue_bit_for_bit() -> None:
    with SimRig(CFG, continuum_tail(4), seed=2) as rig:
        frames: list[tuple[float, float, float]] = []
        rig.twin.on_mocap(lambda t, y, z: frames.append((t, y, z)))
        _pulse(rig, 2, 0.1, 0.1)
        saved = rig.twin.state()
        n = len(frames)

        def run() -> tuple[np.ndarray, ...]:
            del frames[n:]
            rig.hardware.valves.write([ValveState.DEFLATE] * 5 + [ValveState.INFLATE] * 5)
            rig.twin.step(0.137)
            rig.hardware.valves.write([ValveState.HOLD] * 10)
            rig.twin.step(0.5)
            return (
                rig.twin.tip_mm,
                rig.twin.pressures_kpa,
                rig.hardware.read().kpa,
                np.array(frames[n:]),
            )

        first = run()
        rig.twin.restore(saved)
        second = run()
    assert len(first[3]) > 50
    for a, b in zip(first, second, strict=True):
        assert np.array_equal(a, b)


def test_seeds_draw_different_tails_and_the_same_seed_the_same_tail() -> None:
    assert continuum_tail(5) == continuum_tail(5)
    tails = [continuum_tail(s) for s in range(8)]
    rotations = {t.ring_rotation_deg for t in tails}
    assert len(rotations) == 8
    assert any(leaking_channels(t) for t in tails) and any(not leaking_channels(t) for t in tails)
    responses = []
    for seed in (1, 2):
        with SimRig(CFG, continuum_tail(seed)) as rig:
            responses.append(_pulse(rig, 1, 0.2, 0.1)[-1])
    assert np.linalg.norm(responses[0] - responses[1]) > 2.0


def test_moving_base_turns_gravity_and_carries_the_tip() -> None:
    from tailctl.sim.base import MovingBase, Sway

    base = MovingBase(CFG.mount, Sway("both", 13.0, 20.8, 3))
    with SimRig(CFG, ContinuumParams(), base=base) as rig:
        frames: list[tuple[float, float, float]] = []
        rig.twin.on_mocap(lambda t, y, z: frames.append((t, y, z)), frame="world")
        rig.twin.step(1.0)
        turned = rig.twin.state()
        # Gravity in the tail-base frame follows the torso, the tip is carried to the world.
        assert np.allclose(turned.gravity, base.gravity(turned.tilted_at))
        assert np.linalg.norm(rig.twin.tip_world_mm - rig.twin.tip_mm) > 20.0
        assert len(frames) > 100 and abs(frames[-1][1] - rig.twin.tip_mm[0]) > 20.0
    with SimRig(CFG, ContinuumParams()) as still, pytest.raises(ValueError):
        still.twin.on_mocap(lambda t, y, z: None, frame="world")


def test_plant_chain_is_the_default_twin(capsys) -> None:
    outputs = []
    for extra in ([], ["--plant", "chain"]):
        assert main(["sim", "step", "3", "--seconds", "1", "--json", *extra]) == 0
        outputs.append(json.loads(capsys.readouterr().out))
    assert outputs[0] == outputs[1]
    assert main(["sim", "step", "3", "--seconds", "1", "--json", "--plant", "continuum"]) == 0
    assert json.loads(capsys.readouterr().out) != outputs[0]


def test_record_on_the_continuum_gives_a_readable_data_set(tmp_path) -> None:
    rec, data = tmp_path / "rec", tmp_path / "data.npz"
    args = ["record", "--sim", "--plant", "continuum", "--tail", "3", "--sets", "2"]
    assert main([*args, "--cycles", "4", "--out", str(rec)]) == 0
    first = read_recording(rec / "set-00")
    assert first.header["plant"] == "continuum"
    drawn = json.loads(json.dumps(dataclasses.asdict(continuum_tail(3))))
    assert first.header["twin_params"] == drawn
    assert len(first) == 200 and np.all(first.ticks["state"][5:] == 2)
    gap = np.abs(first.ticks["kpa"] - first.ticks["setpoint"]).mean(axis=1)
    assert np.all(gap[49::50] < gap[1::50])
    assert main(["dataset", "build", str(rec), "--out", str(data), "--test-sets", "1"]) == 0
    ds = Dataset.load(data)
    assert ds.train == [0] and ds.test == [1]
    assert all(s.kpa.shape == (200, 10) and np.ptp(s.tip, axis=0).min() > 10.0 for s in ds.sets)
    bad = ["record", "--sim", "--plant", "continuum", "--twin", "joint_stiffness_nm_rad=3"]
    assert main([*bad, "--out", str(tmp_path / "x")]) != 0
