"""Is the camera there, and does its frame agree with the tail's axes?

Training takes the camera's Y/Z as the tip, so a camera whose frame is mirrored or turned
against the tail-base frame trains nets that are consistent but point the tip the wrong way
for every client that sends targets in the tail's frame. It shows in the first steps: channel
5·s + j is the chamber at 72°·j from +Y towards +Z, and inflating it bends the tail away from
it, so the tip moves along −(cos 72°·j, sin 72°·j). The orthogonal map that best carries
these expected directions onto the seen ones (Procrustes) is the camera's frame against the
tail's: a reflection is a mirrored axis, a turn of more than `MAX_TURN_DEG` a rotated camera
(a smaller one is the tail's own ring offset: a continuum tail's chambers sit up to ±36° off).
"""

from __future__ import annotations

import socket
import threading
import time

import numpy as np

from tailctl.config import N_CHANNELS, Config
from tailctl.net import protocol
from tailctl.net.keyfile import load_key

MAX_TURN_DEG = 45.0
#: The least tip travel over all probe steps that shows the camera sees the tail move.
MIN_TRAVEL_MM = 5.0
#: The simulated camera's frame against the tail's (`--sim-camera`, a test knob): every one
#: but ``normal`` is refused by the pre-check, ``off`` sends no frames.
SIM_CAMERAS: dict[str, np.ndarray | None] = {
    "normal": np.eye(2),
    "mirror-y": np.diag([-1.0, 1.0]),
    "mirror-z": np.diag([1.0, -1.0]),
    "rot90": np.array([[0.0, -1.0], [1.0, 0.0]]),
    "rot180": -np.eye(2),
    "rot270": np.array([[0.0, 1.0], [-1.0, 0.0]]),
    "off": None,
}


def expected_directions() -> np.ndarray:
    """Unit tip directions (Y, Z) of inflating each channel, from the tail's geometry."""
    angles = np.radians(72.0 * (np.arange(N_CHANNELS) % 5))
    return -np.stack([np.cos(angles), np.sin(angles)], axis=1)


def frame_against_tail(seen: np.ndarray) -> np.ndarray:
    """The orthogonal 2×2 map Q with seen ≈ expected · Q (a row per channel)."""
    u, _, vt = np.linalg.svd(expected_directions().T @ seen)
    return u @ vt


def describe(q: np.ndarray) -> str | None:
    """What is wrong with a camera whose frame is ``q`` against the tail's, or None."""
    if np.linalg.det(q) < 0:
        # A reflection across the line at φ from +Y: [[cos 2φ, sin 2φ], [sin 2φ, −cos 2φ]].
        phi = np.degrees(np.arctan2(q[1, 0], q[0, 0])) / 2 % 180
        if abs(phi - 90) <= MAX_TURN_DEG / 2:
            return "mirrored Y (the camera's +Y is the tail's −Y)"
        if min(phi, 180 - phi) <= MAX_TURN_DEG / 2:
            return "mirrored Z (the camera's +Z is the tail's −Z)"
        return f"mirrored across the line at ~{round(phi)}° from +Y"
    turn = _turn(q)
    if abs(turn) > MAX_TURN_DEG:
        return f"rotated by ~{round(turn / 90) * 90 % 360}° (measured {turn:.0f}° from +Y to +Z)"
    return None


def _turn(q: np.ndarray) -> float:
    """Degrees from +Y towards +Z by which ``q`` (acting on row vectors) turns."""
    return float(np.degrees(np.arctan2(q[0, 1], q[0, 0])))


def check(seen: np.ndarray) -> tuple[str | None, float]:
    """The problem with the camera (None if its frame is the tail's) and the turn in degrees
    of its frame against the expected directions, from the tip displacement of each
    channel's step (rows Y, Z in mm)."""
    if float(np.linalg.norm(seen, axis=1).max()) < MIN_TRAVEL_MM:
        return (
            f"the camera saw the tip move at most {np.linalg.norm(seen, axis=1).max():.1f} mm "
            f"over the {len(seen)} probe steps (need {MIN_TRAVEL_MM:g}): is the marker on the tip?"
        ), 0.0
    q = frame_against_tail(seen)
    return describe(q), _turn(q)


class Frames:
    """Camera frames as they arrive: (time, y mm, z mm), on the bench's clock."""

    def __init__(self) -> None:
        self.rows: list[tuple[float, float, float]] = []
        self.lock = threading.Lock()

    def add(self, t: float, y: float, z: float) -> None:
        with self.lock:
            self.rows.append((t, y, z))

    def mean_since(self, t0: float) -> np.ndarray | None:
        with self.lock:
            got = [(y, z) for t, y, z in self.rows if t >= t0]
        return np.mean(got, axis=0) if got else None


class LiveCamera:
    """MOCAP datagrams on the daemon's address while it is not running (the pre-check):
    what the mocap host sends is what the daemon will get."""

    def __init__(self, cfg: Config) -> None:
        self.key = load_key(cfg)
        self.frames = Frames()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((cfg.net.bind, cfg.net.port))
        self.sock.settimeout(0.1)
        self.address = f"{cfg.net.bind}:{self.sock.getsockname()[1]}"
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._receive, name="mocap", daemon=True)
        self._thread.start()

    def _receive(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65_536)
            except TimeoutError:
                continue
            except OSError:
                return
            try:
                message = protocol.decode(data, self.key)
            except protocol.ProtocolError:
                continue
            if message.kind is protocol.Kind.MOCAP:
                assert isinstance(message.body, np.ndarray)
                y, z = message.body[-1]
                self.frames.add(time.monotonic(), float(y), float(z))

    def wait(self, seconds: float) -> int:
        """Frames that arrived within ``seconds`` from now."""
        t0 = time.monotonic()
        time.sleep(seconds)
        with self.frames.lock:
            return sum(1 for t, _, _ in self.frames.rows if t >= t0)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.sock.close()
