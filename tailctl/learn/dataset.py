"""Training data: synchronised (pressure, tip) sequences, one per recorded set, split by set.

A `Dataset` keeps whole sets as time series at 50 Hz, because the nets are trained and
evaluated streaming; the paper's two formats are views of a set:

* aligned (paper Fig. 5(e)): T_i ↔ P_i, used by FK (P → T) and IK (T → P);
* prediction (Fig. 5(f)): the pressure of tick i paired with the tip 10 ticks later,
  T_{i+10} ↔ P_i, used by IKP, which at run time is fed the target 10 ticks ahead.

Splits are by set (paper: 15 train, 3 test); validation is the last part of every training
set, so the test sets stay unseen until the final figures. Saved as one ``.npz`` holding the
arrays and a JSON manifest; the fingerprint hashes the arrays, so a model's metadata names
exactly the data it was trained on.
"""

from __future__ import annotations

import csv
import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tailctl.learn import sync
from tailctl.ppc.metadata import FK_NAMES, IKP_LOOKAHEAD, pressure_names
from tailctl.telemetry.recorder import read_recording

TIP_NAMES = ["y_mm", "z_mm"]


class DatasetError(ValueError):
    """Input data that cannot become a data set; the message names the file."""


@dataclass(frozen=True)
class SetData:
    """One recorded set on the 50 Hz grid."""

    name: str
    kpa: np.ndarray  # [n, C] measured chamber pressure, kPa abs
    tip: np.ndarray  # [n, 2] end-point Y, Z, mm
    setpoint: np.ndarray  # [n, C] commanded kPa (NaN when the source has none)
    latency_s: float = 0.0  # mocap latency removed
    xcorr_lag_s: float = float("nan")  # pressure → motion lag by cross-correlation

    def __len__(self) -> int:
        return len(self.kpa)


@dataclass(frozen=True)
class Dataset:
    sets: list[SetData]
    test: list[int]
    pressure_names: list[str] = field(default_factory=pressure_names)
    period_s: float = sync.TICK_S
    source: str = ""

    @property
    def train(self) -> list[int]:
        return [i for i in range(len(self.sets)) if i not in self.test]

    def fingerprint(self) -> str:
        h = hashlib.sha256()
        h.update(json.dumps([self.pressure_names, self.period_s, self.test]).encode())
        for s in self.sets:
            h.update(s.name.encode())
            for a in (s.kpa, s.tip):
                h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
        return "sha256:" + h.hexdigest()

    def save(self, path: str | Path) -> Path:
        p = Path(path)
        arrays: dict[str, np.ndarray] = {}
        for i, s in enumerate(self.sets):
            arrays[f"kpa_{i}"] = s.kpa
            arrays[f"tip_{i}"] = s.tip
            arrays[f"setpoint_{i}"] = s.setpoint
        manifest = {
            "format": "tailctl-dataset/1",
            "sets": [
                {
                    "name": s.name,
                    "latency_s": s.latency_s,
                    "xcorr_lag_s": s.xcorr_lag_s,
                    "ticks": len(s),
                }
                for s in self.sets
            ],
            "test": self.test,
            "pressure_names": self.pressure_names,
            "period_s": self.period_s,
            "source": self.source,
            "fingerprint": self.fingerprint(),
        }
        arrays["manifest"] = np.array(json.dumps(manifest))
        tmp = p.with_name(p.name + ".tmp")
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
        tmp.replace(p)
        return p

    @classmethod
    def load(cls, path: str | Path) -> Dataset:
        p = Path(path)
        try:
            with np.load(p) as z:
                manifest = json.loads(str(z["manifest"]))
                sets = [
                    SetData(
                        m["name"],
                        z[f"kpa_{i}"],
                        z[f"tip_{i}"],
                        z[f"setpoint_{i}"],
                        m["latency_s"],
                        m.get("xcorr_lag_s", float("nan")),
                    )
                    for i, m in enumerate(manifest["sets"])
                ]
        except (OSError, KeyError, ValueError) as exc:
            raise DatasetError(f"{p}: not a tailctl data set ({exc})") from exc
        return cls(
            sets,
            list(manifest["test"]),
            list(manifest["pressure_names"]),
            float(manifest["period_s"]),
            manifest.get("source", ""),
        )


def choose_test_sets(n_sets: int, n_test: int) -> list[int]:
    """The last ``n_test`` sets: recorded last, so drift over a session shows up in test."""
    if not 0 < n_test < n_sets:
        raise DatasetError(f"need more sets than test sets (have {n_sets}, test {n_test})")
    return list(range(n_sets - n_test, n_sets))


LATENCY_MODES = ("auto", "header")


def set_from_recording(
    path: str | Path, latency: str | float = "auto", max_lag_s: float = 0.3
) -> SetData:
    """One recording directory → one set on the 50 Hz grid.

    ``latency`` is the camera latency to remove: seconds (declared by the lab or measured
    in a separate calibration), ``"header"`` (what the mocap source declared in the
    recording header as ``mocap_latency_s``; an error if it declared none) or ``"auto"``
    (the header's if declared, else none: the mocap stamps are taken as the pose times).
    The pressure → motion lag by cross-correlation is computed and kept for the record but
    never removed: it is mostly the tail's own response, which FK must learn, not lose.
    """
    rec = read_recording(path)
    ticks, mocap = rec.ticks, rec.mocap
    if len(ticks["t"]) < 20 or len(mocap["t"]) < 20:
        raise DatasetError(
            f"{path}: recording has {len(ticks['t'])} ticks and "
            f"{len(mocap['t'])} mocap samples; too short to use"
        )
    xcorr, _ = sync.estimate_latency(ticks["t"], ticks["kpa"], mocap["t"], mocap["yz"], max_lag_s)
    declared = rec.header.get("mocap_latency_s")
    if isinstance(latency, str):
        if latency not in LATENCY_MODES:
            raise DatasetError(f"latency mode {latency!r} not one of {LATENCY_MODES}")
        if latency == "header" and declared is None:
            raise DatasetError(f"{path}: header declares no mocap_latency_s")
        latency_s = 0.0 if declared is None else float(declared)
    else:
        latency_s = float(latency)
    try:
        grid = sync.resample(
            ticks["t"], ticks["kpa"], ticks["setpoint"], mocap["t"], mocap["yz"], latency_s
        )
    except ValueError as exc:
        raise DatasetError(f"{path}: {exc}") from exc
    p = Path(path)
    name = p.stem if p.is_file() else p.name  # set-03.mcap and set-03/ are the same set
    return SetData(name, grid["kpa"], grid["tip"], grid["setpoint"], latency_s, xcorr)


def from_recordings(
    paths: Sequence[str | Path],
    n_test: int = 3,
    latency: str | float = "auto",
    source: str = "",
) -> Dataset:
    sets = [set_from_recording(p, latency) for p in paths]
    return Dataset(sets, choose_test_sets(len(sets), n_test), source=source)


def _csv_columns(path: Path, names: Sequence[str]) -> np.ndarray:
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            header = reader.fieldnames or []
            missing = [n for n in names if n not in header]
            if missing:
                raise DatasetError(f"{path}: no column(s) {missing}; columns are {header}")
            rows = [
                [float(r[n]) if r[n] not in ("", None) else np.nan for n in names] for r in reader
            ]
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: {exc}") from exc
    if len(rows) < 20:
        raise DatasetError(f"{path}: {len(rows)} rows; too short to use")
    return np.asarray(rows, dtype=np.float64)


def set_from_csv(
    path: str | Path,
    time_col: str,
    pressure_cols: Sequence[str],
    tip_cols: Sequence[str],
    period_s: float = sync.TICK_S,
    time_scale: float = 1.0,
) -> SetData:
    """A CSV with named columns (any channel count, any rate, rows may have gaps as empty
    cells) resampled to ``period_s``; ``time_scale`` converts its time unit to seconds."""
    p = Path(path)
    if len(tip_cols) != 2:
        raise DatasetError(f"{p}: need exactly two tip columns (Y, Z), got {list(tip_cols)}")
    data = _csv_columns(p, [time_col, *pressure_cols, *tip_cols])
    t = data[:, 0] * time_scale
    if np.any(~np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise DatasetError(f"{p}: column {time_col!r} must be finite and strictly increasing")
    n_p = len(pressure_cols)
    kpa, tip = data[:, 1 : 1 + n_p], data[:, 1 + n_p :]
    grid = sync.uniform_grid(t[0], t[-1], period_s)
    cols = []
    for block in (kpa, tip):
        out = np.empty((len(grid), block.shape[1]))
        for j in range(block.shape[1]):
            ok = np.isfinite(block[:, j])
            if ok.sum() < 2:
                raise DatasetError(f"{p}: column has fewer than two values")
            out[:, j] = np.interp(grid, t[ok], block[ok, j])
        cols.append(out)
    return SetData(p.stem, cols[0], cols[1], np.full_like(cols[0], np.nan))


def from_csv(
    paths: Sequence[str | Path],
    time_col: str,
    pressure_cols: Sequence[str],
    tip_cols: Sequence[str],
    n_test: int = 3,
    time_scale: float = 1.0,
) -> Dataset:
    sets = [
        set_from_csv(p, time_col, pressure_cols, tip_cols, time_scale=time_scale) for p in paths
    ]
    return Dataset(sets, choose_test_sets(len(sets), n_test), list(pressure_cols), source="csv")


def pairs(name: str, s: SetData, lookahead: int = IKP_LOOKAHEAD) -> tuple[np.ndarray, np.ndarray]:
    """(inputs, outputs) of net ``name`` over one set, both [n, ·], in time order."""
    if name in FK_NAMES:
        return s.kpa, s.tip
    if name in ("ik", "ik_gru"):
        return s.tip, s.kpa
    if name == "ikp":
        return s.tip[lookahead:], s.kpa[:-lookahead]
    raise DatasetError(f"no recorded-data pairs for net {name!r}")


def split_validation(
    x: np.ndarray, y: np.ndarray, fraction: float
) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """(train part, validation part): the validation part is the set's last ``fraction``."""
    cut = round(len(x) * (1 - fraction))
    return (x[:cut], y[:cut]), (x[cut:], y[cut:])


def summary(ds: Dataset) -> dict[str, Any]:
    return {
        "sets": len(ds.sets),
        "train": ds.train,
        "test": ds.test,
        "ticks": int(sum(len(s) for s in ds.sets)),
        "latency_ms": [round(1e3 * s.latency_s, 1) for s in ds.sets],
        "xcorr_lag_ms": [round(1e3 * s.xcorr_lag_s, 1) for s in ds.sets],
        "fingerprint": ds.fingerprint(),
    }
