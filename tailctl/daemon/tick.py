"""One tick of the daemon as a function of time: read pressures → supervise → set-points →
valve decisions → valve write → publish. No clock, no sleeping: the deadline loop and the
lock-step driver call it."""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from tailctl.config import N_CHANNELS, Config
from tailctl.control.safety import Command, State, Supervisor, TickHealth, Transition
from tailctl.control.targets import TargetBuffer
from tailctl.control.valves import ValveController, clamp_setpoints
from tailctl.daemon.inputs import Chunk, Inputs, SetpointPipeline
from tailctl.daemon.loop import LoopStats
from tailctl.hal.bus import HardwareError
from tailctl.hal.rig import Hardware
from tailctl.hal.valves import guard_states

NO_POINT = (math.nan, math.nan)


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
    feedback: str  # what corrected the PPC's aims this tick: off | estimate | mocap
    healthy: bool  # read and write both went through
    sensor_fault: bool
    bus_error: bool
    input_at: float | None  # arrival of the newest set-point input
    applied: Chunk | None  # the PRESSURE chunk the set-points came from
    written_at: float  # time.monotonic() right after the valve write (for latency figures)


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
        self._mocap_used: float | None = None  # arrival of the last frame handed to feedback
        self._mocap_latency_s = cfg.ppc.mocap_latency_ms / 1000.0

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
        estimate = self._estimate(reading, now)  # after the write: it never delays it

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
            feedback=self._feedback_source(),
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

    def _estimate(self, reading: Any, now: float) -> tuple[float, float]:
        """The FK end-point estimate, handed with any new mocap frame to the feedback."""
        if self.pipeline is None or reading is None:
            return NO_POINT
        try:
            estimate = self.pipeline.estimate(reading.kpa)
            if self.inputs.mode == "target" and self.supervisor.state is State.RUN:
                self.pipeline.observe(self.ticks, estimate, self._new_mocap(now))
        except Exception:  # the set-points of this tick are written; the next aims go on
            return NO_POINT
        return (float(estimate[0]), float(estimate[1]))

    def _feedback_source(self) -> str:
        if self.pipeline is None or self.inputs.mode != "target":
            return "off"
        return self.pipeline.feedback_source

    def _new_mocap(self, now: float) -> tuple[np.ndarray, int] | None:
        """The newest mocap frame if it arrived since the last tick, with its capture tick."""
        slot = self.inputs.mocap
        if slot is None or slot[1] == self._mocap_used:
            return None
        (yz, arrival) = slot
        self._mocap_used = arrival
        ago = round((now - arrival + self._mocap_latency_s) / self.period)
        return np.asarray(yz, dtype=np.float64), self.ticks - max(ago, 0)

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
