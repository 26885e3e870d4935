"""Serial IMU at the tail tip: the WitMotion (WT901 family) binary protocol over pyserial.

Each packet is 11 bytes: 0x55, a type byte, four little-endian int16 values, and a checksum
(the low byte of the sum of the first ten). Type 0x53 carries roll, pitch, yaw with
angle = raw / 32768 · 180°. The tip attitude gives the end-point displacement for the
hysteresis check (paper §IV.E) through the constant-curvature arc of the tail.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Protocol

HEADER = 0x55
ANGLE = 0x53
PACKET_BYTES = 11


class SerialPort(Protocol):
    """The part of `serial.Serial` the reader uses (a mock serial port provides the same)."""

    @property
    def in_waiting(self) -> int: ...

    def read(self, size: int = 1) -> bytes: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class Attitude:
    roll_deg: float
    pitch_deg: float
    yaw_deg: float


def checksum(body: bytes) -> int:
    return sum(body) & 0xFF


def angle_packet(attitude: Attitude, version: int = 0) -> bytes:
    """The packet a WitMotion IMU sends for ``attitude`` (used by the emulated IMU)."""
    raw = [
        max(-32768, min(32767, round(a / 180.0 * 32768.0)))
        for a in (attitude.roll_deg, attitude.pitch_deg, attitude.yaw_deg)
    ]
    body = bytes([HEADER, ANGLE]) + struct.pack("<hhhH", *raw, version & 0xFFFF)
    return body + bytes([checksum(body)])


class PacketParser:
    """Finds angle packets in a byte stream, resynchronising after noise or a bad checksum."""

    def __init__(self) -> None:
        self._buffer = bytearray()
        self.bad_packets = 0

    def feed(self, data: bytes) -> list[Attitude]:
        self._buffer += data
        out: list[Attitude] = []
        buf = self._buffer
        while len(buf) >= PACKET_BYTES:
            if buf[0] != HEADER:
                start = buf.find(HEADER, 1)
                del buf[: start if start > 0 else len(buf)]
                continue
            packet = bytes(buf[:PACKET_BYTES])
            if checksum(packet[:10]) != packet[10]:
                self.bad_packets += 1
                del buf[:1]
                continue
            del buf[:PACKET_BYTES]
            if packet[1] == ANGLE:
                roll, pitch, yaw, _version = struct.unpack("<hhhH", packet[2:10])
                out.append(Attitude(*(v / 32768.0 * 180.0 for v in (roll, pitch, yaw))))
        return out


class WitMotionIMU:
    """Reads every attitude sample the IMU has sent since the last call (non-blocking)."""

    def __init__(self, port: SerialPort) -> None:
        self.port = port
        self.parser = PacketParser()
        self.latest: Attitude | None = None

    def poll(self) -> list[Attitude]:
        waiting = self.port.in_waiting
        samples = self.parser.feed(self.port.read(waiting)) if waiting else []
        if samples:
            self.latest = samples[-1]
        return samples

    def close(self) -> None:
        self.port.close()


def open_serial_imu(device: str, baudrate: int = 115_200) -> WitMotionIMU:
    import serial

    try:
        port = serial.Serial(device, baudrate, timeout=0)
    except serial.SerialException as exc:
        from tailctl.hal.bus import HardwareError

        raise HardwareError(f"cannot open IMU serial port {device}: {exc}") from exc
    return WitMotionIMU(port)


def arc_tip_displacement_mm(bend_deg: float, length_mm: float) -> float:
    """Lateral tip displacement of a constant-curvature arc of ``length_mm`` bent ``bend_deg``."""
    theta = math.radians(bend_deg)
    if abs(theta) < 1e-9:
        return 0.0
    return length_mm * (1.0 - math.cos(theta)) / theta
