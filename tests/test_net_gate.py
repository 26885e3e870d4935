"""The gate: allow-list, HMAC, seq/replay rules, value limits, and a count for every drop."""

from __future__ import annotations

import dataclasses

import pytest

from tailctl.config import Config, ConfigError, from_dict, load
from tailctl.net import protocol as p
from tailctl.net.gate import DROP_REASONS, MAX_SENDERS, Gate

KEY = b"k" * 32
ME = ("127.0.0.1", 40000)


def make_cfg(**net: object) -> Config:
    cfg = load(None)
    return dataclasses.replace(cfg, net=dataclasses.replace(cfg.net, **net))


def gate(key: bytes | None = None, **net: object) -> Gate:
    cfg = make_cfg(**net)
    return Gate(cfg.net, cfg.limits, key)


def target(seq: int, yz=(10.0, 20.0), key: bytes | None = None, stamp: int = 1_000_000) -> bytes:
    return p.encode_samples(p.Kind.TARGET, [yz], seq, stamp, key)


def only_drop(g: Gate) -> str:
    (reason,) = [r for r, n in g.dropped.items() if n]
    return reason


def test_accepts_valid_messages_and_counts_them_by_kind() -> None:
    g = gate()
    msg = g.check(target(1), ME, 0.0)
    assert msg is not None and msg.kind is p.Kind.TARGET
    assert g.check(p.encode_command(p.Command.RESUME, 2, 1), ME, 0.0).body is p.Command.RESUME
    assert g.accepted["TARGET"] == 1 and g.accepted["COMMAND"] == 1 and g.total_dropped == 0
    assert g.open


def test_seq_duplicate_and_stale_are_dropped_per_sender_and_wrap_is_tolerated() -> None:
    g = gate()
    assert g.check(target(2**32 - 2), ME, 0.0) is not None
    assert g.check(target(2**32 - 2), ME, 0.01) is None
    assert only_drop(g) == "duplicate_seq"
    assert g.check(target(2**32 - 3), ME, 0.02) is None
    assert g.dropped["stale_seq"] == 1
    assert g.check(target(2**32 - 1), ME, 0.03) is not None
    assert g.check(target(0), ME, 0.04) is not None  # wrapped
    assert g.check(target(5), ME, 0.05) is not None  # gaps are fine (lost datagrams)
    # Another sender has its own sequence.
    assert g.check(target(1), ("127.0.0.1", 40001), 0.06) is not None


def test_silent_sender_is_forgotten_so_a_restart_with_fresh_seq_is_accepted() -> None:
    g = gate(sender_timeout_s=2.0, restart_pause_s=10.0)
    assert g.check(target(1000), ME, 0.0) is not None
    assert g.check(target(1), ME, 1.0) is None  # still within the timeout
    assert g.check(target(1), ME, 3.5) is not None
    assert g.restarts == 0  # forgotten, not recognised as a restart


def test_unsigned_restart_after_a_pause_is_accepted_and_counted() -> None:
    g = gate(restart_pause_s=0.5, restart_seq_window=64)
    for i, seq in enumerate(range(5000, 5100)):
        assert g.check(target(seq), ME, i * 0.02) is not None
    # A datagram delayed on the way: just behind, during the stream → stale.
    assert g.check(target(5090), ME, 2.01) is None
    # The program restarts within 0.5 s: its fresh seq is still taken for a late datagram.
    assert g.check(target(1), ME, 2.3) is None
    assert g.dropped["stale_seq"] == 2 and g.restarts == 0
    # After 0.5 s of silence a seq far behind is a restart: accepted, counted, and the
    # new program's sequence rules from then on.
    assert g.check(target(1), ME, 2.6) is not None
    assert g.restarts == 1 and g.counters()["restarts"] == 1
    assert g.check(target(2), ME, 2.62) is not None
    assert g.check(target(2), ME, 2.64) is None  # a repeat is still a duplicate
    assert g.dropped["duplicate_seq"] == 1


def test_unsigned_replay_of_a_recent_datagram_after_a_pause_is_still_rejected() -> None:
    g = gate(restart_pause_s=0.5, restart_seq_window=64)
    for i, seq in enumerate(range(1, 200)):
        assert g.check(target(seq), ME, i * 0.02) is not None
    # Replayed after a pause: the last datagram (duplicate) and one within the window.
    assert g.check(target(199), ME, 10.0 - 6.0) is None
    assert g.check(target(150), ME, 4.5) is None
    assert g.dropped["duplicate_seq"] == 1 and g.dropped["stale_seq"] == 1
    assert g.restarts == 0


def test_rejected_datagram_does_not_advance_seq() -> None:
    g = gate()
    assert g.check(target(10, yz=(500.0, 0.0)), ME, 0.0) is None
    assert only_drop(g) == "out_of_workspace"
    assert g.check(target(5), ME, 0.0) is not None


def test_value_limits() -> None:
    g = gate(workspace_radius_mm=100.0, torso_limit_deg=20.0)
    assert g.check(target(1, yz=(70.0, 70.0)), ME, 0.0) is not None  # r = 99 mm
    assert g.check(target(2, yz=(71.0, 71.0)), ME, 0.0) is None
    mocap = p.encode_samples(p.Kind.MOCAP, [[0.0, 0.0], [0.0, -101.0]], 3, 1)
    assert g.check(mocap, ME, 0.0) is None
    assert g.dropped["out_of_workspace"] == 2
    lim = load(None).limits
    ok = p.encode_samples(p.Kind.PRESSURE, [[lim.min_kpa] * 5 + [lim.max_kpa] * 5], 4, 1)
    assert g.check(ok, ME, 0.0) is not None
    high = p.encode_samples(p.Kind.PRESSURE, [[120.0] * 9 + [lim.max_kpa + 0.5]], 5, 1)
    low = p.encode_samples(p.Kind.PRESSURE, [[120.0] * 10, [lim.min_kpa - 1] * 10], 6, 1)
    assert g.check(high, ME, 0.0) is None and g.check(low, ME, 0.0) is None
    assert g.dropped["out_of_limits"] == 2
    assert g.check(p.encode_samples(p.Kind.TORSO, [[19.0, -19.0]], 7, 1), ME, 0.0) is not None
    assert g.check(p.encode_samples(p.Kind.TORSO, [[0.0, 21.0]], 8, 1), ME, 0.0) is None
    assert g.dropped["out_of_range"] == 1


def test_outbound_kinds_are_not_accepted_inbound() -> None:
    g = gate()
    reply = p.encode_status_reply({"a": 1}, 1, 2)
    assert g.check(reply, ME, 0.0) is None
    assert only_drop(g) == "unexpected_kind"


def test_allow_list_by_address_and_network() -> None:
    g = gate(allow=("127.0.0.2", "127.1.0.0/16"))
    assert not g.open
    assert g.check(target(1), ("127.0.0.2", 1), 0.0) is not None
    assert g.check(target(1), ("127.1.2.3", 1), 0.0) is not None
    assert g.check(target(1), ("127.0.0.1", 1), 0.0) is None
    assert g.check(target(1), ("::ffff:127.0.0.2", 1), 0.0) is not None
    assert g.check(target(1), ("not-an-ip", 1), 0.0) is None
    assert g.dropped["not_allowed"] == 2


class TestWithKey:
    """A key configured: unsigned, mis-signed, replayed, off-allow-list → all rejected."""

    def make(self) -> Gate:
        return gate(KEY, allow=("127.0.0.1",), replay_window_ms=1000.0)

    def test_signed_datagram_is_accepted(self) -> None:
        g = self.make()
        assert not g.open
        assert g.check(target(1, key=KEY), ME, 0.0) is not None

    def test_unsigned_is_rejected(self) -> None:
        g = self.make()
        assert g.check(target(1), ME, 0.0) is None
        assert only_drop(g) == "missing_tag"

    def test_mis_signed_is_rejected(self) -> None:
        g = self.make()
        assert g.check(target(1, key=b"x" * 32), ME, 0.0) is None
        tampered = bytearray(target(2, key=KEY))
        tampered[20] ^= 0x80  # flip a sign bit of y, keep the old tag
        assert g.check(bytes(tampered), ME, 0.0) is None
        assert g.dropped["bad_tag"] == 2 and g.total_dropped == 2

    def test_replayed_is_rejected_from_the_same_and_from_another_port(self) -> None:
        g = self.make()
        first = target(7, key=KEY, stamp=5_000_000)
        assert g.check(first, ME, 0.0) is not None
        assert g.check(first, ME, 0.1) is None
        assert g.check(first, ("127.0.0.1", 50000), 0.2) is None  # a new port changes nothing
        assert g.dropped["replay"] == 2
        # Much later, after the sender moved on: the stamp gives it away whatever the port.
        assert g.check(target(8, key=KEY, stamp=9_000_000), ME, 4.0) is not None
        assert g.check(first, ("127.0.0.1", 50001), 60.0) is None
        assert g.dropped["stale_stamp"] == 1

    def test_replayed_after_the_sender_went_silent_is_rejected(self) -> None:
        g = self.make()
        last = target(3, key=KEY, stamp=7_000_000)
        assert g.check(last, ME, 0.0) is not None
        assert g.check(last, ("127.0.0.1", 50002), 3600.0) is None
        assert only_drop(g) == "replay"

    def test_restart_with_a_newer_stamp_is_accepted_at_once(self) -> None:
        g = self.make()
        for i in range(50):
            first = target(1000 + i, key=KEY, stamp=5_000_000 + i * 20_000)
            assert g.check(first, ME, i * 0.02) is not None
        # The quadruped node restarts 100 ms later from the same port with seq 1: its stamp
        # is authenticated and newer, so no pause is needed.
        restarted = target(1, key=KEY, stamp=6_080_000)
        assert g.check(restarted, ME, 1.08) is not None
        assert g.restarts == 1
        assert g.check(target(2, key=KEY, stamp=6_100_000), ME, 1.1) is not None
        assert g.total_dropped == 0

    def test_replays_stay_rejected_with_restarts_recognised(self) -> None:
        g = self.make()
        old = [target(1000 + i, key=KEY, stamp=5_000_000 + i * 20_000) for i in range(50)]
        for i, datagram in enumerate(old):
            assert g.check(datagram, ME, i * 0.02) is not None
        # Replayed at once (lower seq, an older stamp): the same tag → replay.
        assert g.check(old[10], ME, 1.0) is None
        assert only_drop(g) == "replay"
        # A forged "restart" (lower seq, newer stamp) without the key fails its tag.
        assert g.check(target(1, key=b"x" * 32, stamp=9_000_000), ME, 1.1) is None
        assert g.dropped["bad_tag"] == 1
        # Replayed after a genuine restart (a higher seq than the new program's, an older
        # stamp): still a replay, and not taken for another restart.
        assert g.check(target(1, key=KEY, stamp=6_000_000), ME, 1.2) is not None
        assert g.restarts == 1
        assert g.check(old[-1], ME, 1.3) is None
        assert g.dropped["replay"] == 2 and g.restarts == 1
        # The same replay once its tag has aged out of the window: caught by its stamp.
        assert g.check(target(2, key=KEY, stamp=8_000_000), ME, 1.4) is not None
        assert g.check(old[-1], ME, 1.5) is None
        assert g.dropped["stale_stamp"] == 1

    def test_off_allow_list_is_rejected_even_when_signed(self) -> None:
        g = self.make()
        assert g.check(target(1, key=KEY), ("127.0.0.9", 1), 0.0) is None
        assert only_drop(g) == "not_allowed"

    def test_a_second_program_on_the_same_host_is_accepted(self) -> None:
        g = self.make()
        assert g.check(target(100, key=KEY, stamp=2_000_000), ME, 0.0) is not None
        assert g.check(target(1, key=KEY, stamp=2_000_500), ("127.0.0.1", 40002), 0.0)


def test_counters_show_only_nonzero_drops_and_the_total() -> None:
    g = gate()
    g.check(b"junk", ME, 0.0)
    g.check(target(1), ME, 0.0)
    c = g.counters()
    assert c["dropped"] == {"too_short": 1} and c["dropped_total"] == 1
    assert c["accepted"]["TARGET"] == 1
    assert set(g.dropped) == set(DROP_REASONS)


def test_sender_table_is_bounded_and_evicts_the_stalest() -> None:
    g = gate(sender_timeout_s=3600.0)
    for port in range(1, 301):
        assert g.check(target(10), ("127.0.0.1", port), port / 100) is not None
    assert g.counters()["senders"] == MAX_SENDERS
    assert g.check(target(10), ("127.0.0.1", 300), 3.5) is None  # still remembered
    assert g.check(target(10), ("127.0.0.1", 1), 3.5) is not None  # evicted, starts afresh


@pytest.mark.parametrize(
    ("net", "path"),
    [
        ({"allow": ["127.0.0.1", "nonsense"]}, "net.allow[1]"),
        ({"telemetry": ["127.0.0.1"]}, "net.telemetry[0]"),
        ({"telemetry": ["127.0.0.1:99999"]}, "net.telemetry[0]"),
        ({"replay_window_ms": 0}, "net.replay_window_ms"),
    ],
)
def test_bad_net_config_names_the_key(net: dict, path: str) -> None:
    with pytest.raises(ConfigError) as err:
        from_dict({"net": net})
    assert err.value.path == path
