"""The control daemon: one tick as a function of time, the deadline loop, the asyncio side.

Three layers, on purpose:

* `Daemon.tick(now)` runs exactly one tick in the fixed order — read pressures → supervise →
  set-points → valve decisions → valve write → publish — for the time ``now`` (monotonic
  seconds). It owns no clock and never sleeps, so a lock-step driver can run the daemon and
  the twin as fast as the CPU allows (`LockStep`: data generation, closed-loop evaluation).
* `DeadlineLoop` calls the tick on absolute ``time.monotonic()`` deadlines from a dedicated
  thread: sleep to just before the deadline, spin the rest, skip (and count) deadlines that an
  overrun made impossible, never burst. Chosen by measurement (``tests/bench/wakeup.py``,
  50 Hz, the 2-core development machine): asyncio's timer woke 0.75 ms late at p50 and 3 ms
  at p99; a thread sleeping to the deadline 0.15 / 0.2 ms; sleeping to 0.3 ms before it and
  spinning 2 / 7 µs. SCHED_FIFO for this thread (``control.realtime_priority``) removes the
  multi-millisecond outliers the normal scheduler gives on a busy machine.
* `Runtime` is the asyncio side: the UDP server, telemetry, recorder, signals, sd_notify and
  lifecycle. It reaches the tick only through `Inputs`, whose slots hold the latest value,
  so the tick never waits for the network.

Lock-step use (no threads, no sleeping; ``step(dt)`` advances whatever is behind the buses)::

    rig = SimRig(cfg)                                  # mock buses + twin + real drivers
    daemon = Daemon(cfg, rig.hardware)
    steps = LockStep(daemon, rig.twin.step)
    daemon.inputs.put_command(Command.RESUME, steps.now)
    daemon.inputs.put_pressure(np.full(10, 120.0), steps.now)
    records = steps.run(seconds=2.0)                   # 100 `TickRecord`s

Set-points come from the source the newest input selected. PRESSURE rows (kind 5) are a plan
of set-points, row i for the i-th tick after the tick that takes it up; TARGET rows (and
TORSO angles, turned into targets by end-point compensation) feed a `TargetBuffer` that the
PPC pipeline (`SetpointPipeline`, e.g. `tailctl.ppc.Pipeline`) turns into set-points. Without
a pipeline, target input is refused and counted under ``no-ppc`` with the reason, and the
daemon stays in PRESSURE mode.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import math
import os
import signal
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import structlog

from tailctl.config import N_CHANNELS, Config, ConfigError, to_dict
from tailctl.control.safety import Command, State, Supervisor, TickHealth, Transition
from tailctl.control.targets import TargetBuffer
from tailctl.control.torso import TorsoCompensation
from tailctl.control.valves import ValveController, clamp_setpoints
from tailctl.hal.bus import HardwareError
from tailctl.hal.rig import Hardware
from tailctl.hal.valves import guard_states
from tailctl.net.protocol import Kind, Message, Telemetry
from tailctl.telemetry.publisher import TelemetryPublisher, age_ms, telemetry_flags
from tailctl.telemetry.recorder import Recorder
from tailctl.telemetry.sdnotify import Notifier

log = structlog.get_logger("tailctl.daemon")

NO_POINT = (math.nan, math.nan)
# The tick thread takes the GIL back within this after waking (default 5 ms is a tick's
# quarter at 50 Hz).
SWITCH_INTERVAL_S = 0.0002
SPIN_S = 300e-6
MAX_QUEUED_COMMANDS = 256


class SetpointPipeline(Protocol):
    """Where the PPC plugs in (`tailctl.ppc.Pipeline` satisfies it).

    ``step(tick, target, ahead)`` returns an object whose ``p_cp`` are the set-points kPa[10]
    for ``tick`` (the daemon clamps them again); ``ahead`` is the target ``lookahead`` ticks
    on. ``reset()`` runs when RUN is entered, so streaming state does not span a pause.
    ``estimate(kpa)`` is the FK end-point estimate (y, z) mm from measured pressures.
    """

    @property
    def lookahead(self) -> int: ...

    def step(self, tick: int, target: np.ndarray, ahead: np.ndarray) -> Any: ...

    def reset(self) -> None: ...

    def estimate(self, measured_kpa: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class Chunk:
    """Rows that arrived in one datagram: row i is meant for the i-th tick from now."""

    rows: np.ndarray
    at: float
    seq: int = 0
    stamp_us: int = 0


def _chunk(rows: np.ndarray, width: int, at: float, seq: int, stamp_us: int) -> Chunk:
    values = np.array(rows, dtype=float).reshape(-1, width)
    values.setflags(write=False)
    return Chunk(values, at, seq, stamp_us)


@dataclass
class Inputs:
    """Latest-value slots between the asyncio side (writers) and the tick (reader).

    Each slot is replaced by one attribute assignment of an immutable value, so the tick
    sees either the old or the new sample and never a half-written one. Commands and mocap
    samples queue (none may be lost); set-point and target chunks keep only the newest.
    """

    pressure: Chunk | None = None
    targets: Chunk | None = None
    mocap: tuple[tuple[float, float], float] | None = None  # (y, z), arrival
    mode: str = "pressure"
    input_at: float | None = None
    commands: deque[tuple[Command, float]] = field(default_factory=deque)
    mocap_queue: deque[tuple[float, tuple[float, float]]] = field(
        default_factory=lambda: deque(maxlen=4096)
    )
    stop: str | None = None
    refused: Counter[str] = field(default_factory=Counter)
    ppc_unavailable: str | None = "no PPC pipeline loaded"

    def put_pressure(self, rows: np.ndarray, now: float, seq: int = 0, stamp_us: int = 0) -> None:
        """PRESSURE set-points: one row of 10 kPa, or a plan of rows (one per tick)."""
        self.pressure = _chunk(rows, N_CHANNELS, now, seq, stamp_us)
        self.mode = "pressure"
        self.input_at = now

    def put_targets(self, rows: np.ndarray, now: float, seq: int = 0, stamp_us: int = 0) -> bool:
        """TARGET (y, z) mm rows; False, and counted under ``no-ppc``, without a pipeline."""
        if self.ppc_unavailable is not None:
            self.refused["no-ppc"] += 1
            return False
        self.targets = _chunk(rows, 2, now, seq, stamp_us)
        self.mode = "target"
        self.input_at = now
        return True

    def plan_until(self, period: float) -> float | None:
        """When the newest chunk's last row is due (arrival + rows − 1 ticks): the plan
        that bridges lost datagrams until then."""
        chunk = self.targets if self.mode == "target" else self.pressure
        return None if chunk is None else chunk.at + (len(chunk.rows) - 1) * period

    def put_command(self, command: Command, now: float) -> None:
        if len(self.commands) >= MAX_QUEUED_COMMANDS:  # a flood between two ticks
            self.refused["command_queue_full"] += 1
            return
        self.commands.append((Command(command), now))

    def put_mocap(self, yz: tuple[float, float], now: float) -> None:
        sample = (float(yz[0]), float(yz[1]))
        self.mocap = (sample, now)
        self.mocap_queue.append((now, sample))

    def request_stop(self, reason: str) -> None:
        """SIGTERM/SIGINT: the next tick trips SAFE with this reason and the loop ends."""
        if self.stop is None:
            self.stop = reason


@dataclass(frozen=True)
class TickRecord:
    """What one tick measured and did; the newest is what telemetry and status show."""

    tick: int
    t: float
    state: State
    reason: str
    kpa: np.ndarray  # NaN where the read failed
    setpoints: np.ndarray  # NaN = no set-point
    valves: int  # bit k inflate k open, bit 10 + k deflate k open
    target: tuple[float, float]
    estimate: tuple[float, float]
    mocap: tuple[float, float]
    mode: str
    healthy: bool  # read and write both went through
    sensor_fault: bool
    bus_error: bool
    input_at: float | None  # arrival of the newest set-point input
    applied: Chunk | None  # the PRESSURE chunk the set-points came from
    written_at: float  # time.monotonic() right after the valve write (for latency figures)


#: Ticks of lateness kept for the percentiles (33 min at 50 Hz).
LATENESS_KEPT = 100_000


@dataclass
class LoopStats:
    """Deadline-loop figures, written by the loop thread, read by telemetry and benchmarks.

    Lateness goes into a preallocated ring, so the tick allocates nothing for it and the
    memory is the same after a minute and after a month (a deque of floats grew by 3.2 MB
    until it was full: the soak's RSS growth).
    """

    overruns: int = 0
    skipped: int = 0
    streak: int = 0
    lateness_s: np.ndarray = field(default_factory=lambda: np.zeros(LATENESS_KEPT))
    samples: int = 0
    last_lateness_s: float = 0.0
    max_lateness_s: float = 0.0
    cpu_s: float = 0.0

    def add_lateness(self, late: float) -> None:
        self.lateness_s[self.samples % len(self.lateness_s)] = late
        self.samples += 1
        self.last_lateness_s = late
        self.max_lateness_s = max(self.max_lateness_s, late)

    def recent_lateness_s(self) -> np.ndarray:
        """The kept lateness figures, oldest first (a copy)."""
        ring, n = self.lateness_s, len(self.lateness_s)
        if self.samples <= n:
            return ring[: self.samples].copy()
        i = self.samples % n
        return np.concatenate((ring[i:], ring[:i]))

    def lateness_us(self) -> dict[str, float]:
        lat = self.recent_lateness_s() * 1e6
        if not lat.size:
            return {"p50": math.nan, "p99": math.nan, "max": math.nan}
        p50, p99 = np.percentile(lat, [50, 99])
        return {"p50": float(p50), "p99": float(p99), "max": float(lat.max())}


class Daemon:
    """Hardware, supervisor, valve controller and set-point sources; one tick at a time."""

    def __init__(
        self,
        cfg: Config,
        hardware: Hardware,
        *,
        pipeline: SetpointPipeline | None = None,
        on_tick: Callable[[TickRecord], None] | None = None,
        on_transition: Callable[[Transition], None] | None = None,
    ) -> None:
        self.cfg = cfg
        self.hw = hardware
        self.period = 1.0 / cfg.control.rate_hz
        self.pipeline = pipeline
        self.inputs = Inputs(ppc_unavailable=None if pipeline else "no PPC pipeline loaded")
        self.supervisor = Supervisor(cfg.safety, cfg.limits, on_transition=on_transition)
        self.controller = ValveController(cfg.control, cfg.limits)
        self.loop = LoopStats()
        self.on_tick = on_tick
        self.ticks = 0
        self.setpoints = np.full(N_CHANNELS, np.nan)
        self.target: tuple[float, float] = NO_POINT
        self.latest: TickRecord | None = None
        self.stopped = False
        self.publish_errors = 0
        self.last_publish_error = ""
        self.stages_s: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
        # NEUTRAL (the rest pose: ambient in every chamber) holds until newer set-point input.
        self.neutral_at: float | None = None
        self._ambient = np.full(N_CHANNELS, cfg.sensors.ambient_kpa)
        self._pressure_plan = TargetBuffer(width=N_CHANNELS, history=1, rest=[np.nan] * 10)
        self.targets = TargetBuffer(width=2, history=cfg.net.history_samples)
        self._taken: dict[str, Chunk | None] = {"pressure": None, "target": None}
        self._applied: Chunk | None = None

    def start(self, now: float) -> None:
        """INIT → IDLE. `open_hardware` has already written "all valves off" first."""
        self.supervisor.start(now)

    # ------------------------------------------------------------------ one tick

    def tick(self, now: float) -> TickRecord:
        """One tick at time ``now``; bus faults and pipeline errors trip, never raise."""
        clock = time.perf_counter
        t0 = clock()
        sup = self.supervisor
        reading, read_error = None, None
        try:
            reading = self.hw.read()
        except HardwareError as exc:
            read_error = str(exc)
        t1 = clock()

        self._take_commands(now)
        if self.inputs.stop is not None and not self.stopped:
            sup.trip(now, self.inputs.stop)
            self.stopped = True  # this tick shuts the valves, then the loop ends
        health = TickHealth(
            kpa=None if reading is None else reading.kpa,
            sensor_faults=() if reading is None else reading.faults,
            read_error=read_error,
            input_at=self.inputs.input_at,
            plan_until=self.inputs.plan_until(self.period),
            valves=self.hw.valves.bits,
            overrun_streak=self.loop.streak,
        )
        state = sup.supervise(now, health)
        self._update_setpoints(now, state)
        state = sup.state  # a failing pipeline trips

        if reading is None or state in (State.INIT, State.IDLE, State.SAFE):
            states = self.controller.close_all(now)
        else:
            states = self.controller.decide(now, reading.kpa, self.setpoints)
            states = list(guard_states(states, reading.kpa, self.cfg.limits))
        t2 = clock()

        write_ok = self._write(now, states)
        written_at = time.monotonic()
        t3 = clock()
        healthy = write_ok and read_error is None
        if healthy:
            sup.bus_ok()
        estimate = self._estimate(reading)  # telemetry only: after the write

        self.ticks += 1
        record = TickRecord(
            tick=self.ticks,
            t=now,
            state=sup.state,
            reason=sup.reason,
            kpa=np.full(N_CHANNELS, np.nan) if reading is None else np.array(reading.kpa),
            setpoints=self.setpoints.copy(),
            valves=self.hw.valves.bits,
            target=self.target,
            estimate=estimate,
            mocap=NO_POINT if self.inputs.mocap is None else self.inputs.mocap[0],
            mode=self.inputs.mode,
            healthy=healthy,
            sensor_fault=bool(reading is not None and reading.faults),
            bus_error=not healthy,
            input_at=self.inputs.input_at,
            applied=self._applied,
            written_at=written_at,
        )
        self.latest = record
        if self.on_tick is not None:
            try:
                self.on_tick(record)
            except Exception as exc:  # the valves are written; a failed publish only counts
                self.publish_errors += 1
                self.last_publish_error = f"{type(exc).__name__}: {exc}"
        self.stages_s = (t1 - t0, t2 - t1, t3 - t2, clock() - t3)
        return record

    def _take_commands(self, now: float) -> None:
        commands = self.inputs.commands
        while commands:
            command, _at = commands.popleft()
            was = self.supervisor.state
            self.supervisor.command(now, command)
            if command is Command.NEUTRAL:
                self.neutral_at = now
            elif command is Command.RESUME and self.supervisor.state is State.RUN:
                self.neutral_at = None
                if was is not State.RUN and self.pipeline is not None:
                    self.pipeline.reset()

    def _update_setpoints(self, now: float, state: State) -> None:
        if state is State.VENT:
            self.setpoints = self._ambient.copy()
            self.target = NO_POINT
            self._applied = None
        elif state in (State.INIT, State.IDLE, State.SAFE):
            self.setpoints = np.full(N_CHANNELS, np.nan)
            self.target = NO_POINT
            self._applied = None
        elif state is State.RUN:
            inputs = self.inputs
            if self.neutral_at is not None:
                if inputs.input_at is None or inputs.input_at <= self.neutral_at:
                    self.setpoints = self._ambient.copy()
                    self.target = NO_POINT
                    self._applied = None
                    return
                self.neutral_at = None
            if inputs.mode == "target" and self.pipeline is not None:
                self._pipeline_setpoints(now)
            else:
                self._plan_setpoints()
        # HOLD keeps the last set-points.

    def _take(self, name: str, chunk: Chunk | None, buffer: TargetBuffer) -> None:
        if chunk is not None and chunk is not self._taken[name]:
            buffer.push(self.ticks, chunk.rows, chunk.seq)
            self._taken[name] = chunk

    def _plan_setpoints(self) -> None:
        chunk = self.inputs.pressure
        self._take("pressure", chunk, self._pressure_plan)
        self.setpoints = clamp_setpoints(self._pressure_plan.advance(self.ticks), self.cfg.limits)
        self.target = NO_POINT
        self._applied = chunk

    def _pipeline_setpoints(self, now: float) -> None:
        assert self.pipeline is not None
        self._take("target", self.inputs.targets, self.targets)
        target = self.targets.advance(self.ticks).copy()
        n = self.pipeline.lookahead
        ahead = self.targets.lookahead(n)[-1] if n else target
        try:
            out = self.pipeline.step(self.ticks, target, ahead)
        except Exception as exc:  # a model failure must shut the valves, not end the loop
            self.supervisor.trip(now, f"ppc pipeline failed: {type(exc).__name__}: {exc}")
            return
        self.setpoints = clamp_setpoints(out.p_cp, self.cfg.limits)
        self.target = (float(target[0]), float(target[1]))
        self._applied = None

    def _estimate(self, reading: Any) -> tuple[float, float]:
        if self.pipeline is None or reading is None:
            return NO_POINT
        try:
            y, z = self.pipeline.estimate(reading.kpa)
        except Exception:  # only telemetry depends on it
            return NO_POINT
        return (float(y), float(z))

    def _write(self, now: float, states: list) -> bool:
        """Write the valve states; an expander whose word did not change gets it again, so a
        dead expander shows within a tick and a corrupted latch is restored."""
        bank = self.hw.valves
        try:
            bank.write(states, refresh=True)
            return True
        except HardwareError as exc:
            self.supervisor.bus_error(now, str(exc))
            if self.supervisor.state is State.SAFE:
                with contextlib.suppress(HardwareError):
                    bank.all_off()
            return False


class LockStep:
    """Daemon tick and twin step in lock-step on a virtual clock, as fast as possible.

    ``step(dt)`` advances whatever sits behind the mock buses (the twin) by ``dt`` seconds;
    it runs after each tick, so the next tick reads the chambers one period later.
    """

    def __init__(
        self, daemon: Daemon, step: Callable[[float], Any] | None = None, t0: float = 0.0
    ) -> None:
        self.daemon = daemon
        self.step = step
        self.now = t0
        if daemon.supervisor.state is State.INIT:
            daemon.start(t0)

    def tick(self) -> TickRecord:
        record = self.daemon.tick(self.now)
        if self.step is not None:
            self.step(self.daemon.period)
        self.now += self.daemon.period
        return record

    def run(
        self,
        seconds: float | None = None,
        ticks: int | None = None,
        until: Callable[[TickRecord], bool] | None = None,
    ) -> list[TickRecord]:
        """Run ``ticks`` ticks (or ``seconds`` worth), stopping early when ``until`` holds."""
        n = ticks if ticks is not None else round((seconds or 0.0) / self.daemon.period)
        records = []
        for _ in range(n):
            record = self.tick()
            records.append(record)
            if until is not None and until(record):
                break
        return records


class DeadlineLoop:
    """Runs `Daemon.tick` on absolute monotonic deadlines in its own thread.

    Sleeps until ``spin_s`` before each deadline, then spins: the kernel's sleep wakes tens to
    hundreds of µs late, the spin makes the start exact. A tick that ends past the next
    deadline is an overrun: the deadlines it made impossible are skipped and counted, and the
    streak feeds the supervisor. The collector is off; its youngest generation runs in the
    slack after a tick, older ones every few hundred ticks, never inside a tick.
    """

    def __init__(
        self,
        daemon: Daemon,
        spin_s: float = SPIN_S,
        on_overrun: Callable[[int, float, float, tuple[float, ...]], None] | None = None,
        on_exit: Callable[[], None] | None = None,
    ) -> None:
        self.daemon = daemon
        self.spin_s = spin_s
        self.on_overrun = on_overrun
        self.on_exit = on_exit
        self.done = threading.Event()
        self.error: BaseException | None = None
        self.sched = "other"
        self.thread = threading.Thread(target=self._run, name="tick", daemon=True)

    def start(self) -> None:
        self.thread.start()

    def join(self, timeout: float | None = None) -> None:
        self.thread.join(timeout)

    def _realtime(self, priority: int) -> None:
        """SCHED_FIFO for this thread only (Linux schedules threads, pid 0 = the caller)."""
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            self.sched = f"fifo:{priority}"
        except (OSError, AttributeError) as exc:
            self.sched = "other"
            log.warning("tick.realtime_refused", priority=priority, error=str(exc))

    def _run(self) -> None:
        daemon, stats = self.daemon, self.daemon.loop
        if daemon.cfg.control.realtime_priority:
            self._realtime(daemon.cfg.control.realtime_priority)
        period = daemon.period
        clock, sleep = time.monotonic, time.sleep
        gc.disable()
        cpu0 = time.thread_time()
        deadline = clock() + period
        daemon.start(deadline - period)
        try:
            while not daemon.stopped:
                wake = deadline - self.spin_s
                t = clock()
                if wake > t:
                    sleep(wake - t)
                while clock() < deadline:
                    pass
                stats.add_lateness(clock() - deadline)
                daemon.tick(deadline)
                deadline += period
                end = clock()
                if end > deadline:
                    over = end - deadline
                    missed = int(over // period) + 1
                    stats.overruns += 1
                    stats.skipped += missed
                    stats.streak += 1
                    deadline += missed * period
                    if self.on_overrun is not None:
                        self.on_overrun(missed, over, stats.last_lateness_s, daemon.stages_s)
                else:
                    stats.streak = 0
                    self._collect(deadline - end, daemon.ticks)
                stats.cpu_s = time.thread_time() - cpu0
        except BaseException as exc:  # a bug in the tick: shut the valves, then report it
            self.error = exc
            with contextlib.suppress(HardwareError):
                daemon.hw.valves.all_off()
        finally:
            gc.enable()
            self.done.set()
            if self.on_exit is not None:
                self.on_exit()

    def _collect(self, slack_s: float, ticks: int) -> None:
        if slack_s < 4 * self.spin_s:
            return
        if ticks % 500 == 0:
            gc.collect(1)
        elif gc.get_count()[0] > 700:
            gc.collect(0)


# ------------------------------------------------------------------------ the asyncio side


def route(inputs: Inputs, torso: TorsoCompensation, msg: Message, now: float) -> None:
    """An accepted datagram into the slots (runs on the asyncio thread; the gate has checked
    values and limits already)."""
    body = msg.body
    if msg.kind is Kind.PRESSURE:
        inputs.put_pressure(np.asarray(body), now, msg.seq, msg.stamp_us)
    elif msg.kind is Kind.TARGET:
        inputs.put_targets(np.asarray(body), now, msg.seq, msg.stamp_us)
    elif msg.kind is Kind.TORSO:
        if inputs.ppc_unavailable is not None:
            inputs.refused["no-ppc"] += 1
        else:
            inputs.put_targets(torso.targets(np.asarray(body)), now, msg.seq, msg.stamp_us)
    elif msg.kind is Kind.COMMAND:
        inputs.put_command(body, now)  # type: ignore[arg-type]
    elif msg.kind is Kind.MOCAP:
        for y, z in np.asarray(body):
            inputs.put_mocap((y, z), now)


class Runtime:
    """asyncio side of a running daemon: network, telemetry, recorder, signals, systemd."""

    def __init__(
        self,
        cfg: Config,
        hardware: Hardware,
        *,
        pipeline: SetpointPipeline | None = None,
        ppc_unavailable: str | None = None,
        recorder: Recorder | None = None,
        notifier: Notifier | None = None,
    ) -> None:
        from tailctl.net.server import NetServer

        self.cfg = cfg
        self.daemon = Daemon(
            cfg,
            hardware,
            pipeline=pipeline,
            on_tick=self._on_tick,
            on_transition=self._on_transition,
        )
        if pipeline is None and ppc_unavailable:
            self.daemon.inputs.ppc_unavailable = ppc_unavailable
        self.recorder = recorder
        self.notifier = notifier or Notifier()
        self.torso = TorsoCompensation(cfg.mount, cfg.net.workspace_radius_mm)
        self.server = NetServer(cfg, on_message=self._on_message, status=self.status)
        self.publisher: TelemetryPublisher | None = None
        self.loop_thread = DeadlineLoop(
            self.daemon, on_overrun=self._on_overrun, on_exit=self._on_loop_exit
        )
        self._done: asyncio.Event | None = None
        self._aio: asyncio.AbstractEventLoop | None = None
        self.exit_reason = ""

    # ---- tick thread callbacks (cheap, non-blocking)

    def _on_tick(self, record: TickRecord) -> None:
        daemon = self.daemon
        if self.recorder is not None:
            queue = daemon.inputs.mocap_queue
            while queue:
                at, yz = queue.popleft()
                self.recorder.mocap_row(at, yz)
            self.recorder.tick_row(
                record.t,
                record.tick,
                record.kpa,
                record.setpoints,
                record.valves,
                record.target,
                int(record.state),
                record.mocap,
            )
        if self.publisher is not None:
            self.publisher.publish(self.telemetry(record))
        if record.healthy:
            self.notifier.healthy_tick(record.t)

    def telemetry(self, record: TickRecord) -> Telemetry:
        loop = self.daemon.loop
        stale = record.state is State.HOLD and record.reason.startswith("targets stale")
        return Telemetry(
            tick=record.tick,
            state=int(record.state),
            flags=telemetry_flags(
                stale, record.sensor_fault, record.bus_error, record.mode == "target"
            ),
            target_age_ms=age_ms(record.t, record.input_at),
            valve_bits=record.valves,
            measured_kpa=record.kpa,
            setpoint_kpa=record.setpoints,
            target=record.target,
            estimate=record.estimate,
            lateness_us=loop.last_lateness_s * 1e6,
            overruns=loop.skipped,
            net_drops=self.server.gate.total_dropped,
            reason=record.reason,
        )

    def _on_transition(self, tr: Transition) -> None:
        log.info("state", old=tr.old.name, new=tr.new.name, reason=tr.reason, t=round(tr.t, 4))
        self.notifier.status(f"{tr.new.name}: {tr.reason}")

    def _on_overrun(
        self, missed: int, over_s: float, late_s: float, stages: tuple[float, ...]
    ) -> None:
        """What the tick was doing when it ran late (the stages' wall times)."""
        read, decide, write, publish = (round(s * 1e6) for s in stages)
        log.warning(
            "tick.overrun",
            skipped=missed,
            over_us=round(over_s * 1e6),
            started_late_us=round(late_s * 1e6),
            read_us=read,
            supervise_decide_us=decide,
            write_us=write,
            publish_us=publish,
        )

    def _on_loop_exit(self) -> None:
        if self._aio is not None and self._done is not None:
            self._aio.call_soon_threadsafe(self._done.set)

    # ---- asyncio thread

    def _on_message(self, msg: Message, source: tuple[str, int], now: float) -> None:
        route(self.daemon.inputs, self.torso, msg, now)

    def status(self) -> dict[str, Any]:
        """Counters for STATUS replies and `tailctl status` (kept small: one datagram)."""
        d = self.daemon
        latest = d.latest
        lat = d.loop.lateness_us()
        out: dict[str, Any] = {
            "state": d.supervisor.state.name,
            "reason": d.supervisor.reason,
            "mode": d.inputs.mode,
            "ticks": d.ticks,
            "rate_hz": self.cfg.control.rate_hz,
            "overruns": d.loop.overruns,
            "skipped": d.loop.skipped,
            "lateness_us": {k: round(v, 1) for k, v in lat.items()},
            "valve_switches": d.controller.switches.tolist(),
            "refused": dict(d.inputs.refused),
            "ppc": d.inputs.ppc_unavailable or "ready",
            "trips": d.supervisor.trips,
            "gaps": {
                "bridged": d.supervisor.gaps_bridged,
                "longest_ms": round(d.supervisor.longest_gap_s * 1000, 1),
            },
            "publish_errors": d.publish_errors,
            "sched": self.loop_thread.sched,
            "transitions": [
                {"t": round(tr.t, 3), "to": tr.new.name, "reason": tr.reason[:80]}
                for tr in list(d.supervisor.transitions)[-4:]
            ],
        }
        if latest is not None:
            out["kpa"] = [round(float(v), 2) for v in latest.kpa]
            out["valves"] = latest.valves
        if self.publisher is not None:
            out["telemetry"] = {"sent": self.publisher.sent, "dropped": self.publisher.dropped}
        if self.recorder is not None:
            out["recorder"] = {
                "path": str(self.recorder.path),
                "chunks": self.recorder.chunks_written,
                "error": None if self.recorder.error is None else str(self.recorder.error),
            }
        return out

    async def run(self) -> int:
        """Serve until SIGTERM/SIGINT (exit 0) or a failed tick loop (exit 1)."""
        self._aio = asyncio.get_running_loop()
        self._done = asyncio.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            self._aio.add_signal_handler(sig, self.daemon.inputs.request_stop, sig.name)
        try:
            await self.server.start()
        except OSError as exc:
            net = self.cfg.net
            raise ConfigError(
                "net.port", f"cannot listen on {net.bind}:{net.port}: {exc.strerror or exc}"
            ) from exc
        self.publisher = TelemetryPublisher(
            self.cfg.net.telemetry, self.server.key, extra=self.server.subscribers
        )
        log.info(
            "daemon.start",
            rate_hz=self.cfg.control.rate_hz,
            backend=self.cfg.hardware.backend,
            ppc=self.daemon.inputs.ppc_unavailable or "ready",
            recording=None if self.recorder is None else str(self.recorder.path),
        )
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        gc.collect()
        gc.freeze()
        self.loop_thread.start()
        try:
            await self._done.wait()
        finally:
            for sig in (signal.SIGTERM, signal.SIGINT):
                self._aio.remove_signal_handler(sig)
            self.loop_thread.join()
            self.server.close()
            self.publisher.close()
            gc.unfreeze()
        error = self.loop_thread.error
        if error is not None:
            log.error("daemon.failed", error=f"{type(error).__name__}: {error}")
            self.notifier.stopping(f"tick loop failed: {error}")
            return 1
        self.exit_reason = self.daemon.supervisor.reason
        self.notifier.stopping(self.exit_reason)
        log.info(
            "daemon.stop",
            reason=self.exit_reason,
            ticks=self.daemon.ticks,
            valves=self.daemon.hw.valves.bits,
        )
        return 0


def recording_header(cfg: Config) -> dict[str, Any]:
    return {
        "config": to_dict(cfg),
        "states": {s.name: int(s) for s in State},
        "rate_hz": cfg.control.rate_hz,
    }
