"""Wire protocol v1: byte layout, round trips and the decode error reasons."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tailctl.net import protocol as p

KEY = b"0123456789abcdef0123456789abcdef"
f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
seqs = st.integers(0, 2**32 - 1)
stamps = st.integers(0, 2**64 - 1)


def test_header_layout_matches_the_documented_offsets() -> None:
    data = p.encode_samples(
        p.Kind.TARGET, [[1.0, -2.0]], seq=0x01020304, stamp_us=0x1122334455667788
    )
    assert len(data) == 20 + 8
    assert data[0:4] == b"TLCT"
    assert data[4] == 1 and data[5] == 1
    assert data[6:8] == b"\x01\x00"
    assert data[8:12] == bytes.fromhex("04030201")
    assert data[12:20] == bytes.fromhex("8877665544332211")
    assert struct.unpack("<2f", data[20:28]) == (1.0, -2.0)


def test_tag_is_truncated_hmac_sha256_of_header_and_payload() -> None:
    import hashlib
    import hmac

    data = p.encode_command(p.Command.SAFE, 9, 1234, key=KEY)
    body, tag = data[:-16], data[-16:]
    assert len(body) == 24
    assert tag == hmac.new(KEY, body, hashlib.sha256).digest()[:16]


@settings(max_examples=200, deadline=None)
@given(
    kind=st.sampled_from([p.Kind.TARGET, p.Kind.TORSO, p.Kind.MOCAP, p.Kind.PRESSURE]),
    data=st.data(),
    seq=seqs,
    stamp=stamps,
    signed=st.booleans(),
)
def test_sample_kinds_round_trip(kind, data, seq, stamp, signed) -> None:
    width = 10 if kind is p.Kind.PRESSURE else 2
    n = data.draw(st.integers(1, p.max_count(kind)))
    rows = np.array(data.draw(st.lists(f32, min_size=n * width, max_size=n * width)))
    rows = rows.astype(np.float32).reshape(n, width)
    key = KEY if signed else None
    wire = p.encode_samples(kind, rows, seq, stamp, key)
    assert len(wire) <= p.MAX_DATAGRAM
    msg = p.decode(wire, key)
    assert (msg.kind, msg.seq, msg.stamp_us) == (kind, seq, stamp)
    assert np.array_equal(msg.body, rows)
    assert (msg.tag is not None) == signed


@given(command=st.sampled_from(list(p.Command)), seq=seqs, stamp=stamps)
def test_command_round_trips(command, seq, stamp) -> None:
    msg = p.decode(p.encode_command(command, seq, stamp, KEY), KEY)
    assert msg.body is command and msg.kind is p.Kind.COMMAND


@settings(max_examples=100, deadline=None)
@given(
    tick=st.integers(0, 2**64 - 1),
    state=st.integers(0, 5),
    flags=st.integers(0, 15),
    age=st.integers(0, 0xFFFF),
    bits=st.integers(0, 2**20 - 1),
    kpa=st.lists(f32, min_size=20, max_size=20),
    yz=st.lists(f32, min_size=4, max_size=4),
    reason=st.text(alphabet="abcdefghijklmnopqrstuvwxyz-_ ", max_size=20),
)
def test_telemetry_round_trips(tick, state, flags, age, bits, kpa, yz, reason) -> None:
    t = p.Telemetry(
        tick=tick, state=state, flags=flags, target_age_ms=age, valve_bits=bits,
        measured_kpa=np.float32(kpa[:10]), setpoint_kpa=np.float32(kpa[10:]),
        target=(yz[0], yz[1]), estimate=(yz[2], yz[3]), lateness_us=12.5,
        overruns=3, net_drops=7, reason=reason.rstrip(" "),
    )  # fmt: skip
    wire = p.encode_telemetry(t, 1, 2)
    assert len(wire) == 20 + 144
    back = p.decode(wire).body
    assert isinstance(back, p.Telemetry)
    assert (back.tick, back.state, back.flags, back.target_age_ms, back.valve_bits) == (
        tick, state, flags, age, bits,
    )  # fmt: skip
    assert np.array_equal(np.float32(back.measured_kpa), np.float32(kpa[:10]))
    assert np.array_equal(np.float32(back.setpoint_kpa), np.float32(kpa[10:]))
    assert back.reason == reason.rstrip(" ")
    assert back.state_name == p.STATE_NAMES[state]


def test_telemetry_keeps_nan_for_missing_values() -> None:
    t = p.Telemetry(0, 2, 0, 0xFFFF, 0, np.full(10, np.nan), np.full(10, 101.3),
                    (float("nan"),) * 2, (float("nan"),) * 2, 0.0, 0, 0, "resume")  # fmt: skip
    back = p.decode(p.encode_telemetry(t, 1, 2)).body
    assert np.isnan(back.measured_kpa).all() and np.isnan(back.target).all()


def test_status_reply_and_requests_round_trip() -> None:
    status = {"request_seq": 5, "net": {"dropped": {"bad_tag": 2}}, "tick": 100}
    assert p.decode(p.encode_status_reply(status, 1, 2, KEY), KEY).body == status
    for kind in (p.Kind.STATUS, p.Kind.SUBSCRIBE):
        msg = p.decode(p.encode_request(kind, 3, 4))
        assert msg.kind is kind and msg.body is None
    with pytest.raises(p.ProtocolError) as err:
        p.encode_status_reply({"x": "y" * 2000}, 1, 2)
    assert err.value.reason == "too_long"


def test_unsigned_daemon_ignores_a_trailing_tag() -> None:
    msg = p.decode(p.encode_samples(p.Kind.TARGET, [[1, 2]], 1, 2, KEY), key=None)
    assert msg.tag is not None and msg.body.tolist() == [[1.0, 2.0]]


def _reason(data: bytes, key: bytes | None = None) -> str:
    with pytest.raises(p.ProtocolError) as err:
        p.decode(data, key)
    return err.value.reason


def test_each_malformation_has_its_reason() -> None:
    good = p.encode_samples(p.Kind.TARGET, [[1, 2], [3, 4]], 1, 2)
    assert _reason(good[:19]) == "too_short"
    assert _reason(good + bytes(1500)) == "too_long"
    assert _reason(b"XLCT" + good[4:]) == "bad_magic"
    assert _reason(good[:4] + b"\x02" + good[5:]) == "bad_version"
    assert _reason(good[:5] + b"\x07" + good[6:]) == "bad_kind"
    assert _reason(good[:-1]) == "bad_length"
    assert _reason(good + b"\0") == "bad_length"
    assert _reason(good[:6] + b"\x00\x00" + good[8:20]) == "bad_count"
    command = p.encode_command(p.Command.HOLD, 1, 2)
    assert _reason(command[:6] + b"\x02\x00" + command[8:] + bytes(4)) == "bad_count"
    assert _reason(command[:20] + struct.pack("<I", 9)) == "bad_command"
    nan = p.encode_samples(p.Kind.TARGET, [[float("nan"), 0.0]], 1, 2)
    assert _reason(nan) == "not_finite"
    inf = p.encode_samples(p.Kind.PRESSURE, [[float("inf")] * 10], 1, 2)
    assert _reason(inf) == "not_finite"
    assert _reason(good, KEY) == "missing_tag"
    signed = p.encode_samples(p.Kind.TARGET, [[1, 2]], 1, 2, KEY)
    assert _reason(signed, b"another key of sixteen+ bytes") == "bad_tag"
    flipped = bytearray(signed)
    flipped[21] ^= 0x01
    assert _reason(bytes(flipped), KEY) == "bad_tag"
    deep = b"[" * 1400
    assert _reason(p.HEADER.pack(b"TLCT", 1, 18, len(deep), 1, 2) + deep) == "bad_json"
    reply = p.encode_status_reply({"a": 1}, 1, 2)
    assert _reason(reply[:20] + b"[1]"[: len(reply) - 20].ljust(len(reply) - 20)) == "bad_json"


def test_chunks_that_do_not_fit_a_datagram_are_refused() -> None:
    assert p.max_count(p.Kind.TARGET) == 179
    p.encode_samples(p.Kind.TARGET, np.zeros((179, 2)), 1, 2, KEY)
    with pytest.raises(p.ProtocolError) as err:
        p.encode_samples(p.Kind.TARGET, np.zeros((180, 2)), 1, 2, KEY)
    assert err.value.reason == "too_long"


def test_seq_order_tolerates_wrap() -> None:
    assert p.seq_newer(1, 0) and p.seq_newer(0, 2**32 - 1) and p.seq_newer(5, 2**32 - 3)
    assert not p.seq_newer(0, 0) and not p.seq_newer(2**32 - 1, 0) and not p.seq_newer(3, 5)
    assert not p.seq_newer(2**31, 0)


def _hex_blocks(text: str) -> list[bytes]:
    blocks = text.split("```")[1::2]
    return [
        bytes.fromhex("".join(line[6:] for line in b.strip().splitlines()))
        for b in blocks
        if b.strip().startswith("0000")
    ]


def test_the_documented_hex_dumps_are_what_the_encoder_sends() -> None:
    from pathlib import Path

    doc = (Path(__file__).parents[1] / "docs" / "protocol.md").read_text()
    target, command = _hex_blocks(doc)
    stamp = 1_700_000_000_000_000
    signed = p.encode_samples(
        p.Kind.TARGET, [[12.5, -30.0], [13.0, -29.5]], 1, stamp, b"0123456789abcdef"
    )
    assert target == signed and len(target) == 52
    assert command == p.encode_command(p.Command.RESUME, 2, stamp + 20_000)
