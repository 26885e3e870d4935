"""What the asyncio side hands the tick: latest-value slots for set-point and target chunks,
queued commands and mocap samples, and the routing of accepted datagrams into them."""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from tailctl.config import N_CHANNELS
from tailctl.control.safety import Command
from tailctl.control.torso import TorsoCompensation
from tailctl.net.protocol import Kind, Message

MAX_QUEUED_COMMANDS = 256


class SetpointPipeline(Protocol):
    """Where the PPC plugs in (`tailctl.ppc.Pipeline` satisfies it).

    ``step(tick, target, ahead)`` returns an object whose ``p_cp`` are the set-points kPa[10]
    for ``tick`` (the daemon clamps them again); ``ahead`` is the target ``lookahead`` ticks
    on. ``reset()`` runs when RUN is entered, so streaming state does not span a pause.
    ``estimate(kpa)`` is the FK end-point estimate (y, z) mm from measured pressures;
    ``observe(tick, estimate, mocap)`` hands the task-space feedback the tip of that tick and a
    new mocap frame as ``(yz, capture tick)``; ``feedback_source`` says which one is in effect.
    """

    @property
    def lookahead(self) -> int: ...

    def step(self, tick: int, target: np.ndarray, ahead: np.ndarray) -> Any: ...

    def reset(self) -> None: ...

    def estimate(self, measured_kpa: np.ndarray) -> np.ndarray: ...

    def observe(
        self, tick: int, estimate: np.ndarray, mocap: tuple[np.ndarray, int] | None
    ) -> None: ...

    @property
    def feedback_source(self) -> str: ...


@dataclass(frozen=True)
class Chunk:
    """Rows that arrived in one datagram: row i is meant for the i-th tick from now."""

    rows: np.ndarray
    at: float
    seq: int = 0
    stamp_us: int = 0
    # Rows the sender planned; the rest is the daemon's own extrapolation (a TORSO pose
    # predicted ahead for the look-ahead), which must not keep the tail going on its own.
    planned: int = 1


def _chunk(
    rows: np.ndarray, width: int, at: float, seq: int, stamp_us: int, planned: int | None = None
) -> Chunk:
    values = np.array(rows, dtype=float).reshape(-1, width)
    values.setflags(write=False)
    return Chunk(values, at, seq, stamp_us, len(values) if planned is None else planned)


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

    def put_targets(
        self,
        rows: np.ndarray,
        now: float,
        seq: int = 0,
        stamp_us: int = 0,
        planned: int | None = None,
    ) -> bool:
        """TARGET (y, z) mm rows (of which ``planned`` came from the sender, default all);
        False, and counted under ``no-ppc``, without a pipeline."""
        if self.ppc_unavailable is not None:
            self.refused["no-ppc"] += 1
            return False
        self.targets = _chunk(rows, 2, now, seq, stamp_us, planned)
        self.mode = "target"
        self.input_at = now
        return True

    def plan_until(self, period: float) -> float | None:
        """When the newest chunk's last planned row is due (arrival + planned − 1 ticks): the
        plan that bridges lost datagrams until then."""
        chunk = self.targets if self.mode == "target" else self.pressure
        return None if chunk is None else chunk.at + (chunk.planned - 1) * period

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


def route(inputs: Inputs, torso: TorsoCompensation, msg: Message, now: float) -> None:
    """An accepted datagram into the slots (runs on the asyncio thread; the gate has checked
    values and limits already)."""
    body = msg.body
    if msg.kind is Kind.PRESSURE:
        inputs.put_pressure(np.asarray(body), now, msg.seq, msg.stamp_us)
    elif msg.kind is Kind.TARGET:
        if inputs.put_targets(np.asarray(body), now, msg.seq, msg.stamp_us):
            torso.on_base()
    elif msg.kind in (Kind.TORSO, Kind.TARGET_WORLD):
        if inputs.ppc_unavailable is not None:
            inputs.refused["no-ppc"] += 1
        else:
            rows = np.asarray(body)
            composed = (
                torso.on_torso(rows, now, msg.stamp_us)
                if msg.kind is Kind.TORSO
                else torso.on_world(rows, now)
            )
            inputs.put_targets(composed, now, msg.seq, msg.stamp_us, planned=len(rows))
    elif msg.kind is Kind.COMMAND:
        inputs.put_command(body, now)  # type: ignore[arg-type]
    elif msg.kind is Kind.MOCAP:
        for y, z in np.asarray(body):
            inputs.put_mocap((y, z), now)
