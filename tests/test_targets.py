"""TargetBuffer scheduling, history and staleness; torso end-point compensation."""

from __future__ import annotations

import math
import tracemalloc

import numpy as np
import pytest

from tailctl.config import MountConfig, load
from tailctl.control.targets import TargetBuffer
from tailctl.control.torso import TorsoCompensation, rotation
from tailctl.ppc.trajectories import circle


def test_chunk_sample_i_applies_i_ticks_after_arrival() -> None:
    buf = TargetBuffer(history=100)
    chunk = np.arange(5.0).repeat(2).reshape(5, 2)
    buf.push(50, chunk, seq=3)
    got = [buf.advance(t).copy() for t in range(50, 58)]
    assert [g[0] for g in got] == [0, 1, 2, 3, 4, 4, 4, 4]  # held after the plan runs out
    assert buf.seq == 3
    assert buf.age_ticks(57) == 7
    assert buf.starved_ticks(57) == 3 and buf.remaining_ticks(57) == 0


def test_newer_chunk_replaces_the_rest_of_the_plan() -> None:
    buf = TargetBuffer()
    buf.push(0, np.full((10, 2), 1.0))
    buf.advance(0)
    buf.advance(1)
    buf.push(2, np.array([[5.0, 5.0], [6.0, 6.0]]))
    assert buf.advance(2)[0] == 5.0
    assert buf.advance(3)[0] == 6.0
    assert buf.advance(4)[0] == 6.0


def test_history_holds_the_last_n_targets_oldest_first() -> None:
    buf = TargetBuffer(history=100, rest=(0.0, -1.0))
    assert buf.history().shape == (100, 2) and np.all(buf.history() == (0.0, -1.0))
    path = circle(60.0, 75.0)
    for t in range(len(path)):
        buf.push(t, path[t : t + 11])
        buf.advance(t)
    assert np.array_equal(buf.history(), path[-100:])
    assert np.array_equal(buf.current, path[-1])


def test_lookahead_is_the_plan_after_the_current_tick() -> None:
    buf = TargetBuffer()
    assert np.all(buf.lookahead(3) == 0.0)  # nothing planned: the rest target
    chunk = np.array([[float(i), 0.0] for i in range(12)])
    buf.push(100, chunk)
    buf.advance(100)
    assert buf.lookahead(10)[:, 0].tolist() == list(range(1, 11))
    buf.advance(108)
    # Past the plan's end the look-ahead continues its last step (a lost datagram must not
    # shorten how far ahead the PPC aims) ...
    assert buf.lookahead(5)[:, 0].tolist() == [9.0, 10.0, 11.0, 12.0, 13.0]
    buf.advance(111)
    assert buf.lookahead(3)[:, 0].tolist() == [12.0, 13.0, 14.0]
    # ... but only while the current tick is inside the plan: after it, the last sample.
    buf.advance(112)
    assert buf.current[0] == 11.0 and buf.lookahead(3)[:, 0].tolist() == [11.0] * 3
    # A one-sample plan has no step to continue.
    buf.push(200, np.array([[5.0, 1.0]]))
    buf.advance(200)
    assert buf.lookahead(2).tolist() == [[5.0, 1.0], [5.0, 1.0]]


def test_pressure_chunks_use_the_same_buffer_with_width_ten() -> None:
    buf = TargetBuffer(width=10, history=100, rest=np.full(10, 101.325))
    assert np.all(buf.advance(0) == 101.325)
    buf.push(1, np.full((2, 10), 130.0))
    assert np.all(buf.advance(1) == 130.0)


def test_oversized_chunk_is_truncated_and_counted() -> None:
    buf = TargetBuffer(capacity=8)
    buf.push(0, np.zeros((12, 2)))
    assert buf.truncated == 4 and buf.remaining_ticks(0) == 7


def test_clear_returns_to_rest_and_forgets_plans() -> None:
    buf = TargetBuffer()
    buf.push(0, np.full((50, 2), 30.0))
    buf.advance(0)
    buf.clear()
    assert np.all(buf.advance(1) == 0.0) and buf.age_ticks(1) is None


def test_per_tick_path_allocates_nothing_that_grows() -> None:
    buf = TargetBuffer(history=100)
    chunk = circle()[:11]
    for t in range(200):  # warm up
        buf.push(t, chunk)
        buf.advance(t)
        buf.history()
        buf.lookahead(10)
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for t in range(200, 5200):
        if t % 7:  # some chunks lost: the look-ahead runs past the plan
            buf.push(t, chunk)
        buf.advance(t)
        buf.history()
        buf.lookahead(10)
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = sum(s.size_diff for s in after.compare_to(before, "filename") if s.size_diff > 0)
    assert grown < 4096


# ----------------------------------------------------------------------- torso compensation


def test_rotation_matrices_are_proper_and_follow_the_right_hand_rule() -> None:
    r = rotation(np.array([30.0, 0.0]), np.array([0.0, 30.0]))
    for m in r:
        assert np.allclose(m @ m.T, np.eye(3)) and np.isclose(np.linalg.det(m), 1.0)
    assert np.allclose(r[0] @ [1, 0, 0], [math.cos(math.pi / 6), 0.5, 0])  # yaw: x → +y
    assert np.allclose(r[1] @ [1, 0, 0], [math.cos(math.pi / 6), 0, -0.5])  # pitch: nose down


def test_zero_torso_motion_needs_no_compensation() -> None:
    comp = TorsoCompensation(load(None).mount, 130.0)
    assert np.allclose(comp.targets(np.zeros((3, 2))), 0.0)


def _arc_tip(yz: np.ndarray, length: float = 240.0) -> np.ndarray:
    """Tip (x, y, z) of a constant-curvature tail of ``length`` bent to lateral offset yz."""
    d, lo, hi = float(np.hypot(*yz)), 1e-9, 2.3
    for _ in range(80):  # bisect length·(1 − cos φ)/φ = d (increasing on this range)
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if length * (1 - math.cos(mid)) / mid < d else (lo, mid)
    return np.array([-length * math.sin(lo) / lo, yz[0], yz[1]])


def test_yaw_and_pitch_compensation_puts_q_back_on_q0() -> None:
    mount = MountConfig(com_to_root_mm=(-300.0, 0.0, 0.0), root_to_tip_mm=(-240.0, 0.0, 0.0))
    comp = TorsoCompensation(mount, 200.0)
    (yaw,), (pitch,) = comp.targets([[13.0, 0.0]]), comp.targets([[0.0, 13.0]])
    s = 540.0 * math.sin(math.radians(13.0))  # the paper's first-order q1: 121.5 mm
    # Yawing left swings the tip right, so the tail moves left to keep Q at q0; nose down
    # lifts the tip, so the tail moves down. The bent tail is shorter and the target turns
    # with the torso: the exact target is a few mm short of the paper's q1.
    assert yaw[1] == pytest.approx(0.0, abs=1e-9) and 100.0 < yaw[0] < s - 3.0
    assert pitch[0] == pytest.approx(0.0, abs=1e-9) and -s + 3.0 < pitch[1] < -100.0
    t1 = np.array([-300.0, 0.0, 0.0])
    for angles, target in (([13.0, 0.0], yaw), ([0.0, 13.0], pitch)):
        r = rotation(np.array([angles[0]]), np.array([angles[1]]))[0]
        world = r @ (t1 + _arc_tip(target)) - t1
        assert np.allclose(world[1:], 0.0, atol=0.05)  # Q on q0 for an arc-shaped tail
    # The paper's first-order q1 keeps the straight tail's tip at q0 exactly.
    q1 = comp.displacement([[13.0, 0.0]])[0]
    q = rotation(np.array([13.0]), np.array([0.0]))[0] @ np.array([-540.0, 0.0, 0.0])
    assert np.allclose(q + q1, [-540.0, 0.0, 0.0])


def test_a_world_aim_is_composed_with_the_torso_pose() -> None:
    comp = TorsoCompensation(MountConfig(com_to_root_mm=(-300.0, 0.0, 0.0)), 200.0)
    aim = np.array([[20.0, -30.0]])
    # At rest the world frame is the tail-base frame.
    assert np.allclose(comp.targets([[0.0, 0.0]], aim), aim)
    (target,) = comp.targets([[0.0, -8.0]], aim)
    r = rotation(np.array([0.0]), np.array([-8.0]))[0]
    t1 = np.array([-300.0, 0.0, 0.0])
    assert np.allclose((r @ (t1 + _arc_tip(target)) - t1)[1:], aim[0], atol=0.05)


def test_one_torso_sample_is_extrapolated_at_the_fitted_rate() -> None:
    comp = TorsoCompensation(MountConfig(predict_ms=200.0, rate_window_ms=200.0), 200.0)
    for k in range(10):  # yaw at 5 deg/s, stamped by the sender
        chunk = comp.on_torso([[0.1 * k, 0.0]], now=0.02 * k, stamp_us=20_000 * k)
    assert len(chunk) == 11  # now + 10 ticks ahead
    yaw = 0.9 + 0.1 * np.arange(11)
    assert np.allclose(chunk, comp.targets(np.column_stack((yaw, np.zeros(11)))))
    plan = comp.on_torso([[1.0, 0.0], [2.0, 0.0]], now=0.2, stamp_us=200_000)
    assert len(plan) == 2  # a plan is followed as sent


def test_mirror_y_and_workspace_clamp() -> None:
    mount = MountConfig(mirror_y=True)
    comp = TorsoCompensation(mount, 100.0)
    (small,) = comp.targets([[5.0, 0.0]])
    (unmirrored,) = TorsoCompensation(MountConfig(), 100.0).targets([[5.0, 0.0]])
    assert small[0] == pytest.approx(-unmirrored[0]) and unmirrored[0] > 40.0
    (big,) = comp.targets([[25.0, 25.0]])
    assert np.hypot(*big) == pytest.approx(100.0) and comp.clamped == 1
