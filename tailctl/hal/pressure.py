"""Honeywell SSC pressure sensors: volts → kPa, zero calibration, fault detection.

Ratiometric transfer function: Vout = Vs · (0.8 · P / P_fs + 0.10). Outside a band of the
supply (default 5–95 % of Vs) the reading is a wiring or sensor fault, not a pressure.

A quiet channel repeating its code is healthy: an AD7606 with oversampling and an RC filter
has ~0.2 LSB rms of noise, so at rest most consecutive codes are bit-identical. An ADC whose
whole frame (all 8 inputs, connected or not) repeats for ``sensors.frozen_samples`` samples
has stopped converting and hands out its last result: at 0.2 LSB noise the chance that all
8 inputs stand still for 100 samples in a row by luck is ~2e-9 even with every input
centred on a code, and far less otherwise. A sensor that stands still while its valve is
open is caught by `tailctl.control.plausibility` instead.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tailctl.config import N_CHANNELS, SensorsConfig

CALIBRATION_TOLERANCE_KPA = 10.0


def ssc_volts(kpa: np.ndarray | float, supply_v: float = 5.0, full_scale_kpa: float = 413.685):
    return supply_v * (0.8 * np.asarray(kpa) / full_scale_kpa + 0.10)


def ssc_kpa(volts: np.ndarray | float, supply_v: float = 5.0, full_scale_kpa: float = 413.685):
    return (np.asarray(volts) / supply_v - 0.10) * full_scale_kpa / 0.8


@dataclass(frozen=True)
class PressureReading:
    kpa: np.ndarray
    volts: np.ndarray
    faults: tuple[str, ...]


class CalibrationError(ValueError):
    """A calibration that would hide a fault instead of removing an offset."""


def load_offsets(path: Path) -> np.ndarray:
    try:
        data = json.loads(path.read_text())
        offsets = np.asarray(data["offsets_kpa"], dtype=np.float64)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CalibrationError(f"calibration file {path}: unreadable ({exc})") from exc
    if offsets.shape != (N_CHANNELS,) or not np.all(np.isfinite(offsets)):
        raise CalibrationError(f"calibration file {path}: offsets_kpa must be {N_CHANNELS} numbers")
    return offsets


def zero_offsets(mean_kpa: np.ndarray, ambient_kpa: float) -> np.ndarray:
    """Offsets that make each channel read ambient; refuses a channel too far off to trust."""
    offsets = np.asarray(mean_kpa, dtype=np.float64) - ambient_kpa
    bad = [k for k, off in enumerate(offsets) if abs(off) > CALIBRATION_TOLERANCE_KPA]
    if bad:
        detail = ", ".join(f"channel {k} reads {mean_kpa[k]:.1f} kPa" for k in bad)
        raise CalibrationError(
            f"refusing to calibrate: {detail}; ambient is {ambient_kpa:.1f} kPa "
            f"(tolerance ±{CALIBRATION_TOLERANCE_KPA:g} kPa): vent the chambers or check the "
            "wiring"
        )
    return offsets


def write_offsets(path: Path, offsets: np.ndarray, ambient_kpa: float) -> None:
    """Atomically replace the calibration file (a crash leaves the old one intact)."""
    payload = {
        "offsets_kpa": [round(float(o), 4) for o in offsets],
        "ambient_kpa": ambient_kpa,
        "written": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name, dir=path.parent)
    with os.fdopen(fd, "w") as fh:
        json.dump(payload, fh, indent=2)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


class PressureSensor:
    """The 10 channel sensors, as wired by `sensors.map` onto the ADC devices.

    ``adc_names`` name the devices in fault messages (default ``AD7606 #i``).
    """

    def __init__(
        self,
        cfg: SensorsConfig,
        offsets_kpa: np.ndarray | None = None,
        adc_names: list[str] | None = None,
    ) -> None:
        self.cfg = cfg
        self.offsets = np.zeros(N_CHANNELS) if offsets_kpa is None else np.asarray(offsets_kpa)
        self._device = np.array([c.device for c in cfg.map])
        self._channel = np.array([c.channel for c in cfg.map])
        self._low = cfg.fault_low * cfg.supply_v
        self._high = cfg.fault_high * cfg.supply_v
        devices = int(self._device.max()) + 1
        self._names = adc_names or [f"AD7606 #{i}" for i in range(devices)]
        self._channels_of = [np.flatnonzero(self._device == i).tolist() for i in range(devices)]
        self._last: np.ndarray | None = None
        self._repeats = np.zeros(devices, dtype=np.int64)

    def channel_volts(self, volts_by_device: np.ndarray) -> np.ndarray:
        return volts_by_device[self._device, self._channel]

    def convert(self, volts_by_device: np.ndarray) -> PressureReading:
        volts = self.channel_volts(volts_by_device)
        kpa = ssc_kpa(volts, self.cfg.supply_v, self.cfg.full_scale_kpa) - self.offsets
        faults: list[str] = []
        for k in np.flatnonzero((volts < self._low) | (volts > self._high)):
            faults.append(
                f"sensor {k} out of range: {volts[k]:.3f} V "
                f"(valid {self._low:.2f}..{self._high:.2f} V)"
            )
        frames = volts_by_device[: len(self._repeats)]
        if self._last is None or self._last.shape != frames.shape:
            self._last = frames.copy()
        else:
            same = (frames == self._last).all(axis=1)
            self._repeats[same] += 1
            self._repeats[~same] = 0
            self._last[:] = frames
        for i in np.flatnonzero(self._repeats >= self.cfg.frozen_samples - 1):
            sensors = ", ".join(str(k) for k in self._channels_of[i])
            faults.append(
                f"{self._names[i]} stopped converting: the same frame for "
                f"{self._repeats[i] + 1} samples (sensors {sensors})"
            )
        return PressureReading(kpa=kpa, volts=volts, faults=tuple(faults))
