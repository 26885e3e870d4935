"""Held-out twin tails for measuring the learners: one tail for every set, parameter overrides,
and bad overrides as one usage line."""

from __future__ import annotations

import pytest

from tailctl.cli import main
from tailctl.learn.acquire import twin_params
from tailctl.sim.params import TwinParams


def test_one_tail_for_every_set_unlike_per_set_randomisation() -> None:
    held_out = [twin_params(True, 0, i, tail=7) for i in range(3)]
    assert held_out[0] == held_out[1] == held_out[2] != TwinParams()
    per_set = [twin_params(True, 0, i) for i in range(3)]
    assert per_set[0] != per_set[1]
    assert twin_params(True, 0, 0, tail=8) != held_out[0]


def test_overrides_apply_on_top_of_the_tail() -> None:
    p = twin_params(True, 0, 0, tail=7, overrides={"hysteresis_scale": 2.5})
    assert p.hysteresis_scale == 2.5
    assert p.joint_stiffness_nm_rad == twin_params(True, 0, 0, tail=7).joint_stiffness_nm_rad
    q = twin_params(False, 0, 0, overrides={"hysteresis_thresholds_kpa": (4.0, 10.0, 20.0)})
    assert q.hysteresis_thresholds_kpa == (4.0, 10.0, 20.0)


@pytest.mark.parametrize(
    ("word", "says"),
    [
        ("stiffness=3", "TwinParams field"),
        ("joint_stiffness_nm_rad=soft", "not a number"),
        ("hysteresis_scale=9", "at most 1"),
    ],
)
def test_bad_twin_override_is_one_usage_line(tmp_path, capsys, word: str, says: str) -> None:
    code = main(["record", "--sim", "--sets", "1", "--twin", word, "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and says in err
