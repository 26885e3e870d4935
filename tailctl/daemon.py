"""The control daemon: one tick as a function of time, and the deadline loop that runs it.

Two layers, on purpose:

* `Daemon.tick(now)` runs exactly one tick in the fixed order — read pressures → supervise →
  set-points → valve decisions → valve write → publish — for the time ``now`` (monotonic
  seconds). It owns no clock and never sleeps, so a lock-step driver can run the daemon and
  the twin as fast as the CPU allows (`LockStep`; data generation, closed-loop evaluation).
* `DeadlineLoop` calls the tick on absolute ``time.monotonic()`` deadlines from a dedicated
  thread: sleep to just before the deadline, spin the rest, skip (and count) deadlines that an
  overrun made impossible, never burst. The asyncio side (`tailctl.runtime`) owns networking,
  telemetry, signals and lifecycle and reaches the tick only through `Inputs`, whose slots
  hold the latest value, so the tick never waits for them.

Lock-step use::

    buses = mock_buses(cfg); twin = TailTwin(cfg, buses)           # the twin on the mock chips
    daemon = Daemon(cfg, open_hardware(cfg, buses))
    steps = LockStep(daemon, twin.step)                            # step(dt) advances the twin
    daemon.inputs.put_command(Command.RESUME, steps.now)
    daemon.inputs.put_pressure(np.full(10, 120.0), steps.now)
    steps.run(seconds=2.0)                                         # 100 ticks, no sleeping

Set-points come from the source the newest input selected: PRESSURE datagrams (kind 5) set
them directly; TARGET/TORSO input needs a `SetpointPipeline` (the PPC, `tailctl.ppc`), and
without one the daemon refuses it with the reason ``no-ppc`` and keeps its current mode.
"""

from __future__ import annotations

import contextlib
import gc
import math
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from tailctl.config import N_CHANNELS, Config
from tailctl.control.safety import Command, State, Supervisor, TickHealth, Transition
from tailctl.control.valves import ValveController, clamp_setpoints
from tailctl.hal.bus import HardwareError
from tailctl.hal.rig import Hardware
from tailctl.hal.valves import guard_states

NO_TARGET = (math.nan, math.nan)


class SetpointPipeline(Protocol):
    """Where the PPC plugs in: set-points for this tick from the buffered targets.

    ``targets`` is the daemon's target buffer (`Inputs.targets`); ``kpa`` the measured
    pressures of this tick. Returns kPa[10] (the daemon clamps them into the limits) and the
    target it is aiming at now, (y, z) mm. ``reset()`` is called when RUN is entered, so
    streaming state does not carry over a pause.
    """

    def setpoints(
        self, now: float, targets: Any, kpa: np.ndarray
    ) -> tuple[np.ndarray, tuple[float, float]]: ...

    def reset(self) -> None: ...


@dataclass
class Inputs:
    """Latest-value slots between the asyncio side (writers) and the tick (reader).

    Each slot is replaced by one attribute assignment of an immutable value, so the tick
    sees either the old or the new sample and never a half-written one. Commands queue
    (none may be lost); everything else keeps only the newest value.
    """

    targets: Any = None
    pressure: tuple[np.ndarray, float, int] | None = None  # kPa[10], arrival, sender stamp_us
    mocap: tuple[tuple[float, float], float] | None = None  # (y, z), arrival
    mode: str = "pressure"
    input_at: float | None = None
    commands: deque[tuple[Command, float]] = field(default_factory=deque)
    stop: tuple[str, float] | None = None
    refused: Counter[str] = field(default_factory=Counter)
    pipeline_ready: bool = False
    mocap_log: deque[tuple[float, tuple[float, float]]] = field(
        default_factory=lambda: deque(maxlen=4096)
    )

    def put_pressure(self, kpa: np.ndarray, now: float, stamp_us: int = 0) -> None:
        values = np.array(kpa, dtype=float)
        values.setflags(write=False)
        self.pressure = (values, now, stamp_us)
        self.mode = "pressure"
        self.input_at = now

    def put_targets(self, now: float) -> bool:
        """A TARGET/TORSO sample went into ``targets``; False (and counted) without a PPC."""
        if not self.pipeline_ready:
            self.refused["no-ppc"] += 1
            return False
        self.mode = "target"
        self.input_at = now
        return True

    def put_command(self, command: Command, now: float) -> None:
        self.commands.append((Command(command), now))

    def put_mocap(self, yz: tuple[float, float], now: float) -> None:
        sample = (float(yz[0]), float(yz[1]))
        self.mocap = (sample, now)
        self.mocap_log.append((now, sample))

    def request_stop(self, reason: str, now: float) -> None:
        """SIGTERM/SIGINT: the next tick trips SAFE with this reason and the loop ends."""
        if self.stop is None:
            self.stop = (reason, now)


@dataclass(frozen=True)
class TickRecord:
    """What one tick measured and did; the latest one is what telemetry publishes."""

    tick: int
    t: float
    state: State
    reason: str
    kpa: np.ndarray
    setpoints: np.ndarray
    valves: int
    target: tuple[float, float]
    mocap: tuple[float, float]
    healthy: bool
    input_stamp_us: int  # sender stamp of the PRESSURE sample in force (0: none)
    input_at: float  # its arrival (NaN: none)


@dataclass
class LoopStats:
    """Deadline-loop figures, written by the loop thread, read by telemetry and benchmarks."""

    overruns: int = 0
    skipped: int = 0
    streak: int = 0
    lateness_s: deque[float] = field(default_factory=lambda: deque(maxlen=100_000))
    max_lateness_s: float = 0.0
    tick_cpu_s: float = 0.0


class Daemon:
    """Wires hardware, supervisor, valve controller and publishers; one tick at a time."""

    def __init__(
        self,
        cfg: Config,
        hardware: Hardware,
        *,
        pipeline: SetpointPipeline | None = None,
        on_tick: Callable[[TickRecord], None] | None = None,
        on_transition: Callable[[Transition], None] | None = None,
        targets: Any = None,
    ) -> None:
        self.cfg = cfg
        self.hw = hardware
        self.period = 1.0 / cfg.control.rate_hz
        self.pipeline = pipeline
        self.inputs = Inputs(targets=targets, pipeline_ready=pipeline is not None)
        self.supervisor = Supervisor(cfg.safety, cfg.limits, on_transition=on_transition)
        self.controller = ValveController(cfg.control, cfg.limits)
        self.loop = LoopStats()
        self.on_tick = on_tick
        self.setpoints = np.full(N_CHANNELS, np.nan)
        self.target: tuple[float, float] = NO_TARGET
        # NEUTRAL (the rest pose: ambient in every chamber) holds until newer set-point input.
        self.neutral_at: float | None = None
        self.ticks = 0
        self.latest: TickRecord | None = None
        self.stopped = False
        self._ambient = np.full(N_CHANNELS, cfg.sensors.ambient_kpa)
        bank = hardware.valves
        self._expanders = list({id(c): c for c in (bank.inflate, bank.deflate)}.values())
        self._pressure_in_force: tuple[np.ndarray, float, int] | None = None

    def start(self, now: float) -> None:
        """INIT → IDLE. `open_hardware` has already written "all valves off" first."""
        self.supervisor.start(now)

    # ------------------------------------------------------------------ one tick

    def tick(self, now: float) -> TickRecord:
        """One tick at time ``now``; never raises on bus faults (they trip the supervisor)."""
        sup = self.supervisor
        reading, read_error = None, None
        try:
            reading = self.hw.read()
        except HardwareError as exc:
            read_error = str(exc)

        self._take_commands(now)
        health = TickHealth(
            kpa=None if reading is None else reading.kpa,
            sensor_faults=() if reading is None else reading.faults,
            read_error=read_error,
            input_at=self.inputs.input_at,
            overrun_streak=self.loop.streak,
        )
        state = sup.supervise(now, health)

        self._update_setpoints(now, state, reading)
        state = sup.state  # a failing pipeline may have tripped

        if reading is None or state in (State.INIT, State.IDLE, State.SAFE):
            states = self.controller.close_all(now)
        else:
            states = self.controller.decide(now, reading.kpa, self.setpoints)
            states = list(guard_states(states, reading.kpa, self.cfg.limits))

        write_ok = self._write(now, states)
        if write_ok and read_error is None:
            sup.bus_ok()
        if self.inputs.stop is not None and not self.stopped:
            reason, _ = self.inputs.stop
            sup.trip(now, reason)
            self._write(now, self.controller.close_all(now))
            self.stopped = True

        self.ticks += 1
        record = self._record(now, reading, write_ok and read_error is None)
        self.latest = record
        if self.on_tick is not None:
            self.on_tick(record)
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

    def _update_setpoints(self, now: float, state: State, reading: Any) -> None:
        if state is State.VENT:
            self.setpoints = self._ambient.copy()
            self.target = NO_TARGET
        elif state is State.RUN:
            inputs = self.inputs
            pressure = inputs.pressure
            if self.neutral_at is not None:
                if inputs.input_at is None or inputs.input_at <= self.neutral_at:
                    self.setpoints = self._ambient.copy()
                    self.target = NO_TARGET
                    return
                self.neutral_at = None
            if inputs.mode == "target" and self.pipeline is not None:
                if reading is not None:
                    self._pipeline_setpoints(now, reading.kpa)
            elif pressure is not None:
                self.setpoints = clamp_setpoints(pressure[0], self.cfg.limits)
                self.target = NO_TARGET
                self._pressure_in_force = pressure
        elif state in (State.INIT, State.IDLE, State.SAFE):
            self.setpoints = np.full(N_CHANNELS, np.nan)
        # HOLD keeps the last set-points.

    def _pipeline_setpoints(self, now: float, kpa: np.ndarray) -> None:
        assert self.pipeline is not None
        try:
            sp, target = self.pipeline.setpoints(now, self.inputs.targets, kpa)
        except Exception as exc:  # a model failure must shut the valves, not kill the loop
            self.supervisor.trip(now, f"ppc pipeline failed: {type(exc).__name__}: {exc}")
            return
        self.setpoints = clamp_setpoints(sp, self.cfg.limits)
        self.target = (float(target[0]), float(target[1]))
        self._pressure_in_force = None

    def _write(self, now: float, states: list) -> bool:
        """Write the valve states; an expander whose word did not change gets it again, so a
        dead expander shows within a tick and a corrupted latch is restored."""
        bank = self.hw.valves
        try:
            before = [chip.shadow for chip in self._expanders]
            bank.write(states)
            for chip, word in zip(self._expanders, before, strict=True):
                if chip.shadow == word:
                    chip.write_word(word)
            return True
        except HardwareError as exc:
            self.supervisor.bus_error(now, str(exc))
            if self.supervisor.state is State.SAFE:
                with contextlib.suppress(HardwareError):
                    bank.all_off()
            return False

    def _record(self, now: float, reading: Any, healthy: bool) -> TickRecord:
        kpa = np.full(N_CHANNELS, np.nan) if reading is None else np.array(reading.kpa)
        mocap = self.inputs.mocap
        applied = self._pressure_in_force
        return TickRecord(
            tick=self.ticks,
            t=now,
            state=self.supervisor.state,
            reason=self.supervisor.reason,
            kpa=kpa,
            setpoints=self.setpoints.copy(),
            valves=self.hw.valves.bits,
            target=self.target,
            mocap=NO_TARGET if mocap is None else mocap[0],
            healthy=healthy,
            input_stamp_us=0 if applied is None else applied[2],
            input_at=math.nan if applied is None else applied[1],
        )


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

    Sleeps until ``spin_s`` before each deadline, then spins: the kernel's sleep wake-up is
    late by tens to hundreds of µs, the spin makes the start exact. A tick that ends past the
    next deadline is an overrun: the deadlines it made impossible are skipped and counted,
    and the streak feeds the supervisor. The garbage collector is disabled and run (youngest
    generation only) in the slack after a tick, so a collection never lands inside one.
    """

    def __init__(self, daemon: Daemon, spin_s: float = 300e-6) -> None:
        self.daemon = daemon
        self.spin_s = spin_s
        self.done = threading.Event()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, name="tick", daemon=True)

    def start(self) -> None:
        self.thread.start()

    def join(self, timeout: float | None = None) -> None:
        self.thread.join(timeout)

    def _run(self) -> None:
        daemon, stats = self.daemon, self.daemon.loop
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
                late = clock() - deadline
                stats.lateness_s.append(late)
                stats.max_lateness_s = max(stats.max_lateness_s, late)
                daemon.tick(deadline)
                deadline += period
                end = clock()
                if end > deadline:
                    missed = int((end - deadline) // period) + 1
                    stats.overruns += 1
                    stats.skipped += missed
                    stats.streak += 1
                    deadline += missed * period
                else:
                    stats.streak = 0
                    if gc.get_count()[0] > 700 and deadline - end > 4 * self.spin_s:
                        gc.collect(0)
                stats.tick_cpu_s = time.thread_time() - cpu0
        except BaseException as exc:  # a bug in the tick: shut the valves, then report it
            self.error = exc
            with contextlib.suppress(HardwareError):
                daemon.hw.valves.all_off()
        finally:
            self.done.set()
