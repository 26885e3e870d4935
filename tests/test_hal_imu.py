"""The serial IMU reader against an emulated WitMotion IMU on a mock serial port."""

from __future__ import annotations

import math

import pytest

from tailctl.hal.imu import (
    Attitude,
    PacketParser,
    WitMotionIMU,
    angle_packet,
    arc_tip_displacement_mm,
)
from tailctl.hal.mock import MockSerialIMU


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_angle_packet_layout() -> None:
    packet = angle_packet(Attitude(90.0, -45.0, 0.0))
    assert packet[:2] == b"\x55\x53" and len(packet) == 11
    assert packet[2:4] == (16384).to_bytes(2, "little")  # 90° = 32768 / 2
    assert packet[4:6] == (-8192).to_bytes(2, "little", signed=True)
    assert packet[10] == sum(packet[:10]) & 0xFF


def test_parser_resyncs_after_noise_and_bad_checksums() -> None:
    parser = PacketParser()
    good = angle_packet(Attitude(10.0, 20.0, -30.0))
    bad = bytearray(good)
    bad[6] ^= 0x01
    stream = b"\x00\x12\x55" + bytes(bad) + good[:4]
    assert parser.feed(stream) == []
    out = parser.feed(good[4:] + good)
    assert len(out) == 2 and parser.bad_packets >= 1
    assert out[0].roll_deg == pytest.approx(10.0, abs=0.01)
    assert out[0].yaw_deg == pytest.approx(-30.0, abs=0.01)


def test_reader_gets_every_sample_at_100_hz() -> None:
    clock = Clock()
    angle = [0.0]
    port = MockSerialIMU(lambda: (angle[0], 0.0, 0.0), rate_hz=100.0, clock=clock)
    port.corrupt_every = 7
    imu = WitMotionIMU(port)
    seen = []
    for step in range(100):
        clock.t = step * 0.01
        angle[0] = step * 0.1
        seen += imu.poll()
    assert port.sent == 100
    assert len(seen) == 100 - 100 // 7
    assert imu.latest is not None and imu.latest.roll_deg == pytest.approx(9.9, abs=0.01)


def test_arc_displacement() -> None:
    assert arc_tip_displacement_mm(0.0, 240.0) == 0.0
    # A quarter circle of length L ends L·2/π off the axis.
    assert arc_tip_displacement_mm(90.0, 240.0) == pytest.approx(240.0 * 2 / math.pi)
    assert arc_tip_displacement_mm(-10.0, 240.0) == pytest.approx(
        -arc_tip_displacement_mm(10.0, 240.0)
    )
