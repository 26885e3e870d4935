"""The safety supervisor: one latched state machine over the daemon's states (DESIGN §6).

``INIT → IDLE → RUN ⇄ HOLD → SAFE``, plus VENT. Every fault funnels into one idempotent
`Supervisor.trip` that never blocks and never raises: the first reason is kept, later trips
while already SAFE only count. Only an explicit COMMAND ``resume`` leaves SAFE (or IDLE, HOLD,
VENT) for RUN. Each transition carries its reason, goes to the ``on_transition`` callback (the
daemon logs it off the tick thread) and is kept in ``transitions`` for telemetry.

Stale input is judged by the plan, not by the age of the newest datagram: a chunk of n rows
covers n ticks, so lost datagrams are bridged by what is buffered, and RUN → HOLD comes
``safety.stale_hold_ms`` after the newest chunk's last row was due (for one-row input, that
long after it arrived). ``gaps_bridged`` counts input gaps longer than that margin that the
plan covered; ``longest_gap_s`` is the longest of them.

The supervisor owns no clock and no I/O: every call gets ``now`` (monotonic seconds), so the
same code runs in real time and in a lock-step simulation.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from tailctl.config import LimitsConfig, SafetyConfig
from tailctl.control.plausibility import ValveResponseCheck
from tailctl.net.protocol import Command  # the COMMAND payload codes of DESIGN §4

__all__ = ["Command", "State", "Supervisor", "TickHealth", "Transition"]


class State(IntEnum):
    INIT = 0  # nothing written yet
    IDLE = 1  # valves off, set-points buffered, waiting for resume
    RUN = 2  # following the set-point source
    HOLD = 3  # keeping the last set-points (stale input or COMMAND hold)
    SAFE = 4  # every valve shut, latched until resume
    VENT = 5  # every chamber regulated to ambient, latched until resume


@dataclass(frozen=True)
class Transition:
    t: float
    old: State
    new: State
    reason: str


@dataclass(frozen=True)
class TickHealth:
    """What one tick observed, for `Supervisor.supervise`."""

    kpa: np.ndarray | None  # None: the read failed this tick
    sensor_faults: tuple[str, ...] = ()
    read_error: str | None = None
    input_at: float | None = None  # arrival of the newest accepted set-point source sample
    plan_until: float | None = None  # when that input's last row is due (None: = input_at)
    valves: int = 0  # valve bits written last tick (bit k inflate k, bit 10 + k deflate k)
    overrun_streak: int = 0


class Supervisor:
    def __init__(
        self,
        safety: SafetyConfig,
        limits: LimitsConfig,
        on_transition: Callable[[Transition], None] | None = None,
    ) -> None:
        self.cfg = safety
        self.limits = limits
        self.state = State.INIT
        self.reason = "not started"
        self.since = 0.0
        self.transitions: deque[Transition] = deque(maxlen=64)
        self.trips = 0
        self._on_transition = on_transition
        self._stale_hold = False  # the current HOLD came from stale input, not a command
        self._bus_errors = 0
        self._bus_error_at: float | None = None
        self._fresh_from = 0.0  # input older than this does not count as fresh
        self._response = ValveResponseCheck(safety)
        self._last_input: float | None = None
        self.gaps_bridged = 0
        self.longest_gap_s = 0.0

    # ------------------------------------------------------------------ transitions

    def _enter(self, now: float, new: State, reason: str) -> None:
        old = self.state
        self.state, self.reason, self.since = new, reason, now
        transition = Transition(now, old, new, reason)
        self.transitions.append(transition)
        if self._on_transition is not None:
            self._on_transition(transition)

    def start(self, now: float) -> None:
        """INIT → IDLE, once the first all-off write has gone out."""
        if self.state is State.INIT:
            self._enter(now, State.IDLE, "started: valves off, waiting for resume")

    def trip(self, now: float, reason: str) -> None:
        """Enter SAFE (every valve shut). Idempotent: already SAFE keeps its first reason."""
        self.trips += 1
        if self.state is not State.SAFE:
            self._stale_hold = False
            self._enter(now, State.SAFE, reason)

    def command(self, now: float, command: Command) -> None:
        if command is Command.SAFE:
            self.trip(now, "COMMAND safe")
        elif command is Command.RESUME:
            if self.state in (State.IDLE, State.HOLD, State.SAFE, State.VENT):
                self._stale_hold = False
                self._fresh_from = now
                self._bus_errors = 0
                self._enter(now, State.RUN, f"COMMAND resume from {self.state.name}")
        elif command is Command.HOLD:
            if self.state is State.RUN or (self.state is State.HOLD and self._stale_hold):
                self._stale_hold = False
                self._enter(now, State.HOLD, "COMMAND hold")
        elif command is Command.VENT and self.state not in (State.INIT, State.VENT):
            self._stale_hold = False
            self._enter(now, State.VENT, "COMMAND vent")
        # NEUTRAL changes the set-point source, not the state: the daemon handles it.

    # ------------------------------------------------------------------ per tick

    def bus_error(self, now: float, message: str) -> None:
        """A bus transfer failed past the driver's retries; failing on ``bus_error_ticks``
        consecutive ticks trips (several failures within one tick count once)."""
        if self._bus_error_at == now:
            return
        self._bus_error_at = now
        self._bus_errors += 1
        if self._bus_errors >= self.cfg.bus_error_ticks:
            self.trip(now, f"bus error on {self._bus_errors} consecutive ticks: {message}")

    def bus_ok(self) -> None:
        self._bus_errors = 0

    def supervise(self, now: float, health: TickHealth) -> State:
        """Check one tick's readings and input age; returns the state to act on."""
        if health.read_error is not None:
            self.bus_error(now, health.read_error)
        elif health.kpa is not None:
            over = np.flatnonzero(health.kpa > self.limits.max_kpa)
            if over.size:
                k = int(over[0])
                self.trip(
                    now,
                    f"over-pressure: channel {k} at {health.kpa[k]:.1f} kPa "
                    f"> limit {self.limits.max_kpa:g} kPa",
                )
            faults = health.sensor_faults + self._response.check(now, health.kpa, health.valves)
            if faults:
                self.trip(now, "sensor fault: " + "; ".join(faults))
        if health.overrun_streak >= self.cfg.overrun_streak:
            self.trip(now, f"tick overrun streak: {health.overrun_streak} deadlines missed")
        self._check_staleness(now, health.input_at, health.plan_until)
        return self.state

    def _check_staleness(self, now: float, input_at: float | None, until: float | None) -> None:
        # Input from before the resume does not count, however long its plan.
        seen, end = self._fresh_from, self._fresh_from
        if input_at is not None and input_at >= self._fresh_from:
            if input_at != self._last_input:
                self._count_gap(input_at)
            seen, end = input_at, input_at if until is None else until
        starved = now - end  # time past the last planned row
        if self.state is State.RUN and starved > self.cfg.stale_hold_ms / 1000.0:
            self._stale_hold = True
            self._enter(
                now,
                State.HOLD,
                f"targets stale: {starved * 1000:.0f} ms past the plan's last row, "
                f"none for {(now - seen) * 1000:.0f} ms",
            )
        elif self.state is State.HOLD and self._stale_hold:
            if input_at is not None and input_at > self.since:
                self._stale_hold = False
                self._enter(now, State.RUN, "targets fresh again")
            elif now - self.since > self.cfg.stale_safe_s:
                self.trip(now, f"targets stale: none for {now - seen:.2f} s")

    def _count_gap(self, input_at: float) -> None:
        """A new input in RUN after a gap the old age rule would have held on: bridged."""
        last, self._last_input = self._last_input, input_at
        if self.state is not State.RUN or last is None or last < self._fresh_from:
            return
        gap = input_at - last
        if gap > self.cfg.stale_hold_ms / 1000.0:
            self.gaps_bridged += 1
            self.longest_gap_s = max(self.longest_gap_s, gap)
