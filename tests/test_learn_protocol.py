"""Acquisition protocols (paper §III.C, Eq. 2): states, pressure ranges, timing, seeding."""

from __future__ import annotations

import numpy as np
import pytest

from tailctl.learn import protocol as pr


def test_there_are_441_distinct_tail_states_of_21_per_segment():
    seg = pr.segment_states()
    assert seg.shape == (21, 5)
    assert len({tuple(r) for r in seg}) == 21
    assert not seg[0].any()  # the initial state: no action anywhere
    states = pr.tail_states()
    assert states.shape == (441, 10)
    assert len({tuple(r) for r in states}) == 441
    assert set(np.unique(states)) == {pr.DEFLATE, pr.NO_ACTION, pr.INFLATE}


def test_basic_states_never_inflate_or_deflate_a_whole_segment():
    for row in pr.segment_states()[1:]:
        assert (row == pr.INFLATE).any() and (row == pr.DEFLATE).any()


def test_paper_schedule_timing_and_pressure_ranges():
    s = pr.make_schedule("paper", set_index=3, seed=5)
    assert s.ticks == 60 * 50 and s.duration_s == pytest.approx(60.0)
    states = pr.tail_states()
    for c in range(60):
        rows = s.setpoints[s.cycle == c]
        assert len(rows) == 50 and np.all(rows == rows[0])  # one level per 1 s cycle
        cond, p = states[s.states[c]], rows[0]
        assert np.all((p[cond == pr.INFLATE] >= 101) & (p[cond == pr.INFLATE] <= 150))
        assert np.all((p[cond == pr.DEFLATE] >= 50) & (p[cond == pr.DEFLATE] <= 101))
        assert np.all(p[cond == pr.NO_ACTION] == 101.0)


def test_schedules_are_seeded_per_set():
    a = pr.make_schedule("paper", 2, seed=1)
    assert np.array_equal(a.setpoints, pr.make_schedule("paper", 2, seed=1).setpoints)
    assert not np.array_equal(a.setpoints, pr.make_schedule("paper", 3, seed=1).setpoints)
    assert not np.array_equal(a.setpoints, pr.make_schedule("paper", 2, seed=2).setpoints)


@pytest.mark.parametrize("name", ["chirp", "steps"])
def test_variants_stay_in_the_paper_pressure_band_and_move(name):
    s = pr.make_schedule(name, 0, seed=0, cycles=30)
    assert s.setpoints.shape == (1500, 10)
    assert s.setpoints.min() >= 50.0 and s.setpoints.max() <= 150.0
    assert np.all(s.setpoints.std(axis=0) > 5.0)


def test_unknown_protocol_is_named_in_the_error():
    with pytest.raises(ValueError, match="sine"):
        pr.make_schedule("sine", 0)
