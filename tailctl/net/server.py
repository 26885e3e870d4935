"""The daemon's UDP endpoint: datagrams in through the `Gate`, messages out to a callback.

Usage (inside the daemon's asyncio loop)::

    server = NetServer(cfg, on_message=inputs_from_network, status=daemon_counters)
    await server.start()                 # binds cfg.net.bind:cfg.net.port, warns if open
    publisher = TelemetryPublisher(cfg.net.telemetry, server.key, extra=server.subscribers)
    ...
    server.close()

* ``on_message(msg, source, now)`` gets every accepted TARGET, TORSO, COMMAND, MOCAP and
  PRESSURE message with its source address and arrival time (``clock()``, monotonic s). It
  runs on the asyncio thread and must only hand the message over (e.g. into latest-value
  slots); an exception from it is caught, counted (``callback_errors``) and logged.
* STATUS (kind 17) is answered here with a STATUS_REPLY (kind 18) to the sender: the JSON
  object ``{"request_seq": n, "net": <server counters>, **status()}``.
* SUBSCRIBE (kind 19) adds the sender to `subscribers` for ``net.subscription_s`` (re-send to
  renew; at most ``net.max_subscribers``) and is answered with a STATUS_REPLY
  ``{"request_seq": n, "subscribed_s": s}`` (or ``"error"`` when full).

Secure by default: a server on an address other than loopback must be guarded (a key, an
allow-list) or declared open with ``net.insecure: true``; otherwise the constructor raises
`ConfigError` naming ``net.key_file`` (`exposure_problem`), before anything listens.

Nothing here blocks or raises into asyncio: replies go out with the transport's non-blocking
``sendto``; a reply that cannot be sent is counted. `subscribers` returns an immutable
snapshot, so the tick thread may call it while the asyncio thread updates it.
"""

from __future__ import annotations

import asyncio
import ipaddress
import itertools
import stat
import time
from collections.abc import Callable
from typing import Any

import structlog

from tailctl.config import Config, ConfigError, NetConfig
from tailctl.net.gate import Address, Gate
from tailctl.net.keyfile import load_key
from tailctl.net.protocol import Kind, Message, ProtocolError, encode_status_reply

log = structlog.get_logger("tailctl.net")

OnMessage = Callable[[Message, Address, float], None]
StatusSource = Callable[[], dict[str, Any]]


def is_loopback(host: str) -> bool:
    """Only this machine can reach ``host`` (``localhost``, 127.0.0.0/8, ``::1``)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: whatever it resolves to may be reachable


def exposure_problem(net: NetConfig, key: bytes | None) -> str | None:
    """Why the server must not start as configured: reachable from other hosts with nothing
    guarding it and no ``net.insecure: true`` to say that is meant. None = fine."""
    if key is not None or net.allow or net.insecure or is_loopback(net.bind):
        return None
    return (
        f"net.bind {net.bind} is reachable from other hosts and unsigned with no net.allow: set "
        "net.key_file (a key from `tailctl keygen`), or net.allow, or net.insecure: true"
    )


class NetServer:
    def __init__(
        self,
        cfg: Config,
        on_message: OnMessage,
        status: StatusSource | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.cfg = cfg
        self.key = load_key(cfg)
        problem = exposure_problem(cfg.net, self.key)
        if problem is not None:
            raise ConfigError("net.key_file", problem)
        self.gate = Gate(cfg.net, cfg.limits, self.key)
        self._on_message = on_message
        self._status = status
        self._clock = clock
        self._seq = itertools.count(1)
        self._transport: asyncio.DatagramTransport | None = None
        self._subs: dict[Address, float] = {}  # address → expiry (clock seconds)
        self._snapshot: tuple[tuple[Address, float], ...] = ()
        self.callback_errors = 0
        self.reply_errors = 0
        self.socket_errors = 0
        self.internal_errors = 0

    async def start(self) -> None:
        net = self.cfg.net
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(
            lambda: _Endpoint(self), local_addr=(net.bind, net.port)
        )
        self._transport = transport
        log.info(
            "net.listening",
            address=f"{self.address[0]}:{self.address[1]}",
            allow=list(net.allow),
            signed=self.key is not None,
        )
        if self.gate.open:
            log.warning(
                "net.open",
                message="no net.allow list and no net.key_file: any host that can reach "
                f"port {self.address[1]} can move the tail",
            )
        if net.key_file is not None:
            path = self.cfg.resolve(net.key_file)
            mode = stat.S_IMODE(path.stat().st_mode)
            if mode & 0o077:
                log.warning(
                    "net.key_readable",
                    message=f"{path} (mode {mode:o}) is readable by other users: chmod 600 it",
                )

    @property
    def address(self) -> Address:
        """Bound (host, port); the real port when ``net.port`` is 0."""
        if self._transport is None:
            raise RuntimeError("NetServer.start() has not run")
        host, port = self._transport.get_extra_info("sockname")[:2]
        return host, port

    def subscribers(self) -> list[Address]:
        now = self._clock()
        return [addr for addr, expiry in self._snapshot if expiry > now]

    def counters(self) -> dict[str, Any]:
        return {
            **self.gate.counters(),
            "subscribers": len(self.subscribers()),
            "callback_errors": self.callback_errors,
            "reply_errors": self.reply_errors,
            "socket_errors": self.socket_errors,
            "internal_errors": self.internal_errors,
        }

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    # ------------------------------------------------------------------ asyncio callbacks

    def received(self, data: bytes, source: Address) -> None:
        now = self._clock()
        msg = self.gate.check(data, source, now)
        if msg is None:
            return
        if msg.kind is Kind.STATUS:
            self._reply(self._status_reply(msg), source)
        elif msg.kind is Kind.SUBSCRIBE:
            self._reply(self._subscribe(msg, source, now), source)
        else:
            try:
                self._on_message(msg, source, now)
            except Exception:
                self.callback_errors += 1
                log.exception("net.callback_failed", kind=msg.kind.name)

    def _status_reply(self, request: Message) -> dict[str, Any]:
        reply: dict[str, Any] = {"request_seq": request.seq, "net": self.counters()}
        if self._status is not None:
            try:
                reply.update(self._status())
            except Exception as exc:
                reply["error"] = f"status source failed: {type(exc).__name__}"
                log.exception("net.status_failed")
        return reply

    def _subscribe(self, request: Message, source: Address, now: float) -> dict[str, Any]:
        net = self.cfg.net
        self._subs = {a: e for a, e in self._subs.items() if e > now}
        if source not in self._subs and len(self._subs) >= net.max_subscribers:
            return {"request_seq": request.seq, "error": "too many subscribers"}
        self._subs[source] = now + net.subscription_s
        self._snapshot = tuple(self._subs.items())
        return {"request_seq": request.seq, "subscribed_s": net.subscription_s}

    def _reply(self, body: dict[str, Any], destination: Address) -> None:
        if self._transport is None:
            return
        seq, stamp = next(self._seq), time.time_ns() // 1000
        try:
            data = encode_status_reply(body, seq, stamp, self.key)
        except (ProtocolError, TypeError, ValueError) as exc:
            problem = "too large" if isinstance(exc, ProtocolError) else "not JSON"
            short = {"request_seq": body.get("request_seq"), "error": f"status {problem}"}
            data = encode_status_reply(short, seq, stamp, self.key)
        try:
            self._transport.sendto(data, destination)
        except OSError:
            self.reply_errors += 1


class _Endpoint(asyncio.DatagramProtocol):
    def __init__(self, server: NetServer) -> None:
        self.server = server

    def datagram_received(self, data: bytes, addr: tuple[Any, ...]) -> None:
        try:
            self.server.received(data, (addr[0], addr[1]))
        except Exception:
            # The gate never raises; this guards the loop against anything unforeseen.
            self.server.internal_errors += 1
            log.exception("net.datagram_failed")

    def error_received(self, exc: Exception) -> None:
        self.server.socket_errors += 1
