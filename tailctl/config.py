"""YAML → frozen, typed configuration, validated with errors that name the key path.

Each section is a frozen dataclass whose defaults describe a Raspberry Pi wired as DESIGN §3
says. Field metadata carries the bounds (``span``) and allowed values (``choice``); the
builder in `tailctl.schema` walks the dataclasses, so a new key needs only a field here, and
the checks across fields (pins used twice, a CONVST clash) are here. Errors are `ConfigError`
with the path (``valves.map[3].inflate``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import ipaddress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from tailctl.schema import ConfigError, build, choice, describe, span

N_CHANNELS = 10


# --------------------------------------------------------------------------------- hardware


@dataclass(frozen=True)
class HardwareConfig:
    """Which buses to open: the Pi's real ones or emulated chips (``--mock`` overrides)."""

    backend: str = choice("real", "mock", default="real")


@dataclass(frozen=True)
class I2CConfig:
    bus: int = span(0, 255, "bus", default=1)
    retries: int = span(0, 20, "retries", default=3)
    retry_delay_us: int = span(0, 100_000, "µs", default=200)
    baudrate_hz: int = span(10_000, 1_000_000, "Hz", default=400_000)


@dataclass(frozen=True)
class ChannelPins:
    """Expander pins of one channel's inflate and deflate valve."""

    inflate: int = span(0, 15, "pin", default=0)
    deflate: int = span(0, 15, "pin", default=0)


@dataclass(frozen=True)
class ValvesConfig:
    inflate_address: int = span(0x20, 0x27, "address", default=0x20)
    deflate_address: int = span(0x20, 0x27, "address", default=0x21)
    # Pin low = valve energised: power-on, brown-out and a dead Pi leave the valves shut.
    active_low: bool = True
    map: tuple[ChannelPins, ...] = field(
        default_factory=lambda: tuple(ChannelPins(inflate=k, deflate=k) for k in range(N_CHANNELS))
    )


@dataclass(frozen=True)
class LineConfig:
    """A GPIO line (CONVST, BUSY, RESET): a spare expander pin, a gpiod line, or none."""

    backend: str = choice("none", "expander", "gpiod", default="none")
    address: int = span(0x20, 0x27, "address", default=0x21)
    pin: int = span(0, 15, "pin", default=10)
    chip: str = "/dev/gpiochip0"
    line: int = span(0, 511, "line", default=0)
    active_low: bool = False


@dataclass(frozen=True)
class ADCDevice:
    bus: int = span(0, 15, "bus", default=0)
    cs: int = span(0, 7, "chip select", default=0)


def _default_adc_devices() -> tuple[ADCDevice, ...]:
    return (ADCDevice(bus=0, cs=0), ADCDevice(bus=0, cs=1))


@dataclass(frozen=True)
class ADCConfig:
    devices: tuple[ADCDevice, ...] = field(default_factory=_default_adc_devices)
    range_v: float = choice(5.0, 10.0, default=5.0)
    spi_mode: int = span(0, 3, "mode", default=2)
    spi_hz: int = span(100_000, 20_000_000, "Hz", default=5_000_000)
    oversampling: int = span(0, 6, "log2 ratio", default=0)
    convst: LineConfig = field(
        default_factory=lambda: LineConfig(backend="expander", address=0x21, pin=10)
    )
    busy: LineConfig = field(default_factory=LineConfig)
    reset: LineConfig = field(default_factory=LineConfig)
    busy_timeout_us: int = span(5, 100_000, "µs", default=1_000)


@dataclass(frozen=True)
class SensorChannel:
    device: int = span(0, 7, "device", default=0)
    channel: int = span(0, 7, "channel", default=0)


@dataclass(frozen=True)
class SensorsConfig:
    # Sensor k on ADC device k // 8, input k % 8.
    map: tuple[SensorChannel, ...] = field(
        default_factory=lambda: tuple(SensorChannel(k // 8, k % 8) for k in range(N_CHANNELS))
    )
    supply_v: float = span(3.0, 5.5, "V", default=5.0)
    full_scale_kpa: float = span(1.0, 10_000.0, "kPa", default=413.685)
    # Outside [fault_low, fault_high]·Vs the SSC output means a wiring or sensor fault.
    fault_low: float = span(0.0, 0.5, "fraction of Vs", default=0.05)
    fault_high: float = span(0.5, 1.0, "fraction of Vs", default=0.95)
    # This many identical consecutive frames (all 8 inputs) from one ADC = it stopped
    # converting. A single quiet channel repeating its code at rest is healthy.
    frozen_samples: int = span(2, 100_000, "samples", default=100)
    calibration_file: str | None = None
    ambient_kpa: float = span(50.0, 120.0, "kPa", default=101.325)


@dataclass(frozen=True)
class ImuConfig:
    """Optional WitMotion IMU at the tail tip (hysteresis checks, paper §IV.E)."""

    device: str = "/dev/ttyUSB0"
    baudrate: int = choice(9600, 19200, 38400, 57600, 115200, 230400, default=115200)
    rate_hz: float = span(1.0, 1000.0, "Hz", default=100.0)


@dataclass(frozen=True)
class LimitsConfig:
    """Hard pressure limits (kPa abs): set-points are clamped into them, readings beyond trip."""

    min_kpa: float = span(0.0, 500.0, "kPa", default=40.0)
    max_kpa: float = span(0.0, 500.0, "kPa", default=210.0)


# ---------------------------------------------------------------------------------- control


@dataclass(frozen=True)
class ControlConfig:
    rate_hz: float = span(1.0, 500.0, "Hz", default=50.0)
    deadband_kpa: float = span(0.0, 50.0, "kPa", default=1.5)
    min_dwell_ms: float = span(0.0, 1_000.0, "ms", default=20.0)
    # The tick thread runs SCHED_FIFO at this priority (0 = off): on a busy machine the
    # normal scheduler delays a wake-up by up to its 24 ms latency target. The threads that
    # share the GIL with it run FIFO 1, so none is preempted holding it. Allowed by root,
    # CAP_SYS_NICE or RLIMIT_RTPRIO (the unit's LimitRTPRIO); refused → a warning, no FIFO.
    realtime_priority: int = span(0, 99, "priority", default=50)


@dataclass(frozen=True)
class SafetyConfig:
    # HOLD this long after the newest input's plan ran out (its last row's tick); for
    # one-row input that is the age of the newest datagram.
    stale_hold_ms: float = span(1.0, 60_000.0, "ms", default=60.0)
    stale_safe_s: float = span(0.01, 3_600.0, "s", default=2.0)
    overrun_streak: int = span(1, 10_000, "ticks", default=5)
    bus_error_ticks: int = span(1, 1_000, "ticks", default=2)
    # Valves must move their chamber (`tailctl.control.plausibility`): a valve open for
    # verify_ms must change its sensor's reading by verify_kpa, judged only while the reading
    # is verify_headroom_kpa or more from the source (supply_kpa / vacuum_kpa) and at most
    # verify_max_open valves share that manifold (more, and its pressure sags towards the
    # chambers: a slow or even reversed change is then plumbing, not a fault).
    verify_ms: float = span(40.0, 60_000.0, "ms", default=1_000.0)
    verify_kpa: float = span(0.5, 100.0, "kPa", default=3.0)
    verify_headroom_kpa: float = span(1.0, 200.0, "kPa", default=10.0)
    verify_max_open: int = span(1, 10, "valves", default=2)
    supply_kpa: float = span(0.0, 1_000.0, "kPa", default=160.0)
    vacuum_kpa: float = span(0.0, 1_000.0, "kPa", default=40.0)


@dataclass(frozen=True)
class NetConfig:
    """UDP server (DESIGN §4) and the target buffer it feeds; see `tailctl.net.gate`."""

    # Loopback unless configured: on another address the daemon needs key_file, allow or
    # insecure, or refuses to start (`tailctl.net.server.exposure_problem`).
    bind: str = "127.0.0.1"
    # 0 = any free port (tests); the bound port is then `NetServer.address`.
    port: int = span(0, 65_535, "port", default=5005)
    # Source addresses or networks ("10.0.0.7", "10.0.0.0/24"); empty = anyone.
    allow: tuple[str, ...] = ()
    # With a key, every datagram needs a valid HMAC tag (the file's bytes, whitespace-stripped).
    key_file: str | None = None
    # true = unsigned and without an allow-list on a non-loopback bind is meant (anyone on
    # the network can move the tail); false = the daemon refuses to start so.
    insecure: bool = False
    # Telemetry subscribers "host:port"; SUBSCRIBE datagrams add more for subscription_s.
    telemetry: tuple[str, ...] = ()
    subscription_s: float = span(1.0, 3_600.0, "s", default=10.0)
    max_subscribers: int = span(0, 64, "subscribers", default=8)
    workspace_radius_mm: float = span(1.0, 1_000.0, "mm", default=130.0)
    torso_limit_deg: float = span(1.0, 90.0, "deg", default=30.0)
    # Per-sender seq state is forgotten after this much silence (a restarted sender may reuse
    # its port with a fresh seq); with a key, stamps older than replay_window_ms behind the
    # newest from the same host are replays whatever the port.
    sender_timeout_s: float = span(0.1, 3_600.0, "s", default=5.0)
    replay_window_ms: float = span(10.0, 60_000.0, "ms", default=1_000.0)
    # A sender restarted within sender_timeout_s: with a key, an authenticated stamp newer
    # than its last with a lower seq; without, a seq more than restart_seq_window behind its
    # last after restart_pause_s of silence (closer behind is a late datagram: stale_seq).
    restart_pause_s: float = span(0.05, 3_600.0, "s", default=0.5)
    restart_seq_window: int = span(1, 2**30, "datagrams", default=64)
    # Target history kept for PPC (paper: 100 samples).
    history_samples: int = span(100, 100_000, "samples", default=100)


@dataclass(frozen=True)
class MountConfig:
    """Tail mounting on the quadruped (paper §V.A), mm in the torso frame at the COM."""

    com_to_root_mm: tuple[float, ...] = (-222.0, 0.0, 0.0)
    root_to_tip_mm: tuple[float, ...] = (-240.0, 0.0, 0.0)
    # Tail-base Y along the torso's +Y (left) by default; true if the tail's Y points right.
    mirror_y: bool = False
    # A TORSO datagram of one sample (the pose now) is extrapolated this far ahead at the rate
    # fitted over the last rate_window_ms of samples, so the PPC's look-ahead sees the motion
    # coming (0 = hold the pose; a plan of several samples is used as sent).
    predict_ms: float = span(0.0, 1_000.0, "ms", default=200.0)
    rate_window_ms: float = span(20.0, 2_000.0, "ms", default=200.0)


@dataclass(frozen=True)
class PPCConfig:
    models_dir: str | None = None
    mode: str = choice(
        "ik-only", "ppc", "ppc-ahead", "ppc-ikp", "linear", "linear-ahead", default="ppc-ahead"
    )
    # ppc-ahead: the whole PPC aims at the target this many ticks on, to make up for the lag
    # from set-point to chamber pressure that the nets (trained on measured pressure) omit.
    # 6 with a P-comp fitted through the FK (it makes up the pressure → tip lag itself); 8
    # suited the P-comps fitted to ΔP targets before (docs/models.md).
    ahead_ticks: int = span(1, 100, "ticks", default=6)
    # Task-space feedback (tailctl.ppc.feedback): the chain is identified online from the tip,
    # mocap while it is fresh (auto, mocap) or the FK estimate of the measured pressures.
    feedback: str = choice("auto", "off", "estimate", "mocap", default="auto")
    mocap_latency_ms: float = span(0.0, 500.0, "ms", default=10.0)
    mocap_timeout_ms: float = span(20.0, 5_000.0, "ms", default=100.0)
    feedback_max_mm: float = span(0.0, 100.0, "mm", default=35.0)
    # Reach (tailctl.ppc.feedback): once the tail has shown that it needs aims further than
    # feedback_max_mm, an aim may go 25 mm further, and 25 more each time it shows that is
    # not enough, up to this; the part past feedback_max_mm goes on in pressure space along
    # the IK's trend. At most feedback_max_mm: never.
    feedback_reach_mm: float = span(0.0, 200.0, "mm", default=100.0)
    # Learning per lap (tailctl.ppc.laps): on a path that repeats, the aims learn from the
    # earlier laps' tip error, within feedback_max_mm.
    lap_learning: bool = True
    # Where the feedback's model of the tail is kept across starts (tailctl.ppc.feedback_state):
    # auto = feedback.json in models_dir if writable, else /var/lib/tailctl/feedback.json (the
    # shipped models are package data), none on mock buses; a file; null = not kept.
    feedback_state: str | None = "auto"


@dataclass(frozen=True)
class RecorderConfig:
    enabled: bool = False
    dir: str = "/var/lib/tailctl/recordings"
    chunk_s: float = span(0.05, 60.0, "s", default=1.0)
    # mcap: one recording.mcap (Foxglove, PlotJuggler, mcap tools); npz: format-1 chunk files.
    format: str = choice("mcap", "npz", default="mcap")
    # Retention (`tailctl.telemetry.retention`), applied at start and at each chunk boundary
    # to the recordings in dir, oldest first, never the one being written; 0 = no bound.
    # max_mb: total size of the recordings in dir (MB = 2**20 bytes, as `du -m`).
    max_mb: float = span(0.0, 1_000_000.0, "MB", default=2048.0)
    # keep_count: at most this many recordings (the one being written included).
    keep_count: int = span(0, 1_000_000, "recordings", default=0)
    # keep_days: recordings last written longer ago than this are deleted.
    keep_days: float = span(0.0, 3650.0, "days", default=0.0)
    # min_free_mb: start-up refuses a disk with less free; a running recorder stops there.
    min_free_mb: float = span(0.0, 1_000_000.0, "MB", default=256.0)
    # segment_min: a new recording (a folder beside the first) every this many minutes.
    segment_min: float = span(0.0, 10_080.0, "min", default=60.0)


@dataclass(frozen=True)
class VizConfig:
    """Live view: a Foxglove WebSocket server (`tailctl.telemetry.foxglove`)."""

    # null = on with `run --sim` and `demo`, off otherwise (the service).
    enabled: bool | None = None
    bind: str = "0.0.0.0"
    # 0 = any free port (tests); the bound port is logged as viz.listening.
    port: int = span(0, 65_535, "port", default=8765)
    max_clients: int = span(1, 32, "clients", default=4)
    # A client whose unsent data exceeds this loses messages (counted) instead of queueing.
    client_buffer_kb: int = span(16, 65_536, "KiB", default=1024)
    # Sends a second, each carrying every sample since the last. A send costs the daemon
    # ≈ 0.4 ms of CPU however few samples it holds (`bench loop --viz-client`), so more is
    # smoother to watch and dearer.
    update_hz: float = span(1, 50, "Hz", default=5.0)


@dataclass(frozen=True)
class LoggingConfig:
    level: str = choice("debug", "info", "warning", "error", default="info")
    format: str = choice("json", "console", default="json")


@dataclass(frozen=True)
class Config:
    hardware: HardwareConfig = field(default_factory=HardwareConfig)
    i2c: I2CConfig = field(default_factory=I2CConfig)
    valves: ValvesConfig = field(default_factory=ValvesConfig)
    adc: ADCConfig = field(default_factory=ADCConfig)
    sensors: SensorsConfig = field(default_factory=SensorsConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    net: NetConfig = field(default_factory=NetConfig)
    mount: MountConfig = field(default_factory=MountConfig)
    ppc: PPCConfig = field(default_factory=PPCConfig)
    recorder: RecorderConfig = field(default_factory=RecorderConfig)
    viz: VizConfig = field(default_factory=VizConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    # Where the file came from, so relative paths in it resolve beside it.
    source: str | None = field(default=None, metadata={"internal": True})

    def resolve(self, path: str) -> Path:
        """A path from the config, relative to the config file's folder."""
        p = Path(path).expanduser()
        if p.is_absolute() or self.source is None:
            return p
        return Path(self.source).parent / p


# ----------------------------------------------------------------------------------- loader


def _validate(cfg: Config) -> None:
    v = cfg.valves
    if len(v.map) != N_CHANNELS:
        raise ConfigError("valves.map", f"needs {N_CHANNELS} channels, got {len(v.map)}")
    used: dict[tuple[int, int], str] = {}
    convst = cfg.adc.convst
    for role in ("convst", "busy", "reset"):
        line: LineConfig = getattr(cfg.adc, role)
        if line.backend == "expander":
            used[(line.address, line.pin)] = f"adc.{role}"
    for k, pins in enumerate(v.map):
        for role, address in (("inflate", v.inflate_address), ("deflate", v.deflate_address)):
            pin = getattr(pins, role)
            where = f"valves.map[{k}].{role}"
            other = used.get((address, pin))
            if other is not None:
                raise ConfigError(where, f"pin {pin} of expander {address:#04x} is already {other}")
            used[(address, pin)] = where
    if convst.backend == "none" and cfg.adc.busy.backend != "none":
        raise ConfigError("adc.busy", "a BUSY line needs a CONVST line to start conversions")
    s = cfg.sensors
    if len(s.map) != N_CHANNELS:
        raise ConfigError("sensors.map", f"needs {N_CHANNELS} channels, got {len(s.map)}")
    seen: dict[tuple[int, int], int] = {}
    for k, ch in enumerate(s.map):
        where = f"sensors.map[{k}]"
        if ch.device >= len(cfg.adc.devices):
            raise ConfigError(
                f"{where}.device", f"device {ch.device} but adc.devices has {len(cfg.adc.devices)}"
            )
        if (ch.device, ch.channel) in seen:
            raise ConfigError(
                where,
                f"device {ch.device} channel {ch.channel} is already sensors.map"
                f"[{seen[(ch.device, ch.channel)]}]",
            )
        seen[(ch.device, ch.channel)] = k
    if cfg.limits.min_kpa >= cfg.limits.max_kpa:
        raise ConfigError(
            "limits", f"min_kpa {cfg.limits.min_kpa:g} must be below max_kpa {cfg.limits.max_kpa:g}"
        )
    if len(cfg.mount.com_to_root_mm) != 3 or len(cfg.mount.root_to_tip_mm) != 3:
        raise ConfigError("mount", "com_to_root_mm and root_to_tip_mm are [x, y, z] in mm")
    sf = cfg.safety
    if sf.vacuum_kpa + 2 * sf.verify_headroom_kpa >= sf.supply_kpa:
        raise ConfigError(
            "safety.vacuum_kpa",
            f"{sf.vacuum_kpa:g} kPa leaves no pressure to verify valves in: it must be more than "
            f"2 × verify_headroom_kpa ({sf.verify_headroom_kpa:g}) below supply_kpa "
            f"{sf.supply_kpa:g}",
        )
    if cfg.ppc.feedback_state is not None and not cfg.ppc.feedback_state.strip():
        raise ConfigError(
            "ppc.feedback_state", f"{cfg.ppc.feedback_state!r} names no file: a path, auto or null"
        )
    _validate_net(cfg.net)


def _validate_net(net: NetConfig) -> None:
    for i, entry in enumerate(net.allow):
        try:
            ipaddress.ip_network(entry, strict=False)
        except ValueError:
            where = f"net.allow[{i}]"
            raise ConfigError(where, f"{entry!r} is not an address or network") from None
    for i, entry in enumerate(net.telemetry):
        host, _, port = entry.rpartition(":")
        if not host or not port.isdigit() or not 1 <= int(port) <= 65_535:
            raise ConfigError(f"net.telemetry[{i}]", f"{entry!r} is not host:port")


def from_dict(data: dict[str, Any] | None, source: str | None = None) -> Config:
    """Build and validate a Config from parsed YAML (``None`` = all defaults)."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError("", f"the top level must be a mapping, got {describe(data)}")
    cfg = build(Config, data, "")
    cfg = dataclasses.replace(cfg, source=source)
    _validate(cfg)
    return cfg


def load(path: str | Path | None) -> Config:
    """Read a YAML config file; ``None`` gives the embedded defaults."""
    if path is None:
        return from_dict(None)
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError("", f"cannot read config {p}: {exc.strerror}") from exc
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ConfigError("", f"{p}: not valid YAML{where}") from exc
    return from_dict(data, source=str(p))


def to_dict(cfg: Config) -> dict[str, Any]:
    """The config as plain data that `from_dict` accepts back unchanged."""

    def plain(value: Any) -> Any:
        if dataclasses.is_dataclass(value):
            return {
                f.name: plain(getattr(value, f.name))
                for f in dataclasses.fields(value)
                if not f.metadata.get("internal")
            }
        if isinstance(value, tuple):
            return [plain(v) for v in value]
        return value

    return plain(cfg)


def dump(cfg: Config) -> str:
    return yaml.safe_dump(to_dict(cfg), sort_keys=False, default_flow_style=None)


def fingerprint(cfg: Config) -> str:
    """A short hash of the effective config, stamped on results and recordings."""
    return hashlib.sha256(dump(cfg).encode()).hexdigest()[:12]


def with_backend(cfg: Config, backend: str) -> Config:
    return dataclasses.replace(cfg, hardware=dataclasses.replace(cfg.hardware, backend=backend))
