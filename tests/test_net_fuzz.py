"""Fuzz the inbound path (Gate + decode) with random and mutated datagrams, no sockets.

120k datagrams in all (60k at an open gate, 60k at a keyed one with an allow-list), from
several source ports and hosts: random bytes, valid datagrams of every kind, mutations of
them (bit flips, header fields, truncation, nasty floats, oversize) and replays.

Every datagram must end up either accepted, and then satisfy every invariant the daemon
relies on, or dropped under exactly one counted reason; nothing may raise.
"""

from __future__ import annotations

import contextlib
import dataclasses
import struct

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from tailctl.config import Config, load
from tailctl.net import protocol as p
from tailctl.net.gate import DROP_REASONS, Gate

KEY = b"fuzz-key-0123456789abcdef"
ALLOWED = ("127.0.0.1", "127.0.0.2")
SOURCES = [(h, port) for h in ("127.0.0.1", "127.0.0.2", "127.0.0.3") for port in (5001, 5002)]
INTERESTING_F32 = np.array(
    [np.nan, np.inf, -np.inf, 1e30, -1e30, 0.0, -0.0, 129.9, 130.1, 39.9, 210.1, 1e-45],
    dtype=np.float32,
)


def make_cfg(**net: object) -> Config:
    cfg = load(None)
    return dataclasses.replace(cfg, net=dataclasses.replace(cfg.net, **net))


def seed_datagram(rng: np.random.Generator, seq: int, stamp: int, key: bytes | None) -> bytes:
    kind = rng.integers(0, 7)
    if kind == 0:
        return p.encode_samples(
            p.Kind.TARGET, rng.uniform(-90, 90, (rng.integers(1, 60), 2)), seq, stamp, key
        )
    if kind == 1:
        return p.encode_samples(
            p.Kind.TORSO, rng.uniform(-25, 25, (rng.integers(1, 20), 2)), seq, stamp, key
        )
    if kind == 2:
        return p.encode_command(p.Command(int(rng.integers(0, 5))), seq, stamp, key)
    if kind == 3:
        return p.encode_samples(
            p.Kind.MOCAP, rng.uniform(-90, 90, (rng.integers(1, 30), 2)), seq, stamp, key
        )
    if kind == 4:
        return p.encode_samples(
            p.Kind.PRESSURE, rng.uniform(45, 200, (rng.integers(1, 10), 10)), seq, stamp, key
        )
    if kind == 5:
        return p.encode_request(
            p.Kind.STATUS if rng.random() < 0.5 else p.Kind.SUBSCRIBE, seq, stamp, key
        )
    if rng.random() < 0.5:
        return p.encode_status_reply({"x": int(seq)}, seq, stamp, key)
    deep = b"[" * int(rng.integers(1, 1400))  # JSON nested past the recursion limit
    return p.HEADER.pack(p.MAGIC, 1, p.Kind.STATUS_REPLY, len(deep), seq, stamp) + deep


def mutate(rng: np.random.Generator, data: bytes) -> bytes:
    b = bytearray(data)
    op = rng.integers(0, 9)
    if op == 0 and b:  # flip bits (seq and stamp have their own mutation below)
        for _ in range(rng.integers(1, 4)):
            i = _not_seq(rng, len(b))
            b[i] ^= 1 << int(rng.integers(0, 8))
    elif op == 1 and b:  # random bytes somewhere
        i = _not_seq(rng, len(b))
        b[i : i + 4] = rng.bytes(4)
    elif op == 2:  # truncate
        del b[rng.integers(0, len(b) + 1) :]
    elif op == 3:  # extend
        b += rng.bytes(int(rng.integers(1, 64)))
    elif op == 4 and len(b) >= 20:  # header fields
        field = rng.integers(0, 4)
        if field == 0:
            b[5] = int(rng.integers(0, 256))
        elif field == 1:
            b[6:8] = struct.pack("<H", int(rng.integers(0, 65536)))
        elif field == 2:
            b[4] = int(rng.integers(0, 256))
        elif rng.random() < 0.05:  # rarely: an arbitrary seq (a far jump locks its sender out)
            b[8:12] = rng.bytes(4)
    elif op == 5 and len(b) >= 28:  # a nasty float in the payload (the tag then fails)
        i = 20 + 4 * int(rng.integers(0, (len(b) - 20) // 4))
        b[i : i + 4] = INTERESTING_F32[rng.integers(0, len(INTERESTING_F32))].tobytes()
    elif op == 6:  # a huge datagram
        b += bytes(int(rng.integers(1400, 1700)))
    # ops 7, 8: leave as is (exercises seq/replay rules when re-sent)
    return bytes(b)


def _not_seq(rng: np.random.Generator, size: int) -> int:
    """A byte index outside the seq and stamp fields (offsets 8–19)."""
    i = int(rng.integers(0, max(1, size - 12)))
    return i if i < 8 else i + 12 if i + 12 < size else i


def check_invariants(msg: p.Message, gate: Gate, source: tuple[str, int], cfg: Config) -> None:
    assert msg.kind not in (p.Kind.TELEMETRY, p.Kind.STATUS_REPLY)
    if gate.key is not None:
        assert source[0] in ALLOWED and msg.tag is not None
    body = msg.body
    if isinstance(body, np.ndarray):
        assert np.isfinite(body).all()
        if msg.kind in (p.Kind.TARGET, p.Kind.MOCAP):
            assert np.hypot(body[:, 0], body[:, 1]).max() <= cfg.net.workspace_radius_mm
        if msg.kind is p.Kind.PRESSURE:
            assert body.min() >= cfg.limits.min_kpa and body.max() <= cfg.limits.max_kpa
        if msg.kind is p.Kind.TORSO:
            assert np.abs(body).max() <= cfg.net.torso_limit_deg
    elif msg.kind is p.Kind.COMMAND:
        assert isinstance(body, p.Command)


def run_fuzz(cfg: Config, key: bytes | None, n: int, seed: int) -> Gate:
    rng = np.random.default_rng(seed)
    gate = Gate(cfg.net, cfg.limits, key)
    sent: list[bytes] = []
    seqs = dict.fromkeys(SOURCES, 2**32 - 500)  # starts near the wrap
    accepted = 0
    for i in range(n):
        now = i * 0.001
        source = SOURCES[rng.integers(0, len(SOURCES))]
        r = rng.random()
        if r < 0.15:
            data = rng.bytes(int(rng.integers(0, 1600)))
        elif r < 0.25 and sent:
            data = sent[rng.integers(0, len(sent))]  # replay, possibly from another port
        else:
            signer = key if rng.random() < 0.9 else (None if rng.random() < 0.5 else b"w" * 20)
            seqs[source] += 1
            seq = seqs[source] if rng.random() < 0.95 else seqs[source] + int(rng.integers(-5, 3))
            # Now, or a late one from the past (a future stamp would lock its host out).
            late = 0 if rng.random() < 0.98 else int(rng.integers(0, 10**7))
            stamp = 10**7 + int(now * 1e6) - late
            data = seed_datagram(rng, seq % 2**32, stamp, signer)
            if rng.random() < 0.6:
                data = mutate(rng, data)
        if len(sent) < 2000:
            sent.append(data)
        else:
            sent[i % 2000] = data
        if i % 4 == 0:  # the client's side: decode alone, every kind, raises only its error
            with contextlib.suppress(p.ProtocolError):
                p.decode(data, key)
        msg = gate.check(data, source, now)
        if msg is not None:
            accepted += 1
            check_invariants(msg, gate, source, cfg)
    assert sum(gate.accepted.values()) == accepted
    assert sum(gate.dropped.values()) + accepted == n
    assert set(gate.dropped) == set(DROP_REASONS)
    return gate


def test_fuzz_open_gate() -> None:
    gate = run_fuzz(make_cfg(), None, 60_000, seed=1)
    dropped = {r for r, c in gate.dropped.items() if c}
    # The mutations reach the decode, direction, seq and value checks.
    assert {"bad_magic", "bad_kind", "bad_length", "not_finite", "too_long", "too_short"} <= dropped
    assert {"unexpected_kind", "duplicate_seq", "stale_seq", "out_of_workspace"} <= dropped
    assert sum(gate.accepted.values()) > 10_000


def test_fuzz_keyed_gate_with_allow_list() -> None:
    cfg = make_cfg(allow=ALLOWED)
    gate = run_fuzz(cfg, KEY, 60_000, seed=2)
    dropped = {r for r, c in gate.dropped.items() if c}
    assert {"not_allowed", "missing_tag", "bad_tag", "replay", "stale_stamp"} <= dropped
    assert sum(gate.accepted.values()) > 5_000


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=1600), st.sampled_from(SOURCES))
def test_arbitrary_bytes_never_raise(data: bytes, source: tuple[str, int]) -> None:
    for key in (None, KEY):
        cfg = make_cfg()
        gate = Gate(cfg.net, cfg.limits, key)
        with contextlib.suppress(p.ProtocolError):
            p.decode(data, key)
        msg = gate.check(data, source, 0.0)
        assert (msg is None) == (sum(gate.dropped.values()) == 1)
        if msg is not None:
            check_invariants(msg, gate, source, cfg)
