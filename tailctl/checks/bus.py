"""Bus check: both expanders answer, both AD7606 convert, every sensor reads ambient."""

from __future__ import annotations

import numpy as np

from tailctl.checks.bench import Bench, sample
from tailctl.checks.report import CheckResult
from tailctl.hal.ad7606 import ADCError
from tailctl.hal.pcf8575 import PCF8575, ExpanderError
from tailctl.hal.rig import expander_addresses

AMBIENT_TOLERANCE_KPA = 5.0
SUPPLY_TOLERANCE = 0.03
SAMPLE_S = 0.5


def _roles(bench: Bench) -> dict[int, str]:
    cfg = bench.cfg
    roles = {
        cfg.valves.inflate_address: "inflate valves",
        cfg.valves.deflate_address: "deflate valves",
    }
    for role in ("convst", "busy", "reset"):
        line = getattr(cfg.adc, role)
        if line.backend == "expander":
            roles[line.address] = roles.get(line.address, "") + f", {role.upper()} pin {line.pin}"
    return roles


def run(bench: Bench) -> CheckResult:
    cfg = bench.cfg
    result = CheckResult("bus", passed=True, summary="")
    roles = _roles(bench)
    for address in expander_addresses(cfg):
        try:
            pins = PCF8575(bench.bus_set.i2c, address, retries=cfg.i2c.retries).read_pins()
            result.figures[f"expander_{address:#04x}_pins"] = f"{pins:#06x}"
        except ExpanderError:
            result.problems.append(
                f"expander {address:#04x} ({roles[address].lstrip(', ')}) on i2c-{cfg.i2c.bus} "
                "does not answer: check its address jumpers, power and SDA/SCL"
            )
    if result.problems:
        bench.bus_set.i2c.close()
        result.passed = False
        result.summary = "an expander is missing; valves and ADC not tried"
        return result
    with bench.open() as hw:
        frames = None
        try:
            hw.adc.convert()
            frames = hw.adc.read_codes()
        except ADCError as exc:
            result.problems.append(str(exc))
        if frames is not None:
            for n, (dev, codes) in enumerate(zip(cfg.adc.devices, frames, strict=True)):
                if np.all(codes == codes[0]) and codes[0] in (-1, 0):
                    result.problems.append(
                        f"AD7606 #{n} on spidev{dev.bus}.{dev.cs} returns a constant frame "
                        f"({int(codes[0]) & 0xFFFF:#06x}…): not answering (CS, MISO, power)"
                    )
        trace = sample(bench, hw, SAMPLE_S)
        volts = hw.sensors.channel_volts(hw.adc.sample())
    mean = trace.kpa.mean(axis=0)
    result.figures["ambient_kpa"] = cfg.sensors.ambient_kpa
    result.figures["sensor_kpa"] = [round(float(p), 2) for p in mean]
    result.figures["sensor_noise_kpa"] = [round(float(s), 3) for s in trace.kpa.std(axis=0)]
    ok = np.abs(mean - cfg.sensors.ambient_kpa) <= AMBIENT_TOLERANCE_KPA
    for k in np.flatnonzero(~ok):
        ch = cfg.sensors.map[k]
        result.problems.append(
            f"sensor {k} (AD7606 #{ch.device} V{ch.channel + 1}) reads {mean[k]:.1f} kPa, "
            f"ambient is {cfg.sensors.ambient_kpa:.1f} ± {AMBIENT_TOLERANCE_KPA:g}"
        )
    if ok.any():
        # At ambient the SSC gives Vs·(0.8·P/Pfs + 0.1): the channels that read right tell Vs.
        ratio = 0.8 * cfg.sensors.ambient_kpa / cfg.sensors.full_scale_kpa + 0.10
        supply = float(np.mean(volts[ok]) / ratio)
        result.figures["supply_v_estimate"] = round(supply, 3)
        if abs(supply - cfg.sensors.supply_v) > SUPPLY_TOLERANCE * cfg.sensors.supply_v:
            result.problems.append(
                f"sensor supply looks like {supply:.2f} V, configured {cfg.sensors.supply_v:g} V"
            )
    result.passed = not result.problems
    result.summary = (
        f"{len(expander_addresses(cfg))} expanders, {len(cfg.adc.devices)} ADCs, "
        f"{int(ok.sum())}/10 sensors at ambient"
    )
    return result
