"""The twin's motion-capture system: frames at a fixed rate, noisy, delivered late.

A camera system samples the tip at its frame rate, adds marker noise and hands each frame to
its listeners a latency later, stamped with the capture time (as a mocap SDK does). The
stream is driven by the twin's clock, so in lock-step runs it is as deterministic as the rest.
On a moving base (`tailctl.sim.base`) each frame has the tip in the tail-base frame (a camera
on the robot) and in the world frame (a lab's camera), with the same marker noise.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from tailctl.net.client import TailClient

MocapCallback = Callable[[float, float, float], None]


@dataclass(frozen=True)
class MocapFrame:
    t: float  # capture time, twin seconds
    y_mm: float
    z_mm: float
    world: tuple[float, float] | None = None  # (y, z) mm in the world frame (moving base)


class MocapStream:
    """Schedules captures and deliveries; the twin feeds it true tip positions."""

    def __init__(self, rate_hz: float, noise_mm: float, latency_s: float, rng: np.random.Generator):
        if rate_hz <= 0 or noise_mm < 0 or latency_s < 0:
            raise ValueError("mocap needs rate > 0, noise ≥ 0, latency ≥ 0")
        self.period = 1.0 / rate_hz
        self.noise_mm = noise_mm
        self.latency_s = latency_s
        self.rng = rng
        self.captured = 0
        self.pending: deque[MocapFrame] = deque()
        self.listeners: list[MocapCallback] = []
        self.world_listeners: list[MocapCallback] = []

    def next_event(self) -> float:
        """Twin time of the next capture or delivery."""
        capture = self.captured * self.period
        if self.pending:
            return min(capture, self.pending[0].t + self.latency_s)
        return capture

    def advance(
        self,
        now: float,
        tip_yz_mm: np.ndarray,
        world_yz_mm: Callable[[], np.ndarray] | None = None,
    ) -> None:
        """Capture if a frame is due at ``now``, then deliver every frame whose latency is over.
        ``world_yz_mm`` gives the world-frame tip, asked only when a frame is captured."""
        if now + 1e-9 >= self.captured * self.period:
            noise = self.rng.normal(0.0, self.noise_mm, 2) if self.noise_mm else np.zeros(2)
            y, z = tip_yz_mm + noise
            world = None
            if world_yz_mm is not None:
                wy, wz = world_yz_mm() + noise
                world = (float(wy), float(wz))
            t = self.captured * self.period
            self.pending.append(MocapFrame(t, float(y), float(z), world))
            self.captured += 1
        while self.pending and now + 1e-9 >= self.pending[0].t + self.latency_s:
            frame = self.pending.popleft()
            for listener in self.listeners:
                listener(frame.t, frame.y_mm, frame.z_mm)
            if frame.world is not None:
                for listener in self.world_listeners:
                    listener(frame.t, *frame.world)

    def state(self) -> tuple[int, tuple[MocapFrame, ...], dict]:
        return self.captured, tuple(self.pending), self.rng.bit_generator.state

    def restore(self, state: tuple[int, tuple[MocapFrame, ...], dict]) -> None:
        captured, pending, rng_state = state
        self.captured = captured
        self.pending = deque(pending)
        self.rng.bit_generator.state = rng_state


def mocap_datagrams(client: TailClient) -> MocapCallback:
    """A listener that forwards every frame as a MOCAP datagram (DESIGN §4, kind 4).

    Sent when the frame is delivered, stamped by the client's clock, as a mocap forwarder
    on the lab network would: ``twin.on_mocap(mocap_datagrams(TailClient(host, port)))``.
    """

    def send(_t: float, y_mm: float, z_mm: float) -> None:
        client.mocap([(y_mm, z_mm)])

    return send
