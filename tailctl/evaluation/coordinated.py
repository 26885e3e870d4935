"""Paper §V as an evaluation: the tail on a quadruped whose torso twists (Fig. 10–11, Table V).

The twin rides a `MovingBase` (torso yaw and pitch about the COM, gravity in the world
frame). The quadruped side is a `Robot` that encodes every sample as a real v1 datagram
(`tailctl.net.protocol`) and hands it to the daemon's own gate and router, on the lock-step
clock: bytes, seq, stamps, HMAC-free allow-all gate and `route` are exactly what a UDP
datagram from the robot meets, without a socket, so every run is deterministic and as fast
as the CPU allows.

- ``coordinated`` rows (§V.C, Table V): the torso twists ±13° sinusoidally in yaw, in pitch,
  then in both (three cycles each) at 2.6 °/s and faster; TORSO streams at 50 Hz (one
  sample, the pose now) and the daemon keeps Q at ``q0``. Q is the twin's tip in the world
  frame; the error is Q − q0 with q0 = (0, 0), the target at rest. ``virtual_range`` is Q's
  range with the tail inactive (valves shut) under the same torso motion, the paper's
  "virtual workspace". Feedback ``mocap`` is a camera on the robot: frames in the tail-base
  frame, the frame of the targets the daemon follows.
- ``base_angle`` rows (§V.B, Fig. 10(b)): one pressure sequence (the PPC's set-points for a
  circle at 0°) replayed as PRESSURE with the base pitched −15°, 0°, +15°, the tip compared in
  the tail-base frame against the 0° replay; and the PPC (trained at 0°) tracking the same
  circle at each base angle.
- ``bucket`` row (§V.D, Fig. 11(f)): a TARGET_WORLD plan (Q down to a pick point and back)
  while the torso pitches; the daemon composes the two.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from tailctl.config import Config
from tailctl.evaluation import scoring
from tailctl.evaluation.evaluate import Case, _pipeline, plan
from tailctl.net.protocol import Command, Kind, encode_command, encode_samples
from tailctl.ppc.feedback import SOURCES
from tailctl.ppc.pipeline import Models
from tailctl.sim.base import MOTIONS, MovingBase, Sway, TorsoMotion, still

if TYPE_CHECKING:
    from tailctl.daemon import Daemon

AMPLITUDE_DEG = 13.0
PAPER_RATE_DEG_S = 2.6
RATES = (PAPER_RATE_DEG_S, 4 * PAPER_RATE_DEG_S, 8 * PAPER_RATE_DEG_S)
CYCLES = 3
SETTLE_S = 3.0  # at rest first: the tail reaches q0, the nets and the feedback warm up
BASE_PITCHES = (-15.0, 0.0, 15.0)
BASE_CASE = Case("circle", 75.0, 3)
ROBOT = ("10.0.0.2", 47_000)
CAMERA = ("10.0.0.3", 47_001)


class Robot:
    """The quadruped's side of the wire: v1 datagrams through the daemon's gate and router."""

    def __init__(self, cfg: Config, daemon: Daemon, period_s: float) -> None:
        from tailctl.control.torso import TorsoCompensation
        from tailctl.daemon.inputs import route
        from tailctl.net.gate import Gate

        self._gate = Gate(cfg.net, cfg.limits)
        self._torso = TorsoCompensation(cfg.mount, cfg.net.workspace_radius_mm, period_s)
        self._route = route
        self._inputs = daemon.inputs
        self._seq: dict[tuple[str, int], int] = {}

    def _deliver(self, data_of: Callable[[int, int], bytes], now: float, source: tuple) -> None:
        seq = self._seq[source] = self._seq.get(source, 0) + 1
        msg = self._gate.check(data_of(seq, round(now * 1e6)), source, now)
        if msg is not None:
            self._route(self._inputs, self._torso, msg, now)
        elif source != CAMERA:  # a camera frame off the workspace is the gate's to drop
            raise RuntimeError(f"the gate dropped a datagram: {self._gate.counters()['dropped']}")

    def send(self, kind: Kind, rows: np.ndarray, now: float, source: tuple = ROBOT) -> None:
        self._deliver(lambda seq, us: encode_samples(kind, rows, seq, us), now, source)

    def command(self, command: Command, now: float) -> None:
        self._deliver(lambda seq, us: encode_command(command, seq, us), now, ROBOT)

    def camera(self, latency_s: float) -> Callable[[float, float, float], None]:
        """A twin mocap listener sending each frame as a MOCAP datagram when it arrives."""
        return lambda t, y, z: self.send(Kind.MOCAP, np.array([[y, z]]), t + latency_s, CAMERA)


@dataclass
class Trace:
    """One lock-step run: per tick the time, torso pose, tip (world and base), set-points."""

    t: list[float] = field(default_factory=list)
    torso: list[tuple[float, float]] = field(default_factory=list)
    world: list[np.ndarray] = field(default_factory=list)
    base: list[np.ndarray] = field(default_factory=list)
    setpoints: list[np.ndarray] = field(default_factory=list)

    def array(self, name: str) -> np.ndarray:
        return np.asarray(getattr(self, name), dtype=float)


#: Per tick: (tick, time) → datagrams (kind, rows) the robot sends before the tick.
Stream = Callable[[int, float], list[tuple[Kind, np.ndarray]]]


def drive(
    cfg: Config,
    motion: TorsoMotion,
    seconds: float,
    stream: Stream,
    models: Models | None = None,
    feedback: str = "off",
    seed: int = 0,
) -> Trace:
    """The daemon in lock-step with the twin on a moving base, fed by ``stream``; without
    ``models`` no PPC is loaded, and with an empty stream the tail stays inactive."""
    from tailctl.control.safety import State
    from tailctl.daemon import Daemon, LockStep
    from tailctl.sim import SimRig

    pipeline = None if models is None else _pipeline(models, cfg.ppc.mode, "ik", cfg, feedback)
    trace = Trace()
    with SimRig(cfg, seed=seed, base=MovingBase(cfg.mount, motion)) as rig:
        daemon = Daemon(rig.cfg, rig.hardware, pipeline=pipeline)
        steps = LockStep(daemon, rig.twin.step)
        robot = Robot(rig.cfg, daemon, daemon.period)
        if feedback == "mocap":
            rig.twin.on_mocap(robot.camera(rig.twin.params.mocap_latency_s))
        active = bool(stream(0, 0.0))
        if active:
            robot.command(Command.RESUME, steps.now)
        for i in range(round(seconds / daemon.period)):
            now = steps.now
            trace.t.append(now)
            trace.torso.append(motion(now))
            trace.world.append(rig.twin.tip_world_mm.copy())
            trace.base.append(rig.twin.tip_mm.copy())
            for kind, rows in stream(i, now):
                robot.send(kind, rows, now)
            record = steps.tick()
            trace.setpoints.append(record.setpoints)
            if active and record.state is not State.RUN:
                raise RuntimeError(f"daemon left RUN at {now:.2f} s: {record.state.name}")
    if pipeline is not None and feedback != "off" and pipeline.feedback_source != feedback:
        raise RuntimeError(f"asked for {feedback} feedback, ended on {pipeline.feedback_source}")
    return trace


def torso_stream(motion: TorsoMotion) -> Stream:
    """TORSO at every tick: one sample, the pose now (what a robot's state estimate gives)."""
    return lambda _i, t: [(Kind.TORSO, np.array([motion(t)]))]


def _idle(_i: int, _t: float) -> list[tuple[Kind, np.ndarray]]:
    return []


# -------------------------------------------------------------------------- §V.C rows


@dataclass(frozen=True)
class Coordinated:
    motion: str
    rate_deg_s: float
    feedback: str
    t: np.ndarray
    active: np.ndarray  # Q world (n, 2) mm, tail following the torso
    inactive: np.ndarray  # Q world with the valves shut
    scored: np.ndarray  # bool (n,): the torso cycles

    def row(self) -> dict[str, object]:
        err = self.active[self.scored]  # Q − q0, q0 = (0, 0)
        rmse = np.sqrt(np.mean(err**2, axis=0))
        virtual = self.inactive[self.scored]
        span = virtual.max(axis=0) - virtual.min(axis=0)
        out: dict[str, object] = {
            "where": "coordinated",
            "motion": self.motion,
            "rate_deg_s": round(self.rate_deg_s, 2),
            "feedback": self.feedback,
        }
        for k, axis in enumerate("yz"):
            out[f"rmse_{axis}_mm"] = round(float(rmse[k]), 3)
            out[f"sd_{axis}_mm"] = round(float(err[:, k].std()), 3)
            out[f"mean_err_{axis}_mm"] = round(float(err[:, k].mean()), 3)
            out[f"max_err_{axis}_mm"] = round(float(np.abs(err[:, k]).max()), 3)
            out[f"virtual_range_{axis}_mm"] = round(float(span[k]), 3)
        for k, axis in enumerate("yz"):
            driven = DRIVES[self.motion][k]
            out[f"rmse_{axis}_pct"] = round(100 * rmse[k] / span[k], 3) if driven else None
        out.update(self._response())
        return out

    def _response(self) -> dict[str, object]:
        """Why a fast torso breaks it: the speed Q would need, and how much of the needed
        counter-motion the tail made (gain) how late (lag), on the most driven axis."""
        k = int(np.argmax(self.inactive[self.scored].std(axis=0)))
        need = -self.inactive[self.scored, k]  # the counter-motion that keeps Q at q0
        did = (self.active - self.inactive)[self.scored, k]  # what the tail did
        dt = float(self.t[1] - self.t[0])
        speed = np.linalg.norm(np.diff(self.inactive[self.scored], axis=0), axis=1).max() / dt
        shifts = range(0, min(len(need) // 2, round(1.0 / dt)))
        corr = [np.dot(need[: len(need) - s], did[s:]) / (len(need) - s) for s in shifts]
        return {
            "virtual_peak_speed_mm_s": round(float(speed), 1),
            "gain": round(float(did.std() / need.std()), 3),
            "lag_ms": round(1000 * dt * int(np.argmax(corr))),
        }


#: Which axes of Q a motion drives (Table V pairs Y with yaw and Z with pitch); the other
#: axis of a one-axis motion barely moves, so a percentage of its range says nothing.
DRIVES = {"yaw": (True, False), "pitch": (False, True), "both": (True, True)}


def coordinated(
    cfg: Config,
    models: Models,
    motion: str,
    rate_deg_s: float,
    feedbacks: tuple[str, ...] = SOURCES,
    cycles: int = CYCLES,
    seed: int = 0,
) -> list[Coordinated]:
    """One torso motion: the inactive tail once, then the daemon with each feedback."""
    pose = Sway(motion, AMPLITUDE_DEG, rate_deg_s, cycles, start_s=SETTLE_S)
    seconds = pose.end_s
    inactive = drive(cfg, pose, seconds, _idle, seed=seed)
    t = inactive.array("t")
    begin, end = pose.cycles_s
    scored = (t >= begin) & (t <= end)
    runs = []
    for fb in feedbacks:
        trace = drive(cfg, pose, seconds, torso_stream(pose), models, fb, seed)
        runs.append(
            Coordinated(
                motion,
                rate_deg_s,
                fb,
                t,
                trace.array("world"),
                inactive.array("world"),
                scored,
            )
        )
    return runs


# -------------------------------------------------------------------------- §V.B rows


def _target_stream(targets: np.ndarray, chunk: int = 16) -> Stream:
    padded = np.concatenate((targets, np.repeat(targets[-1:], chunk, axis=0)))
    return lambda i, _t: [(Kind.TARGET, padded[i : i + chunk])]


def _pressure_stream(setpoints: np.ndarray) -> Stream:
    return lambda i, _t: [(Kind.PRESSURE, setpoints[i : i + 1])]


def base_angle(
    cfg: Config, models: Models, pitches: tuple[float, ...] = BASE_PITCHES, seed: int = 0
) -> list[dict[str, object]]:
    """Fig. 10(b) and the PPC at a pitched base: one row per base pitch."""
    p = plan(BASE_CASE)
    seconds = len(p.targets) * 0.02
    ppc = {
        pitch: drive(
            cfg, still(0.0, pitch), seconds, _target_stream(p.targets), models, "estimate", seed
        )
        for pitch in pitches
    }
    sequence = ppc[0.0].array("setpoints")
    replay = {
        pitch: drive(cfg, still(0.0, pitch), seconds, _pressure_stream(sequence), seed=seed)
        for pitch in pitches
    }
    reference = replay[0.0].array("base")[p.scored]
    rows = []
    for pitch in pitches:
        ry, rz = scoring.rmse_yz(reference, replay[pitch].array("base")[p.scored])
        ty, tz = scoring.rmse_yz(p.targets[p.scored], ppc[pitch].array("base")[p.scored])
        rows.append(
            {
                "where": "base_angle",
                "pitch_deg": pitch,
                "rmse_y_mm": round(ry, 3),
                "rmse_z_mm": round(rz, 3),
                "ppc_rmse_y_mm": round(ty, 3),
                "ppc_rmse_z_mm": round(tz, 3),
                "ppc_nrmse_pct": round(scoring.nrmse_pct(ty, tz), 3),
                "feedback": "estimate",
                "case": f"{BASE_CASE.shape} {BASE_CASE.speed_mm_s:g} mm/s",
            }
        )
    return rows


# -------------------------------------------------------------------------- §V.D row

BUCKET_PITCH_DEG = -11.4  # the paper's torso pitch for the pick
BUCKET_AIM_MM = (0.0, -150.0)  # Q's pick point in the world frame (below and behind q0)


def bucket(cfg: Config, models: Models, seed: int = 0) -> tuple[dict[str, object], Trace]:
    """The torso pitches to −11.4° and back while a TARGET_WORLD plan takes Q down to the pick
    point and back; the daemon composes them. Scored: Q against the world plan."""
    duration = 12.0
    ticks = round(duration / 0.02)
    s = np.clip((np.arange(ticks) * 0.02 - SETTLE_S) / 3.0, 0.0, 1.0)
    ramp = np.where(np.arange(ticks) * 0.02 < SETTLE_S + 4.5, s, s[::-1])
    ramp = 0.5 - 0.5 * np.cos(np.pi * ramp)
    aim = ramp[:, None] * np.array(BUCKET_AIM_MM)

    def pose(t: float) -> tuple[float, float]:
        return (0.0, BUCKET_PITCH_DEG * float(ramp[min(round(t / 0.02), ticks - 1)]))

    def stream(i: int, t: float) -> list[tuple[Kind, np.ndarray]]:
        return [(Kind.TORSO, np.array([pose(t)])), (Kind.TARGET_WORLD, aim[i : i + 16])]

    trace = drive(cfg, pose, duration, stream, models, "estimate", seed)
    scored = np.arange(ticks) * 0.02 >= SETTLE_S
    ry, rz = scoring.rmse_yz(aim[scored], trace.array("world")[scored])
    row = {
        "where": "bucket",
        "pitch_deg": BUCKET_PITCH_DEG,
        "aim_mm": list(BUCKET_AIM_MM),
        "reached_mm": np.round(trace.array("world")[np.argmax(ramp)], 2).tolist(),
        "rmse_y_mm": round(ry, 3),
        "rmse_z_mm": round(rz, 3),
        "feedback": "estimate",
    }
    return row, trace


# ------------------------------------------------------------------------------ suite


def suite(
    cfg: Config,
    models: Models,
    rates: tuple[float, ...] = RATES,
    motions: tuple[str, ...] = MOTIONS,
    cycles: int = CYCLES,
) -> Iterator[dict[str, object] | Coordinated]:
    """Everything, in report order: coordinated runs, the base-angle rows, the bucket row."""
    for rate in rates:
        for motion in motions:
            yield from coordinated(cfg, models, motion, rate, cycles=cycles)
    yield from base_angle(cfg, models)
    yield bucket(cfg, models)[0]


# ----------------------------------------------------------------------------- report


def plot(runs: list[Coordinated], path: Path) -> Path:
    """Fig. 11(d): Q in Y and Z over time, the inactive tail against each active run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    first = runs[0]
    fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for k, ax in enumerate(axes):
        ax.plot(first.t, first.inactive[:, k], "k--", lw=1.0, label="tail inactive (virtual)")
        for r in runs:
            ax.plot(r.t, r.active[:, k], lw=0.9, label=f"active, feedback {r.feedback}")
        ax.set_ylabel(f"{'YZ'[k]} (mm)")
    axes[1].set_xlabel("t (s)")
    axes[0].legend(fontsize=7, loc="upper right")
    axes[0].set_title(
        f"Q in the world frame: torso {first.motion} ±{AMPLITUDE_DEG:g}° at "
        f"{first.rate_deg_s:g} °/s (q0 = 0)",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write(rows: list[dict[str, object]], runs: list[Coordinated], out: Path) -> list[Path]:
    """coordinated.json with every row, and one Fig. 11(d) plot per motion and rate."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / "coordinated.json"
    path.write_text(json.dumps({"rows": rows}, indent=1))
    written = [path]
    groups: dict[tuple[str, float], list[Coordinated]] = {}
    for r in runs:
        groups.setdefault((r.motion, r.rate_deg_s), []).append(r)
    for (motion, rate), group in groups.items():
        written.append(plot(group, out / f"coordinated_{motion}_{rate:g}.png"))
    return written


def main(
    cfg: Config, models: Models, rates: tuple[float, ...], cycles: int, out: Path, as_json: bool
) -> int:
    """`tailctl eval --sim --coordinated`: every row printed as it comes, then the report."""
    import sys

    rows: list[dict[str, object]] = []
    runs: list[Coordinated] = []
    for item in suite(cfg, models, rates, cycles=cycles):
        row = item.row() if isinstance(item, Coordinated) else item
        if isinstance(item, Coordinated):
            runs.append(item)
        rows.append(row)
        if as_json:
            print(json.dumps(row), flush=True)
        else:
            print(" ".join(f"{k}={v}" for k, v in row.items()), flush=True)
    written = write(rows, runs, out)
    print(f"tailctl eval: wrote {written[0]} and {len(written) - 1} plots", file=sys.stderr)
    return 0
