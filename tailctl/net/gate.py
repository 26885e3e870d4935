"""The gate every inbound datagram passes before it can reach the daemon (pure, no I/O).

`Gate.check` returns the accepted `Message` or None; every None is counted under exactly one
reason (`DROP_REASONS`), so ``sum(dropped) + sum(accepted) == datagrams seen``. Checks, in
order, cheapest and most hostile first:

1. source address on ``net.allow`` (addresses or networks; empty = anyone) → ``not_allowed``;
2. decode and, with a key, the HMAC tag (`tailctl.net.protocol.decode`) → its reason;
3. direction: TELEMETRY and STATUS_REPLY only flow out → ``unexpected_kind``;
4. with a key, replay protection across source ports: a stamp more than
   ``net.replay_window_ms`` older than the newest accepted from the same host →
   ``stale_stamp``; a tag seen within the window → ``replay``;
5. seq per sender (host, port): equal → ``duplicate_seq``, older in u32 serial order (wrap
   tolerated) → ``stale_seq``; a sender silent for ``net.sender_timeout_s`` starts afresh,
   and a restarted one is recognised sooner (counted in ``restarts``): with a key, by an
   authenticated stamp newer than its last; without, by a seq more than
   ``net.restart_seq_window`` behind after ``net.restart_pause_s`` of silence (a replay of
   an older datagram has an older stamp, a late one a seq just behind: both stay dropped);
6. values: floats finite (decode), TARGET/MOCAP inside ``net.workspace_radius_mm`` →
   ``out_of_workspace``, PRESSURE inside ``limits`` → ``out_of_limits``, TORSO angles within
   ``net.torso_limit_deg`` → ``out_of_range``.

State (seq, stamps, tags) changes only on acceptance, so a rejected datagram can never make a
later genuine one look stale. Tables are bounded: a flood of fake sources evicts the stalest.
"""

from __future__ import annotations

import ipaddress
from collections import deque
from dataclasses import dataclass

import numpy as np

from tailctl.config import LimitsConfig, NetConfig
from tailctl.net.protocol import (
    REASONS,
    Kind,
    Message,
    ProtocolError,
    decode,
    peek_header,
    seq_newer,
)

DROP_REASONS = (
    "not_allowed",
    *REASONS,
    "unexpected_kind",
    "stale_stamp",
    "replay",
    "duplicate_seq",
    "stale_seq",
    "out_of_workspace",
    "out_of_limits",
    "out_of_range",
)
MAX_SENDERS = 256
MAX_TAGS = 65_536  # per host: a window of 1 s at 65 kHz
_OUTBOUND = (Kind.TELEMETRY, Kind.STATUS_REPLY)

Address = tuple[str, int]


@dataclass
class _Sender:
    seq: int
    seen: float
    stamp: int


@dataclass
class _HostStamps:
    """Replay memory of one host: its newest stamp and the tags of the window behind it."""

    newest: int
    tags: set[bytes]
    order: deque[tuple[int, bytes]]


class Gate:
    def __init__(self, net: NetConfig, limits: LimitsConfig, key: bytes | None = None) -> None:
        self.key = key
        self._networks = tuple(ipaddress.ip_network(a, strict=False) for a in net.allow)
        self._allowed: dict[str, bool] = {}
        self._radius = net.workspace_radius_mm
        self._torso_limit = net.torso_limit_deg
        self._kpa = (limits.min_kpa, limits.max_kpa)
        self._timeout = net.sender_timeout_s
        self._window_us = int(net.replay_window_ms * 1000)
        self._restart_pause = net.restart_pause_s
        self._restart_window = net.restart_seq_window
        self._senders: dict[Address, _Sender] = {}
        self._hosts: dict[str, _HostStamps] = {}
        self.dropped: dict[str, int] = dict.fromkeys(DROP_REASONS, 0)
        self.accepted: dict[str, int] = {k.name: 0 for k in Kind if k not in _OUTBOUND}
        self.restarts = 0

    @property
    def open(self) -> bool:
        """Neither an allow-list nor a key: anyone on the network can steer the tail."""
        return not self._networks and self.key is None

    @property
    def total_dropped(self) -> int:
        return sum(self.dropped.values())

    def counters(self) -> dict[str, object]:
        return {
            "accepted": dict(self.accepted),
            "dropped": {r: n for r, n in self.dropped.items() if n},
            "dropped_total": self.total_dropped,
            "restarts": self.restarts,
            "senders": len(self._senders),
        }

    def check(self, data: bytes, source: Address, now: float) -> Message | None:
        """The accepted message, or None with the reason counted. Never raises."""
        verdict = self._judge(data, source, now)
        if isinstance(verdict, str):
            self.dropped[verdict] += 1
            return None
        self._remember(verdict, source, now)
        self.accepted[verdict.kind.name] += 1
        return verdict

    def _judge(self, data: bytes, source: Address, now: float) -> str | Message:
        """The drop reason, or the message if it passes every check."""
        host = source[0]
        if self._networks and not self._is_allowed(host):
            return "not_allowed"
        try:
            # Outbound kinds are refused before their payload (JSON for STATUS_REPLY) is parsed.
            if peek_header(data)[0] in _OUTBOUND:
                return "unexpected_kind"
            msg = decode(data, self.key)
        except ProtocolError as exc:
            return exc.reason
        stamps = self._hosts.get(host) if self.key is not None else None
        if stamps is not None:
            if msg.stamp_us + self._window_us < stamps.newest:
                return "stale_stamp"
            if msg.tag in stamps.tags:
                return "replay"
        sender = self._senders.get(source)
        if (
            sender is not None
            and now - sender.seen <= self._timeout
            and not seq_newer(msg.seq, sender.seq)
            and not self._restarted(sender, msg, now)
        ):
            return "duplicate_seq" if msg.seq == sender.seq else "stale_seq"
        return self._value_reason(msg) or msg

    def _restarted(self, sender: _Sender, msg: Message, now: float) -> bool:
        """A seq not after the sender's last that still comes from a restarted program."""
        if self.key is not None:  # the stamp is authenticated: newer means a new datagram
            return msg.stamp_us > sender.stamp
        behind = (sender.seq - msg.seq) % 2**32
        return now - sender.seen >= self._restart_pause and behind > self._restart_window

    def _value_reason(self, msg: Message) -> str | None:
        body = msg.body
        if not isinstance(body, np.ndarray):
            return None
        if msg.kind in (Kind.TARGET, Kind.MOCAP):
            r2 = body[:, 0].astype(float) ** 2 + body[:, 1].astype(float) ** 2
            if r2.max() > self._radius**2:
                return "out_of_workspace"
        elif msg.kind is Kind.PRESSURE:
            if body.min() < self._kpa[0] or body.max() > self._kpa[1]:
                return "out_of_limits"
        elif msg.kind is Kind.TORSO and np.abs(body).max() > self._torso_limit:
            return "out_of_range"
        return None

    def _is_allowed(self, host: str) -> bool:
        known = self._allowed.get(host)
        if known is None:
            try:
                ip = ipaddress.ip_address(host.split("%", 1)[0])
            except ValueError:
                known = False
            else:
                mapped = getattr(ip, "ipv4_mapped", None)  # ::ffff:a.b.c.d from a dual socket
                known = any(ip in n or (mapped is not None and mapped in n) for n in self._networks)
            if len(self._allowed) >= MAX_SENDERS:
                self._allowed.clear()
            self._allowed[host] = known
        return known

    def _remember(self, msg: Message, source: Address, now: float) -> None:
        sender = self._senders.get(source)
        if sender is None:
            if len(self._senders) >= MAX_SENDERS:
                stalest = min(self._senders, key=lambda a: self._senders[a].seen)
                del self._senders[stalest]
            self._senders[source] = _Sender(msg.seq, now, msg.stamp_us)
        else:
            if now - sender.seen <= self._timeout and not seq_newer(msg.seq, sender.seq):
                self.restarts += 1
            sender.seq, sender.seen, sender.stamp = msg.seq, now, msg.stamp_us
        if self.key is not None and msg.tag is not None:
            self._remember_stamp(source[0], msg.stamp_us, msg.tag)

    def _remember_stamp(self, host: str, stamp: int, tag: bytes) -> None:
        stamps = self._hosts.get(host)
        if stamps is None:
            if len(self._hosts) >= MAX_SENDERS:
                self._hosts.pop(next(iter(self._hosts)))
            stamps = self._hosts[host] = _HostStamps(stamp, set(), deque())
        stamps.newest = max(stamps.newest, stamp)
        stamps.tags.add(tag)
        stamps.order.append((stamp, tag))
        # Tags that far behind are caught by the stamp rule; forget them.
        while stamps.order and (
            stamps.order[0][0] + self._window_us < stamps.newest or len(stamps.order) > MAX_TAGS
        ):
            stamps.tags.discard(stamps.order.popleft()[1])
