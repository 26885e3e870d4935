"""`tailctl config show|check|reference`.

``reference`` writes the configuration reference (docs/configuration.md) from the schema
itself: every key's type, default, bounds and choices come from the dataclasses of
`tailctl.config`, so they cannot drift from what `config check` enforces. Only the one-line
meanings are written by hand, in `MEANINGS`, keyed by the declaring class and field; a key
without one (or a meaning of a key that is gone) fails tests/test_config.py.
"""

from __future__ import annotations

import argparse
import dataclasses
import typing
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import yaml

from tailctl.cli import EXIT_OK, UsageError, config_from_args
from tailctl.config import Config, ConfigError, dump, load, to_dict
from tailctl.net.keyfile import load_key
from tailctl.net.server import exposure_problem

#: The command that regenerates the reference, quoted in its header.
REGENERATE = "tailctl config reference --out docs/configuration.md"

MEANINGS: dict[str, str] = {
    # hardware, i2c, valves
    "HardwareConfig.backend": (
        "`real` opens the Pi's buses; `mock` uses emulated chips (as `--mock`)"
    ),
    "I2CConfig.bus": "I²C bus of both PCF8575 expanders (`/dev/i2c-N`)",
    "I2CConfig.retries": "retries of a failed expander transfer before it counts as a bus error",
    "I2CConfig.retry_delay_us": "pause between those retries",
    "I2CConfig.baudrate_hz": (
        "the I²C clock set on the Pi (`dtparam=i2c_arm_baudrate`); tailctl does not set it"
    ),
    "ValvesConfig.inflate_address": (
        "7-bit I²C address of the expander that drives the inflate valves"
    ),
    "ValvesConfig.deflate_address": (
        "7-bit I²C address of the expander that drives the deflate valves"
    ),
    "ValvesConfig.active_low": (
        "pin low = valve energised: power-on, brown-out and a dead Pi leave the valves shut"
    ),
    "ValvesConfig.map": "one entry per channel 0–9: the expander pins of its two valves",
    "ChannelPins.inflate": "pin of the channel's inflate valve on `valves.inflate_address`",
    "ChannelPins.deflate": "pin of the channel's deflate valve on `valves.deflate_address`",
    # adc
    "ADCConfig.devices": "the AD7606 devices, in the order `sensors.map[].device` counts them",
    "ADCDevice.bus": "SPI bus of this AD7606 (`/dev/spidevBUS.CS`)",
    "ADCDevice.cs": "SPI chip select of this AD7606",
    "ADCConfig.range_v": "input range ±V: 5 (RANGE low, for 0.5–4.5 V sensors) or 10",
    "ADCConfig.spi_mode": "SPI mode (2 or 3 for the AD7606: check on the scope)",
    "ADCConfig.spi_hz": "SPI clock",
    "ADCConfig.oversampling": (
        "oversampling ratio as log2 (0 = off; each step doubles the conversion time)"
    ),
    "ADCConfig.convst": "the CONVST line, whose rising edge starts a conversion of every input",
    "ADCConfig.busy": "the BUSY line (`none`: wait a fixed conversion time instead)",
    "ADCConfig.reset": "the RESET line, pulsed after power-up (`none`: not wired)",
    "ADCConfig.busy_timeout_us": "longest wait for BUSY to fall before the read is a bus error",
    "LineConfig.backend": "`expander` (a spare expander pin), `gpiod` (a GPIO line) or `none`",
    "LineConfig.address": "with `expander`: the expander's I²C address",
    "LineConfig.pin": "with `expander`: the expander pin",
    "LineConfig.chip": "with `gpiod`: the GPIO character device",
    "LineConfig.line": "with `gpiod`: the line's offset on that chip",
    "LineConfig.active_low": "the line is asserted low",
    # sensors, imu, limits
    "SensorsConfig.map": "one entry per channel 0–9: the ADC device and input of its sensor",
    "SensorChannel.device": "index into `adc.devices`",
    "SensorChannel.channel": "AD7606 input, 0 = V1",
    "SensorsConfig.supply_v": "sensor supply Vs; the SSC's output is ratiometric to it",
    "SensorsConfig.full_scale_kpa": "sensor full scale, kPa absolute (Honeywell SSC 0–60 psi)",
    "SensorsConfig.fault_low": "a reading below this fraction of Vs is a wiring or sensor fault",
    "SensorsConfig.fault_high": "a reading above this fraction of Vs is a wiring or sensor fault",
    "SensorsConfig.frozen_samples": (
        "identical whole frames in a row after which an ADC has stopped"
    ),
    "SensorsConfig.calibration_file": (
        "zero offsets written by `tailctl sensors calibrate` (null = none)"
    ),
    "SensorsConfig.ambient_kpa": "ambient pressure, for calibration and the HIL checks",
    "ImuConfig.device": "serial port of the WitMotion tip IMU",
    "ImuConfig.baudrate": "its baud rate",
    "ImuConfig.rate_hz": "its angle output rate",
    "LimitsConfig.min_kpa": "set-points below this are raised to it",
    "LimitsConfig.max_kpa": (
        "set-points above this are lowered to it; a reading above it trips SAFE"
    ),
    # control, safety
    "ControlConfig.rate_hz": "tick rate of the control loop",
    "ControlConfig.deadband_kpa": (
        "bang-bang deadband: within it of the set-point both valves stay shut"
    ),
    "ControlConfig.min_dwell_ms": (
        "shortest time a channel keeps a valve state before it may switch"
    ),
    "ControlConfig.realtime_priority": (
        "SCHED_FIFO priority of the tick thread; the daemon's other threads run at 1"
        " (0 = the normal scheduler for all)"
    ),
    "SafetyConfig.stale_hold_ms": "RUN → HOLD this long after the newest input's plan ran out",
    "SafetyConfig.stale_safe_s": "HOLD → SAFE this long after that",
    "SafetyConfig.overrun_streak": "missed deadlines in a row that trip SAFE",
    "SafetyConfig.bus_error_ticks": (
        "ticks in a row with a bus error (after its retries) that trip SAFE"
    ),
    "SafetyConfig.verify_ms": "an open valve must move its chamber's reading within this time",
    "SafetyConfig.verify_kpa": "by at least this much, or the channel faults",
    "SafetyConfig.verify_headroom_kpa": (
        "judged only while the reading is this far or more from its source"
    ),
    "SafetyConfig.verify_max_open": "and while at most this many valves draw on that manifold",
    "SafetyConfig.supply_kpa": "pressure of the inflate manifold (your regulator)",
    "SafetyConfig.vacuum_kpa": "pressure of the deflate manifold (your pump)",
    # net, mount
    "NetConfig.bind": (
        "address the UDP server listens on; beyond loopback it needs `key_file`, `allow` "
        "or `insecure`"
    ),
    "NetConfig.port": "its UDP port (0 = any free port)",
    "NetConfig.allow": "source addresses or networks allowed to send (empty = anyone)",
    "NetConfig.key_file": (
        "file with the key every datagram must carry an HMAC tag of (null = none)"
    ),
    "NetConfig.insecure": (
        "true = unsigned with no allow-list beyond loopback is meant; false = refuse to start so"
    ),
    "NetConfig.telemetry": "`host:port` subscribers that always get the telemetry stream",
    "NetConfig.subscription_s": "how long one SUBSCRIBE datagram keeps its sender subscribed",
    "NetConfig.max_subscribers": "most subscribers at once",
    "NetConfig.workspace_radius_mm": "TARGET and MOCAP samples outside this circle are dropped",
    "NetConfig.torso_limit_deg": "TORSO samples beyond this angle are dropped",
    "NetConfig.sender_timeout_s": "silence after which a sender's seq is forgotten",
    "NetConfig.replay_window_ms": (
        "with a key: a stamp this far behind its host's newest is a replay"
    ),
    "NetConfig.restart_pause_s": "without a key: silence after which a seq far behind is a restart",
    "NetConfig.restart_seq_window": "without a key: how far behind a seq must be to be a restart",
    "NetConfig.history_samples": "target history kept for the PPC nets (the paper's 100)",
    "MountConfig.com_to_root_mm": "torso COM → tail root, [x, y, z] in the torso frame",
    "MountConfig.root_to_tip_mm": "tail root → tip at rest, [x, y, z] in the torso frame",
    "MountConfig.mirror_y": "true if the tail's Y points right, not left",
    "MountConfig.predict_ms": "a one-sample TORSO pose is extrapolated this far ahead (0 = held)",
    "MountConfig.rate_window_ms": "the window the torso's rate is fitted over for that",
    # ppc
    "PPCConfig.models_dir": "folder of the PPC nets (null = the shipped models)",
    "PPCConfig.mode": "how targets become set-points; `ppc-ahead` aims the PPC `ahead_ticks` on",
    "PPCConfig.ahead_ticks": "the set-point → chamber pressure lag `ppc-ahead` aims ahead by",
    "PPCConfig.feedback": (
        "the tip the task-space feedback follows: `auto` = mocap while fresh, else the estimate"
    ),
    "PPCConfig.mocap_latency_ms": (
        "camera latency: a MOCAP frame belongs to the tick this long before it arrived"
    ),
    "PPCConfig.mocap_timeout_ms": "a MOCAP frame older than this is no longer fresh",
    "PPCConfig.feedback_max_mm": (
        "farthest the feedback and learning per lap may move an aim from its target"
    ),
    "PPCConfig.feedback_reach_mm": (
        "farthest an aim may go once the tail needs more than `feedback_max_mm` (the rest "
        "goes on as pressures along the IK's trend), reached 25 mm at a time as the tail "
        "shows it needs it; at most `feedback_max_mm`: never"
    ),
    "PPCConfig.lap_learning": "on a path that repeats, learn a correction per phase of the lap",
    "PPCConfig.feedback_state": (
        "file the feedback's model of the tail is kept in across starts: `auto` = "
        "`feedback.json` in `models_dir` if the daemon may write there, else (and with the "
        "shipped models) `/var/lib/tailctl/feedback.json`, none on mock buses; null = not kept"
    ),
    # recorder, viz, logging
    "RecorderConfig.enabled": "record every start of the daemon into a new folder under `dir`",
    "RecorderConfig.dir": "where those recordings go",
    "RecorderConfig.chunk_s": "chunk length: what a crash or a power cut can lose",
    "RecorderConfig.format": "`mcap` (one `recording.mcap`) or `npz` (format-1 chunk files)",
    "RecorderConfig.max_mb": (
        "most that the recordings in `dir` take together, oldest deleted first (0 = no cap)"
    ),
    "RecorderConfig.keep_count": "most recordings kept in `dir`, the current one counted (0 = any)",
    "RecorderConfig.keep_days": "recordings last written longer ago are deleted (0 = kept)",
    "RecorderConfig.min_free_mb": (
        "start-up refuses a disk with less free space; a running recorder stops there"
    ),
    "RecorderConfig.segment_min": "a long recording goes on in a new folder this often (0 = never)",
    "VizConfig.enabled": (
        "Foxglove live view; null = on with `run --sim` and `demo`, off in the service"
    ),
    "VizConfig.bind": "address the live view listens on",
    "VizConfig.port": "its TCP port (0 = any free port, logged as `viz.listening`)",
    "VizConfig.max_clients": "most clients at once; more get HTTP 503",
    "VizConfig.client_buffer_kb": (
        "a client with more unsent data than this loses messages (counted)"
    ),
    "VizConfig.update_hz": "sends a second to each client, each with every sample since the last",
    "LoggingConfig.level": "lowest level of event logged",
    "LoggingConfig.format": "`json` (one object a line, for the journal) or `console`",
}


@dataclasses.dataclass(frozen=True)
class Key:
    """One documented key: its dotted path, the field declaring it, and its default."""

    path: str
    owner: type
    field: dataclasses.Field[Any]
    hint: Any
    default: Any

    @property
    def name(self) -> str:
        return f"{self.owner.__name__}.{self.field.name}"


def _item_class(hint: Any) -> type | None:
    """The dataclass of a ``tuple[X, ...]`` of dataclasses, else None."""
    if typing.get_origin(hint) is tuple:
        item = typing.get_args(hint)[0]
        if dataclasses.is_dataclass(item):
            return item  # type: ignore[return-value]
    return None


def keys(cls: type = Config, default: Any = None, prefix: str = "") -> Iterator[Key]:
    """Every key of the schema in declaration order, nested sections and list items too."""
    default = cls() if default is None else default
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.metadata.get("internal"):
            continue
        path, value, hint = f"{prefix}{f.name}", getattr(default, f.name), hints[f.name]
        if cls is not Config:
            yield Key(path, cls, f, hint, value)
        if dataclasses.is_dataclass(hint):
            yield from keys(hint, value, f"{path}.")  # type: ignore[arg-type]
        elif (item := _item_class(hint)) is not None:
            yield from keys(item, None, f"{path}[].")


def _type(hint: Any) -> str:
    if dataclasses.is_dataclass(hint):
        return "mapping"
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if typing.get_origin(hint) is tuple:
        item = args[0]
        return "list of " + ("mappings" if dataclasses.is_dataclass(item) else _type(item))
    if len(args) < len(typing.get_args(hint)):
        return f"{_type(args[0])} or null"
    return hint.__name__


def _yaml(value: Any) -> str:
    plain = to_dict(value) if dataclasses.is_dataclass(value) else value
    if isinstance(plain, tuple):
        plain = [to_dict(v) if dataclasses.is_dataclass(v) else v for v in plain]
    text = yaml.safe_dump(
        plain, default_flow_style=True, width=10**6, allow_unicode=True, sort_keys=False
    )
    return text.removesuffix("...\n").strip()


def _default(key: Key) -> str:
    if dataclasses.is_dataclass(key.hint):
        return "the keys below"
    if key.field.metadata.get("unit") == "address":
        return f"`{key.default:#04x}`"
    return f"`{_yaml(key.default)}`"


def _number(value: float) -> str:
    """A bound as written in the schema: 1000000, not 1e+06."""
    return str(int(value)) if float(value).is_integer() else repr(value)


def _bounds(key: Key) -> str:
    meta = key.field.metadata
    if "span" in meta:
        lo, hi = meta["span"]
        if meta["unit"] == "address":
            return f"{lo:#04x}..{hi:#04x}"
        unit = f" {meta['unit']}" if meta["unit"] else ""
        return f"{_number(lo)}..{_number(hi)}{unit}"
    if "choices" in meta:
        return ", ".join(f"`{_yaml(c)}`" for c in meta["choices"])
    return ""


def _intro(cls: type) -> str:
    """The section's own docstring, if it has one (a dataclass otherwise gets its signature)."""
    doc = (cls.__doc__ or "").strip()
    return "" if doc.startswith(f"{cls.__name__}(") else doc.splitlines()[0]


def missing_meanings() -> list[str]:
    return sorted({k.name for k in keys()} - set(MEANINGS))


def unused_meanings() -> list[str]:
    return sorted(set(MEANINGS) - {k.name for k in keys()})


def reference() -> str:
    """docs/configuration.md: one table per section, every key in declaration order."""
    out = [
        "# Configuration reference",
        "",
        f"<!-- Generated from tailctl/config.py by `{REGENERATE}`; do not edit by hand. -->",
        "",
        "One YAML file (`/etc/tailctl/tailctl.yaml` for the service). Every key has the default",
        "below, so an empty file is a Pi wired as the defaults say. `tailctl config show",
        "--defaults` prints them as YAML; `tailctl config check FILE` validates a file and names",
        "the key path of the first error. Besides each key's own type, bounds and choices, a",
        "config is refused when two valves or lines share an expander pin, a sensor input is",
        "used twice, a sensor names a missing ADC, a BUSY line has no CONVST line,",
        "`limits.min_kpa` is not below `limits.max_kpa`, or `safety.vacuum_kpa` is not more",
        "than 2 × `safety.verify_headroom_kpa` below `safety.supply_kpa`.",
        "",
        "`[]` in a key stands for every entry of that list (`valves.map[3].inflate` in a file",
        "and in errors); an entry's default is the value a key left out of it takes.",
    ]
    section = None
    for key in keys():
        top = key.path.split(".")[0]
        if top != section:
            section = top
            intro = _intro(typing.get_type_hints(Config)[top])
            out += ["", f"## `{top}`", ""] + ([intro, ""] if intro else [])
            out += [
                "| key | type | default | bounds or choices | meaning |",
                "|---|---|---|---|---|",
            ]
        meaning = MEANINGS.get(key.name, "").replace("|", "\\|")
        cells = (f"`{key.path}`", _type(key.hint), _default(key), _bounds(key), meaning)
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def _show(args: argparse.Namespace) -> int:
    cfg = Config() if args.defaults else config_from_args(args)
    print(dump(cfg), end="")
    return EXIT_OK


def _check(args: argparse.Namespace) -> int:
    path = args.file or args.config
    if path is None:
        raise UsageError("config check needs FILE (or -c FILE)")
    cfg = load(path)
    # What the daemon would refuse at start, refused here too: the unit's ExecStartPre runs this.
    problem = exposure_problem(cfg.net, load_key(cfg))
    if problem is not None:
        raise ConfigError("net.key_file", problem)
    print(f"{path}: ok")
    return EXIT_OK


def _reference(args: argparse.Namespace) -> int:
    text = reference()
    if args.out is None:
        print(text, end="")
    else:
        Path(args.out).write_text(text)
        print(f"{args.out}: {sum(1 for _ in keys())} keys")
    return EXIT_OK


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("config", help="show, check or document a configuration")
    verbs = p.add_subparsers(dest="config_verb", metavar="VERB", required=True)
    show = verbs.add_parser(
        "show", parents=[common], help="print the effective config as YAML that check accepts"
    )
    show.add_argument("--defaults", action="store_true", help="the embedded defaults only")
    show.set_defaults(func=_show)
    check = verbs.add_parser(
        "check", parents=[common], help="validate a config file (exit 1 naming the bad key)"
    )
    check.add_argument("file", metavar="FILE", nargs="?", help="the file (or -c FILE)")
    check.set_defaults(func=_check)
    ref = verbs.add_parser(
        "reference", help="print the reference of every key (Markdown) from the schema"
    )
    ref.add_argument(
        "-o", "--out", metavar="PATH", help=f"write it to PATH instead (`{REGENERATE}`)"
    )
    ref.set_defaults(func=_reference)
