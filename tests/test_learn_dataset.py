"""Data sets: mocap latency by cross-correlation, 50 Hz resampling, CSV import, splits, views."""

from __future__ import annotations

import numpy as np
import pytest

from tailctl.learn import dataset as dsmod
from tailctl.learn import sync
from tailctl.ppc.metadata import IKP_LOOKAHEAD


def _static_tail(seconds: float, rng: np.random.Generator):
    """Pressures as sums of random sinusoids (0.1–2 Hz) and a tip that is a fixed linear map
    of them: no dynamics, so the only lag between the streams is the mocap latency."""
    t = np.arange(0.0, seconds, 0.02)
    freq = rng.uniform(0.1, 2.0, (4, 10))
    phase = rng.uniform(0, 2 * np.pi, (4, 10))
    kpa = 101.0 + 10.0 * np.sin(2 * np.pi * freq[None] * t[:, None, None] + phase).sum(axis=1)
    w = rng.normal(0, 0.5, (10, 2))

    def tip_at(tq: np.ndarray) -> np.ndarray:
        return sync.interp_columns(tq, t, kpa) @ w

    return t, kpa, tip_at


@pytest.mark.parametrize("latency", [0.0, 0.03, 0.075])
def test_latency_is_found_by_cross_correlation(latency):
    rng = np.random.default_rng(1)
    t, kpa, tip_at = _static_tail(40.0, rng)
    t_capture = np.arange(0.1, 39.0, 1 / 120)
    yz = tip_at(t_capture) + rng.normal(0, 0.2, (len(t_capture), 2))
    est, corr = sync.estimate_latency(t, kpa, t_capture + latency, yz)
    assert est == pytest.approx(latency, abs=0.004)
    assert corr > 0.9


def test_resample_puts_mocap_on_the_pressure_time_base():
    rng = np.random.default_rng(2)
    t, kpa, tip_at = _static_tail(10.0, rng)
    t_capture = np.arange(0.0, 10.0, 1 / 120)
    out = sync.resample(t, kpa, kpa, t_capture + 0.05, tip_at(t_capture), 0.05)
    assert np.allclose(np.diff(out["t"]), 0.02)
    assert out["t"][0] >= 0.0 and out["t"][-1] <= t[-1]
    # Tip and pressure agree at the grid instants once the latency is removed.
    want = tip_at(out["t"])
    assert np.max(np.abs(out["tip"] - want)) < 0.3
    assert np.max(np.abs(out["kpa"] - sync.interp_columns(out["t"], t, kpa))) < 1e-9
    # Without the correction they do not.
    late = sync.resample(t, kpa, kpa, t_capture + 0.05, tip_at(t_capture), 0.0)
    assert np.max(np.abs(late["tip"] - tip_at(late["t"]))) > 2.0


@pytest.mark.parametrize("t0", [0.0, 0.37, 1234.5678])
def test_the_last_row_is_finite_when_tick_times_are_sums_of_periods(t0):
    """The recorder's tick times accumulate the period; the grid multiplies it. The last
    grid point used to land past the last tick by a rounding error and interpolate to NaN
    (250-tick sets from t0 = 0 and 0.37 did)."""
    n = 250
    t = t0 + np.cumsum(np.r_[0.0, np.full(n - 1, 0.02)])
    mocap_t = np.linspace(t0 - 0.05, t[-1] + 0.05, 3 * n)
    out = sync.resample(t, np.ones((n, 10)), np.ones((n, 10)), mocap_t, np.zeros((3 * n, 2)), 0.0)
    assert len(out["t"]) == n and out["t"][-1] <= t[-1]
    assert np.isfinite(out["kpa"]).all() and np.isfinite(out["tip"]).all()


def test_failed_reads_and_lost_markers_are_bridged():
    rng = np.random.default_rng(4)
    t, kpa, tip_at = _static_tail(12.0, rng)
    t_capture = np.arange(0.0, 12.0, 1 / 120)
    yz = tip_at(t_capture)
    kpa, yz = kpa.copy(), yz.copy()
    kpa[100:103] = np.nan  # three ticks without a sensor reading
    yz[500:510] = np.nan  # the marker lost for 80 ms
    est, _ = sync.estimate_latency(t, kpa, t_capture + 0.02, yz)
    assert est == pytest.approx(0.02, abs=0.004)
    out = sync.resample(t, kpa, kpa, t_capture + 0.02, yz, 0.02)
    assert np.all(np.isfinite(out["kpa"])) and np.all(np.isfinite(out["tip"]))
    assert np.max(np.abs(out["tip"] - tip_at(out["t"]))) < 1.0


def _write_csv(path, rate_hz: float, channels: int, seconds: float = 3.0) -> None:
    t = np.arange(0, seconds, 1 / rate_hz)
    rows = ["ms," + ",".join(f"p{k}" for k in range(channels)) + ",y,z"]
    for i, ti in enumerate(t):
        p = [100 + k + np.sin(ti + k) for k in range(channels)]
        cells = [f"{1000 * ti:.3f}", *(f"{v:.4f}" for v in p), f"{ti:.4f}", f"{-ti:.4f}"]
        if i == 5:
            cells[1] = ""  # a missing sample
        rows.append(",".join(cells))
    path.write_text("\n".join(rows) + "\n")


def test_csv_import_any_channel_count_and_rate(tmp_path):
    files = []
    for k in range(3):
        f = tmp_path / f"run{k}.csv"
        _write_csv(f, rate_hz=200.0, channels=6)
        files.append(f)
    ds = dsmod.from_csv(
        files, "ms", [f"p{k}" for k in range(6)], ["y", "z"], n_test=1, time_scale=1e-3
    )
    s = ds.sets[0]
    assert s.kpa.shape[1] == 6 and len(s) == 150  # 3 s at 50 Hz
    assert np.allclose(s.tip[:, 0], np.arange(150) * 0.02, atol=1e-3)
    assert np.all(np.isfinite(s.kpa))
    assert ds.train == [0, 1] and ds.test == [2]


def test_csv_missing_column_is_named(tmp_path):
    f = tmp_path / "a.csv"
    _write_csv(f, 100.0, 2)
    with pytest.raises(dsmod.DatasetError, match="p7"):
        dsmod.set_from_csv(f, "ms", ["p0", "p7"], ["y", "z"])


def _dataset(n_sets: int = 5, n: int = 100) -> dsmod.Dataset:
    rng = np.random.default_rng(3)
    sets = [
        dsmod.SetData(
            f"set-{i:02d}",
            rng.normal(100, 10, (n, 10)),
            rng.normal(0, 20, (n, 2)),
            np.full((n, 10), np.nan),
            0.01 * i,
        )
        for i in range(n_sets)
    ]
    return dsmod.Dataset(sets, dsmod.choose_test_sets(n_sets, 2), source="test")


def test_save_load_round_trip_keeps_fingerprint(tmp_path):
    ds = _dataset()
    back = dsmod.Dataset.load(ds.save(tmp_path / "d.npz"))
    assert back.fingerprint() == ds.fingerprint()
    assert back.test == [3, 4] and back.train == [0, 1, 2]
    assert back.sets[2].latency_s == pytest.approx(0.02)
    changed = dsmod.Dataset(
        [
            *ds.sets[:-1],
            dsmod.SetData("x", ds.sets[-1].kpa + 1e-9, ds.sets[-1].tip, ds.sets[-1].setpoint),
        ],
        ds.test,
    )
    assert changed.fingerprint() != ds.fingerprint()


def test_prediction_view_pairs_pressure_with_the_tip_ten_ticks_later():
    s = _dataset().sets[0]
    x, y = dsmod.pairs("ikp", s)
    assert len(x) == len(s) - IKP_LOOKAHEAD
    assert np.array_equal(x[0], s.tip[IKP_LOOKAHEAD]) and np.array_equal(y[0], s.kpa[0])
    fx, fy = dsmod.pairs("fk", s)
    assert fx is s.kpa and fy is s.tip
    (a, _), (b, _) = dsmod.split_validation(fx, fy, 0.15)
    assert len(a) == 85 and len(b) == 15 and np.array_equal(b[0], s.kpa[85])


def test_too_few_sets_for_the_test_split_is_an_error():
    with pytest.raises(dsmod.DatasetError, match="more sets"):
        dsmod.choose_test_sets(3, 3)
