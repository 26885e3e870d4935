"""The tail on a moving base (paper §V): the twin's torso, TORSO and TARGET_WORLD through the
daemon's gate and router, the coordinated-motion figures, and staleness of a TORSO stream."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from tailctl.config import Config, with_backend
from tailctl.control.safety import State
from tailctl.control.torso import TorsoCompensation, rotation
from tailctl.daemon.inputs import Inputs, route
from tailctl.evaluation import coordinated as co
from tailctl.hal.valves import ValveState
from tailctl.net import protocol as p
from tailctl.net.gate import Gate
from tailctl.ppc.models import models_dir
from tailctl.ppc.pipeline import load_models
from tailctl.sim import SimRig
from tailctl.sim.base import MovingBase, Sway, still

CFG = with_backend(Config(), "mock")


@pytest.fixture(scope="module")
def shipped():  # type: ignore[no-untyped-def]
    return load_models(models_dir(None))


def _settle(rig: SimRig, seconds: float = 3.0) -> None:
    for _ in range(round(seconds / 0.02)):
        rig.twin.step(0.02)


# ----------------------------------------------------------------- the twin's moving base


def test_gravity_turns_into_the_tail_base_frame_and_pitch_changes_the_sag() -> None:
    sag = {}
    for pitch in (-15.0, 0.0, 15.0):
        with SimRig(CFG, base=MovingBase(CFG.mount, still(0.0, pitch))) as rig:
            g = rig.twin.mech.model.opt.gravity
            # Nose down (+pitch) raises the tail: gravity pulls along +X, towards the root.
            assert g[0] == pytest.approx(9.81 * math.sin(math.radians(pitch)), abs=1e-9)
            assert g[2] == pytest.approx(-9.81 * math.cos(math.radians(pitch)), abs=1e-9)
            _settle(rig)
            sag[pitch] = -rig.twin.tip_mm[1]
    assert sag[0.0] > 1.0  # the horizontal tail sags
    for pitch in (-15.0, 15.0):  # less of gravity is across the tail
        assert sag[pitch] == pytest.approx(sag[0.0] * math.cos(math.radians(15.0)), rel=0.05)


def test_gravity_is_the_world_vertical_turned_by_the_torso() -> None:
    for mirror in (False, True):
        mount = dataclasses.replace(CFG.mount, mirror_y=mirror)
        base = MovingBase(mount, still(23.0, -11.0))
        flip = np.array([1.0, -1.0 if mirror else 1.0, 1.0])
        r = rotation(np.array([23.0]), np.array([-11.0]))[0]  # the daemon's R1
        assert np.allclose(base.rotation(0.0), r)
        assert np.allclose(base.gravity(0.0), flip * (r.T @ [0, 0, -9.81]))


def test_the_inactive_tail_follows_the_papers_rigid_model_in_the_world_frame() -> None:
    """Q = R1·(t1 + t2) − t1 (paper §V.A) up to the sag, and mocap reports both frames."""
    yaw, pitch = 10.0, -6.0
    with SimRig(CFG, base=MovingBase(CFG.mount, still(yaw, pitch))) as rig:
        base_frames, world_frames = [], []
        rig.twin.on_mocap(lambda t, y, z: base_frames.append((y, z)))
        rig.twin.on_mocap(lambda t, y, z: world_frames.append((y, z)), frame="world")
        _settle(rig)
        t1, t2 = np.array(CFG.mount.com_to_root_mm), np.array(CFG.mount.root_to_tip_mm)
        rigid = (rotation(np.array([yaw]), np.array([pitch]))[0] @ (t1 + t2) - t1)[1:]
        world = rig.twin.tip_world_mm
        assert np.hypot(*(world - rigid)) < 4.0  # the sag is ≈ 3 mm
        assert abs(world[0]) > 70.0  # and the torso moved Q far
        assert np.allclose(base_frames[-1], rig.twin.tip_mm, atol=1.5)  # 0.2 mm noise
        assert np.allclose(world_frames[-1], world, atol=1.5)
    with pytest.raises(ValueError, match="moving base"):
        SimRig(CFG).twin.on_mocap(print, frame="world")


def test_the_moving_base_twin_is_deterministic_in_lock_step() -> None:
    motion = Sway("both", 13.0, 20.8, 1)
    tips = []
    for _ in range(2):
        with SimRig(CFG, seed=3, base=MovingBase(CFG.mount, motion)) as rig:
            rig.hardware.valves.write([ValveState.INFLATE] * 5 + [ValveState.DEFLATE] * 5)
            for _ in range(60):
                rig.twin.step(0.02)
            tips.append(rig.twin.tip_world_mm.copy())
    assert np.array_equal(tips[0], tips[1])


def test_a_saved_moving_base_run_continues_bit_for_bit() -> None:
    with SimRig(CFG, seed=1, base=MovingBase(CFG.mount, Sway("both", 13.0, 20.8, 1))) as rig:
        rig.hardware.valves.write([ValveState.INFLATE] * 3 + [ValveState.HOLD] * 7)
        for _ in range(3):
            rig.twin.step(0.0045)  # off the tilt period, so the restore must know its phase
        saved = rig.twin.state()
        for _ in range(40):
            rig.twin.step(0.02)
        first = rig.twin.tip_world_mm.copy()
        rig.twin.restore(saved)
        for _ in range(40):
            rig.twin.step(0.02)
        assert np.array_equal(rig.twin.tip_world_mm, first)


def test_sway_follows_the_papers_rate_and_rests_outside_its_cycles() -> None:
    pose = Sway("yaw", 13.0, 2.6, 3, start_s=1.0)
    assert pose.cycles_s == (1.0, 61.0) and pose.end_s == 61.0
    assert pose(0.5) == (0.0, 0.0) and pose(61.5) == (0.0, 0.0)
    assert pose(1.0 + 5.0) == pytest.approx((13.0, 0.0))  # a quarter of the 20 s period
    t = np.linspace(1.0, 61.0, 60_001)
    yaw = np.array([pose(x)[0] for x in t])
    assert np.mean(np.abs(np.diff(yaw))) / (t[1] - t[0]) == pytest.approx(2.6, rel=1e-3)
    # Both: a circle of the two angles, entered and left by a ramp of the pitch.
    both = Sway("both", 13.0, 2.6, 1)
    assert both.cycles_s == (5.0, 25.0) and both.end_s == 30.0
    t = np.linspace(0.0, 30.0, 30_001)
    angles = np.array([both(x) for x in t])
    assert np.abs(np.diff(angles, axis=0)).max() < 0.01  # never a jump
    circle = angles[(t >= 5.0) & (t <= 25.0)]
    assert np.allclose(np.hypot(*circle.T), 13.0)


# ------------------------------------------------------------ datagrams and their frames


def _routed(kinds_rows: list[tuple[p.Kind, list]]) -> tuple[Inputs, TorsoCompensation]:
    gate = Gate(CFG.net, CFG.limits)
    torso = TorsoCompensation(CFG.mount, CFG.net.workspace_radius_mm)
    inputs = Inputs(ppc_unavailable=None)
    for seq, (kind, rows) in enumerate(kinds_rows, start=1):
        msg = gate.check(p.encode_samples(kind, rows, seq, 0), ("10.0.0.2", 1), 0.0)
        assert msg is not None and msg.kind is kind
        route(inputs, torso, msg, 0.0)
    return inputs, torso


def test_target_world_is_composed_with_the_newest_torso_pose() -> None:
    aim = [[10.0, -40.0], [12.0, -42.0]]
    inputs, torso = _routed([(p.Kind.TORSO, [[0.0, -8.0]]), (p.Kind.TARGET_WORLD, aim)])
    assert inputs.mode == "target"
    expected = torso.targets([[0.0, -8.0]] * 2, np.array(aim))
    assert np.allclose(inputs.targets.rows, expected)
    assert not np.allclose(expected, aim, atol=5.0)  # the torso's pitch is compensated
    # TARGET is in the tail-base frame: taken as sent, and it ends the world plan.
    inputs, torso = _routed(
        [(p.Kind.TARGET_WORLD, aim), (p.Kind.TARGET, [[5.0, 6.0]]), (p.Kind.TORSO, [[4.0, 0]])]
    )
    assert np.allclose(inputs.targets.rows, torso.targets([[4.0, 0.0]]))
    # Without a torso pose the world frame is the tail-base frame.
    inputs, _ = _routed([(p.Kind.TARGET_WORLD, aim)])
    assert np.allclose(inputs.targets.rows, aim)


# ----------------------------------------------------------------- through the daemon


@pytest.mark.parametrize(
    ("motion", "feedback", "rmse_pct"), [("yaw", "estimate", 4.0), ("pitch", "mocap", 1.5)]
)
def test_torso_stream_keeps_q_near_q0_on_the_moving_base(  # type: ignore[no-untyped-def]
    shipped, motion: str, feedback: str, rmse_pct: float
) -> None:
    """One cycle, ±13° at the paper's 2.6 °/s, through the daemon's gate and router.

    The inactive tail's Q swings ±104 mm (the virtual range, ≈ 208 mm). Bounds: never
    further from q0 than 10 % of that range (the paper's RMSE is 9.3 %); RMSE within 4 % of
    it without a camera (the default config: FK-estimate feedback; the three-cycle figure of
    the evaluation is the 3 % acceptance, one cycle here measures 3.0 %) and within the 1.5 %
    acceptance with a camera on the robot (measured 0.5 %).
    """
    axis = 0 if motion == "yaw" else 1
    pose = Sway(motion, 13.0, 2.6, 1, start_s=co.SETTLE_S)
    trace = co.drive(CFG, pose, pose.end_s, co.torso_stream(pose), shipped, feedback)
    t, q = trace.array("t"), trace.array("world")
    moving = t >= co.SETTLE_S
    lever = np.linalg.norm(np.add(CFG.mount.com_to_root_mm, CFG.mount.root_to_tip_mm))
    virtual_range = 2 * lever * math.sin(math.radians(13.0))
    err = q[moving]
    assert np.sqrt(np.mean(err[:, axis] ** 2)) <= rmse_pct / 100 * virtual_range
    assert np.abs(err).max() <= 0.10 * virtual_range
    # The tail did the work: in its own frame the tip swung almost the whole range.
    base = trace.array("base")[moving, axis]
    assert base.max() - base.min() > 0.85 * virtual_range


def test_a_torso_stream_that_stops_gives_hold_then_safe(shipped) -> None:  # type: ignore[no-untyped-def]
    from tailctl.daemon import Daemon, LockStep
    from tailctl.evaluation.evaluate import _pipeline

    pose = Sway("pitch", 13.0, 10.4, 1)
    with SimRig(CFG, base=MovingBase(CFG.mount, pose)) as rig:
        daemon = Daemon(rig.cfg, rig.hardware, pipeline=_pipeline(shipped, "ppc-ahead", "ik", CFG))
        steps = LockStep(daemon, rig.twin.step)
        robot = co.Robot(rig.cfg, daemon, daemon.period)
        robot.command(p.Command.RESUME, steps.now)
        for _ in range(100):
            robot.send(p.Kind.TORSO, np.array([pose(steps.now)]), steps.now)
            assert steps.tick().state is State.RUN
        last = steps.now - daemon.period
        records = steps.run(seconds=4.0, until=lambda r: r.state is State.SAFE)
    hold = next(r for r in records if r.state is State.HOLD)
    assert hold.t - last <= CFG.safety.stale_hold_ms / 1000 + 0.021
    # HOLD keeps the last set-points: the extrapolated plan is not followed past its end.
    assert np.allclose(hold.setpoints, records[records.index(hold) - 1].setpoints)
    safe = records[-1]
    assert safe.state is State.SAFE and "stale" in safe.reason and safe.valves == 0
    assert safe.t - hold.t == pytest.approx(CFG.safety.stale_safe_s, abs=0.021)


def test_the_bucket_pick_reaches_a_world_target_while_the_torso_pitches(shipped) -> None:  # type: ignore[no-untyped-def]
    row, _ = co.bucket(CFG, shipped)
    torso_only = np.array(CFG.mount.com_to_root_mm) + CFG.mount.root_to_tip_mm
    # The torso alone would bring Q this far down; the tail adds the rest of the 150 mm.
    drop = -(rotation(np.array([0.0]), np.array([co.BUCKET_PITCH_DEG]))[0] @ torso_only)[2]
    assert 60.0 < drop < 120.0
    assert np.hypot(*(np.array(row["reached_mm"]) - co.BUCKET_AIM_MM)) < 10.0
    assert max(row["rmse_y_mm"], row["rmse_z_mm"]) < 10.0


# ------------------------------------------------------------------------------ figures


def test_coordinated_row_figures() -> None:
    t = np.arange(6) * 0.02
    active = np.array([[1.0, 0.0], [-1.0, 0.0], [3.0, 0.0], [1.0, 0.0], [9.0, 9.0], [0, 0]])
    inactive = np.array([[0.0, 0.0], [50.0, 0.1], [-50.0, -0.1], [0.0, 0.0], [99, 99], [0, 0]])
    scored = np.array([True, True, True, True, False, False])
    row = co.Coordinated("yaw", 2.6, "mocap", t, active, inactive, scored).row()
    assert row["rmse_y_mm"] == pytest.approx(math.sqrt(3.0), abs=1e-3)
    assert row["mean_err_y_mm"] == 1.0 and row["sd_y_mm"] == pytest.approx(math.sqrt(2), abs=1e-3)
    assert row["virtual_range_y_mm"] == 100.0 and row["virtual_range_z_mm"] == 0.2
    assert row["rmse_y_pct"] == pytest.approx(100 * math.sqrt(3.0) / 100.0, abs=1e-3)
    assert row["rmse_z_pct"] is None  # yaw does not drive Z


def test_report_files_and_the_cli_needs_the_twin(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    from tailctl.cli import main

    t = np.arange(50) * 0.02
    inactive = np.column_stack((100 * np.sin(t), np.zeros(50)))
    runs = [
        co.Coordinated("yaw", 2.6, fb, t, inactive * k, inactive, t > 0.1)
        for fb, k in (("off", 0.1), ("mocap", 0.01))
    ]
    rows = [r.row() for r in runs]
    written = co.write(rows, runs, tmp_path)
    assert [p.name for p in written] == ["coordinated.json", "coordinated_yaw_2.6.png"]
    assert json.loads(written[0].read_text())["rows"] == rows
    assert written[1].stat().st_size > 10_000
    assert main(["eval", "--coordinated"]) == 2
    assert "--sim" in capsys.readouterr().err


def test_sim_bench_runs_on_the_moving_base(capsys) -> None:  # type: ignore[no-untyped-def]
    from tailctl.cli import main

    assert main(["sim", "bench", "--moving-base", "--json", "--seconds", "0.4"]) == 0
    figures = json.loads(capsys.readouterr().out)
    assert figures["moving_base"] is True and figures["sim_s"] == pytest.approx(0.4)
    assert figures["realtime_factor"] > 0 and figures["cpu_realtime_factor"] > 0
