"""`tailctl send …` and `tailctl command …`: drive a running daemon over its UDP protocol.

``send circle|hexagon|square`` streams a shape (paper §IV: circle of 60 mm at 75 mm/s by
default) at the tick rate: every tick one TARGET datagram carries the samples from now on
(``--chunk``, default 25 = 0.5 s), so the daemon always has the look-ahead PPC needs and a
lost datagram costs nothing. A straight lead-in from the rest pose comes first, at the same
speed, so the tail never jumps. ``send point`` and ``send pressure`` hold a target or a set of
set-points, re-sent every tick for ``--for`` seconds (once without it; the daemon then holds
them in HOLD after its stale timeout).

``command`` sends one COMMAND and then asks for the daemon's status to show the state it is
in, so a lost datagram is noticed (exit 1 when the daemon does not answer).

Every client verb signs with ``--key FILE`` when given, else with the config's
``net.key_file``. ``keygen FILE`` writes a new key file (mode 0600, never over an existing
one) in the format all of them read (`tailctl.net.keyfile`).
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any

import numpy as np

from tailctl.cli import EXIT_FAULT, EXIT_OK, UsageError, config_from_args
from tailctl.config import N_CHANNELS, Config
from tailctl.net.client import TailClient
from tailctl.net.keyfile import KeyFileError, key_for, write_key
from tailctl.net.pacing import hold_for, paced
from tailctl.net.protocol import Command, Kind, max_count
from tailctl.ppc import trajectories as tr

DEFAULT_CHUNK = 25
SHAPES = ("circle", "hexagon", "square")


def _client(args: argparse.Namespace, cfg: Config) -> TailClient:
    port = args.port if args.port is not None else cfg.net.port
    timeout = getattr(args, "timeout", 1.0)
    return TailClient(args.host, port, key=key_for(cfg, args.key), timeout=timeout)


def _keygen(args: argparse.Namespace) -> int:
    try:
        path = write_key(args.file)
    except KeyFileError as exc:
        print(f"tailctl: {exc}", file=sys.stderr)
        return EXIT_FAULT
    print(
        f"wrote a new key to {path} (mode 600): set net.key_file to it in the daemon's "
        "config and give the senders a copy (tailctl send --key FILE)"
    )
    return EXIT_OK


def _resume_first(args: argparse.Namespace, client: TailClient) -> None:
    if args.resume:
        client.command(Command.RESUME)


def shape_path(args: argparse.Namespace, cfg: Config) -> np.ndarray:
    """The samples ``send <shape>`` streams: lead-in from rest, then the shape."""
    period = 1.0 / cfg.control.rate_hz
    centre = (float(args.centre[0]), float(args.centre[1]))
    reach = math.hypot(*centre) + args.radius
    if reach > cfg.net.workspace_radius_mm:
        raise UsageError(
            f"a {args.shape} of radius {args.radius:g} mm around ({centre[0]:g}, {centre[1]:g})"
            f" reaches {reach:g} mm, beyond net.workspace_radius_mm "
            f"{cfg.net.workspace_radius_mm:g}"
        )
    try:
        if args.shape == "circle":
            path = tr.circle(args.radius, args.speed, period, centre, args.repeat)
        else:
            sides = 6 if args.shape == "hexagon" else 4
            rotation = 0.0 if sides == 6 else 45.0
            if args.dwell > 0:
                path = tr.quasi_static_polygon(
                    sides,
                    args.radius,
                    args.speed,
                    args.dwell,
                    args.points_per_edge,
                    period,
                    centre,
                    args.repeat,
                    rotation,
                )
            else:
                path = tr.polygon(
                    sides, args.radius, args.speed, period, centre, args.repeat, rotation
                )
        path = np.vstack((path, path[:1]))  # end where it began
        lead = tr.line((0.0, 0.0), tuple(path[0]), args.speed, period)[:-1]
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return np.vstack((lead, path))


def _send_shape(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    chunk = _check_chunk(args.chunk)
    path = shape_path(args, cfg)
    period = 1.0 / cfg.control.rate_hz
    speeds = tr.path_speeds(path, period)
    print(
        f"{args.shape}: radius {args.radius:g} mm, {args.repeat}×, {len(path)} samples "
        f"({len(path) * period:.2f} s), max speed {speeds.max():.1f} mm/s",
        flush=True,
    )
    with _client(args, cfg) as client:
        _resume_first(args, client)
        sent = stream_targets(client, path, cfg.control.rate_hz, chunk)
    print(f"sent {sent} TARGET datagrams")
    return EXIT_OK


def stream_targets(client: TailClient, rows: np.ndarray, rate_hz: float, chunk: int) -> int:
    """On tick i send ``rows[i:i+chunk]``; returns the datagrams sent.

    The sample index follows the clock, so a late tick skips samples instead of slowing the
    shape down, and the last sample is always sent so the tail ends where the path does.
    """
    sent = 0
    i = -1
    start: float | None = None
    for t in paced(rate_hz):
        start = t if start is None else start
        i = max(i + 1, math.floor((t - start) * rate_hz))
        if i >= len(rows) - 1:
            break
        client.targets(rows[i : i + chunk])
        sent += 1
    client.targets(rows[-1:])
    return sent + 1


def _check_chunk(chunk: int) -> int:
    most = max_count(Kind.TARGET)
    if not 1 <= chunk <= most:
        raise UsageError(f"--chunk must be 1..{most} samples, got {chunk}")
    return chunk


def _hold(args: argparse.Namespace, kind: Kind, row: list[float], what: str) -> int:
    cfg = config_from_args(args)
    if args.seconds is not None and args.seconds < 0:
        raise UsageError("--for needs a duration of 0 s or more")
    with _client(args, cfg) as client:
        _resume_first(args, client)
        send = client.targets if kind is Kind.TARGET else client.pressure
        sent = 0
        if args.seconds is None:
            send([row])
            sent = 1
        else:
            for _ in hold_for(args.seconds, cfg.control.rate_hz):
                send([row])
                sent += 1
    print(f"{what}: sent {sent} {kind.name} datagram{'s' if sent != 1 else ''}")
    return EXIT_OK


def _send_point(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    r = math.hypot(args.y, args.z)
    if not (math.isfinite(r) and r <= cfg.net.workspace_radius_mm):
        raise UsageError(
            f"point ({args.y:g}, {args.z:g}) is {r:g} mm from the centre, beyond "
            f"net.workspace_radius_mm {cfg.net.workspace_radius_mm:g}"
        )
    return _hold(args, Kind.TARGET, [args.y, args.z], f"point ({args.y:g}, {args.z:g}) mm")


def _send_pressure(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    values = args.kpa
    if len(values) == 1:
        values = values * N_CHANNELS
    if len(values) != N_CHANNELS:
        raise UsageError(f"give 1 or {N_CHANNELS} pressures, got {len(values)}")
    lo, hi = cfg.limits.min_kpa, cfg.limits.max_kpa
    for k, v in enumerate(values):
        if not (math.isfinite(v) and lo <= v <= hi):
            raise UsageError(f"channel {k}: {v:g} kPa outside limits {lo:g}..{hi:g} kPa")
    shown = " ".join(f"{v:g}" for v in values)
    return _hold(args, Kind.PRESSURE, values, f"pressure [{shown}] kPa")


def _command(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    command = Command[args.command.upper()]
    with _client(args, cfg) as client:
        client.command(command)
        if args.no_wait:
            print(f"sent {command.name.lower()}")
            return EXIT_OK
        try:
            status = client.status()
        except TimeoutError as exc:
            print(f"tailctl: sent {command.name.lower()}, but {exc}", file=sys.stderr)
            return EXIT_FAULT
    print(f"sent {command.name.lower()}: daemon {_state(status)}")
    return EXIT_OK


def _state(status: dict[str, Any]) -> str:
    state = status.get("state", "?")
    reason = status.get("reason")
    return f"{state} ({reason})" if reason else str(state)


def _client_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default="127.0.0.1", help="daemon address (default 127.0.0.1)")
    parser.add_argument("--port", type=int, help="daemon UDP port (default: net.port)")
    parser.add_argument("--key", metavar="FILE", help="sign with this key file (net.key_file)")


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    send = sub.add_parser("send", help="send targets or set-points to the running daemon")
    what = send.add_subparsers(dest="what", metavar="WHAT")
    what.required = True

    def resume_option(parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--resume", action="store_true", help="send COMMAND resume first")

    p = what.add_parser("pressure", parents=[common], help="PRESSURE set-points (kPa abs)")
    p.add_argument("kpa", type=float, nargs="+", metavar="KPA", help="1 (all channels) or 10")
    p.add_argument("--for", dest="seconds", type=float, metavar="S", help="re-send each tick")
    resume_option(p)
    _client_options(p)
    p.set_defaults(func=_send_pressure)

    p = what.add_parser("point", parents=[common], help="one TARGET end-point (mm)")
    p.add_argument("y", type=float)
    p.add_argument("z", type=float)
    p.add_argument("--for", dest="seconds", type=float, metavar="S", help="re-send each tick")
    resume_option(p)
    _client_options(p)
    p.set_defaults(func=_send_point)

    for shape in SHAPES:
        p = what.add_parser(shape, parents=[common], help=f"stream a {shape} of TARGETs")
        p.set_defaults(func=_send_shape, shape=shape)
        radius = "radius" if shape == "circle" else "circumscribed radius"
        p.add_argument(
            "--radius", type=float, default=tr.DEFAULT_RADIUS_MM, help=f"{radius}, mm (default 60)"
        )
        p.add_argument(
            "--speed",
            type=float,
            default=tr.DEFAULT_SPEED_MM_S,
            help="end-point speed, mm/s (default 75)",
        )
        p.add_argument("--repeat", type=int, default=1, help="loops (default 1)")
        p.add_argument("--centre", type=float, nargs=2, default=(0.0, 0.0), metavar=("Y", "Z"))
        p.add_argument(
            "--chunk",
            type=int,
            default=DEFAULT_CHUNK,
            help=f"samples per datagram, look-ahead included (default {DEFAULT_CHUNK})",
        )
        if shape != "circle":
            p.add_argument(
                "--dwell",
                type=float,
                default=0.0,
                metavar="S",
                help="quasi-static: stop S seconds at points along each edge",
            )
            p.add_argument(
                "--points-per-edge",
                type=int,
                default=3,
                help="dwell points inside each edge (default 3, paper §IV.C)",
            )
        resume_option(p)
        _client_options(p)

    p = sub.add_parser(
        "keygen",
        help="write a new HMAC key file (mode 600) for net.key_file and tailctl send --key",
        description="Writes 32 random bytes as 64 hex digits and a newline to FILE, mode 600; "
        "an existing FILE is never overwritten (senders holding its key would be locked out).",
    )
    p.add_argument("file", metavar="FILE", help="the new key file")
    p.set_defaults(func=_keygen)

    p = sub.add_parser("command", parents=[common], help="send a COMMAND to the daemon")
    p.add_argument("command", choices=[c.name.lower() for c in Command])
    p.add_argument("--no-wait", action="store_true", help="do not ask for the state afterwards")
    p.add_argument("--timeout", type=float, default=1.0, metavar="S", help="reply timeout")
    _client_options(p)
    p.set_defaults(func=_command)
