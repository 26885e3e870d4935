"""The asyncio side of a running daemon: the UDP server, telemetry, recorder, signals, sd_notify,
the feedback's state file and lifecycle. It reaches the tick only through `Inputs`, so the tick
never waits for the network or the disk."""

from __future__ import annotations

import asyncio
import gc
import signal
import sys
import threading
import time
from collections.abc import Callable
from contextlib import suppress
from typing import TYPE_CHECKING, Any

import structlog

from tailctl.config import Config, ConfigError, to_dict
from tailctl.control.safety import State, Transition
from tailctl.control.torso import TorsoCompensation
from tailctl.daemon.inputs import SetpointPipeline, route
from tailctl.daemon.loop import SWITCH_INTERVAL_S, DeadlineLoop
from tailctl.daemon.realtime import SHARED_PRIORITY, share_realtime
from tailctl.daemon.tick import Daemon, TickRecord
from tailctl.hal.rig import Hardware
from tailctl.net.protocol import Command, Kind, Message, Telemetry
from tailctl.telemetry import logs
from tailctl.telemetry.channels import Clock
from tailctl.telemetry.foxglove import FoxgloveServer
from tailctl.telemetry.publisher import TelemetryPublisher, age_ms, telemetry_flags
from tailctl.telemetry.recorder import Recorder
from tailctl.telemetry.retention import MB
from tailctl.telemetry.sdnotify import Notifier

if TYPE_CHECKING:
    from tailctl.ppc.feedback_state import FeedbackMemory

log = structlog.get_logger("tailctl.daemon")
#: How often what the feedback learned is written to its state file while running (and at
#: stop): a power cut loses at most this much learning; two fsyncs on an SD card are cheap.
SAVE_EVERY_S = 30.0


class Runtime:
    """asyncio side of a running daemon: network, telemetry, recorder, signals, systemd."""

    def __init__(
        self,
        cfg: Config,
        hardware: Hardware,
        *,
        pipeline: SetpointPipeline | None = None,
        ppc_unavailable: str | None = None,
        recorder: Recorder | None = None,
        notifier: Notifier | None = None,
        viz_default: bool = False,
        memory: FeedbackMemory | None = None,
    ) -> None:
        """``viz_default``: whether the live view runs when ``viz.enabled`` is null;
        ``memory``: the feedback's state file (`tailctl.ppc.feedback_state`), loaded at start
        and on resume, saved every `SAVE_EVERY_S` and at stop."""
        from tailctl.net.server import NetServer

        self.cfg = cfg
        self.daemon = Daemon(
            cfg,
            hardware,
            pipeline=pipeline,
            on_tick=self._on_tick,
            on_transition=self._on_transition,
        )
        if pipeline is None and ppc_unavailable:
            self.daemon.inputs.ppc_unavailable = ppc_unavailable
        self.recorder = recorder
        self.memory = memory
        self.notifier = notifier or Notifier()
        self.torso = TorsoCompensation(
            cfg.mount, cfg.net.workspace_radius_mm, 1.0 / cfg.control.rate_hz
        )
        self.server = NetServer(cfg, on_message=self._on_message, status=self.status)
        self.publisher: TelemetryPublisher | None = None
        self.viz_wanted = viz_default if cfg.viz.enabled is None else cfg.viz.enabled
        self.viz: FoxgloveServer | None = None
        self.viz_error = ""
        self.loop_thread = DeadlineLoop(
            self.daemon, on_overrun=self._on_overrun, on_exit=self._on_loop_exit
        )
        self._done: asyncio.Event | None = None
        self._aio: asyncio.AbstractEventLoop | None = None
        self.exit_reason = ""

    # ---- tick thread callbacks (cheap, non-blocking)

    def _on_tick(self, record: TickRecord) -> None:
        recorder, viz = self.recorder, self.viz
        if viz is not None and not viz.clients:
            viz = None  # a live view nobody watches costs the tick nothing
        queue = self.daemon.inputs.mocap_queue
        if recorder is None and viz is None:
            queue.clear()  # samples nobody takes now are stale for whoever comes later
        else:
            while queue:
                at, yz = queue.popleft()
                if recorder is not None:
                    recorder.mocap_row(at, yz)
                if viz is not None:
                    viz.offer_mocap(at, yz)
            row = self.row(record)
            if recorder is not None:
                recorder.tick_row(**row)
            if viz is not None:
                viz.offer(row)
        if self.publisher is not None:
            self.publisher.publish(self.telemetry(record))
        if record.healthy:
            self.notifier.healthy_tick(record.t)

    def row(self, record: TickRecord) -> dict[str, Any]:
        """The tick's row for the recorder and the live view (`tailctl.telemetry.channels`)."""
        publisher = self.publisher
        return {
            "t": record.t,
            "tick": record.tick,
            "kpa": record.kpa,
            "setpoint": record.setpoints,
            "valves": record.valves,
            "target": record.target,
            "state": int(record.state),
            "mocap": record.mocap,
            "estimate": record.estimate,
            "reason": record.reason,
            "lateness_us": self.daemon.loop.last_lateness_s * 1e6,
            "skipped": self.daemon.loop.skipped,
            "net_drops": self.server.gate.total_dropped,
            "telemetry_drops": 0 if publisher is None else publisher.dropped,
        }

    def telemetry(self, record: TickRecord) -> Telemetry:
        loop = self.daemon.loop
        stale = record.state is State.HOLD and record.reason.startswith("targets stale")
        return Telemetry(
            tick=record.tick,
            state=int(record.state),
            flags=telemetry_flags(
                stale,
                record.sensor_fault,
                record.bus_error,
                record.mode == "target",
                record.feedback,
            ),
            target_age_ms=age_ms(record.t, record.input_at),
            valve_bits=record.valves,
            measured_kpa=record.kpa,
            setpoint_kpa=record.setpoints,
            target=record.target,
            estimate=record.estimate,
            lateness_us=loop.last_lateness_s * 1e6,
            overruns=loop.skipped,
            net_drops=self.server.gate.total_dropped,
            reason=record.reason,
        )

    def _on_transition(self, tr: Transition) -> None:
        log.info("state", old=tr.old.name, new=tr.new.name, reason=tr.reason, t=round(tr.t, 4))
        self.notifier.status(f"{tr.new.name}: {tr.reason}")

    def _on_overrun(
        self, missed: int, over_s: float, late_s: float, stages: tuple[float, ...]
    ) -> None:
        """What the tick was doing when it ran late (the stages' wall times)."""
        read, decide, write, publish = (round(s * 1e6) for s in stages)
        log.warning(
            "tick.overrun",
            skipped=missed,
            over_us=round(over_s * 1e6),
            started_late_us=round(late_s * 1e6),
            read_us=read,
            supervise_decide_us=decide,
            write_us=write,
            publish_us=publish,
        )

    def _on_loop_exit(self) -> None:
        if self._aio is not None and self._done is not None:
            self._aio.call_soon_threadsafe(self._done.set)

    # ---- asyncio thread

    def _on_message(self, msg: Message, source: tuple[str, int], now: float) -> None:
        if (
            self.memory is not None
            and msg.kind is Kind.COMMAND
            and msg.body is Command.RESUME
            and self.daemon.supervisor.state is not State.RUN
        ):
            # Before the command reaches the tick: a state file put there while paused is
            # handed over for the reset that the resume makes.
            self.memory.reload_if_changed()
        route(self.daemon.inputs, self.torso, msg, now)

    def status(self) -> dict[str, Any]:
        """Counters for STATUS replies and `tailctl status` (kept small: one datagram)."""
        d = self.daemon
        latest = d.latest
        lat = d.loop.lateness_us()
        out: dict[str, Any] = {
            "state": d.supervisor.state.name,
            "reason": d.supervisor.reason,
            "mode": d.inputs.mode,
            "ticks": d.ticks,
            "rate_hz": self.cfg.control.rate_hz,
            "overruns": d.loop.overruns,
            "skipped": d.loop.skipped,
            "lateness_us": {k: round(v, 1) for k, v in lat.items()},
            "valve_switches": d.controller.switches.tolist(),
            "refused": dict(d.inputs.refused),
            "ppc": d.inputs.ppc_unavailable or "ready",
            "feedback": self._feedback_status(),
            "trips": d.supervisor.trips,
            "gaps": {
                "bridged": d.supervisor.gaps_bridged,
                "longest_ms": round(d.supervisor.longest_gap_s * 1000, 1),
            },
            "publish_errors": d.publish_errors,
            "sched": self.loop_thread.sched,
            "transitions": [
                {"t": round(tr.t, 3), "to": tr.new.name, "reason": tr.reason[:80]}
                for tr in list(d.supervisor.transitions)[-4:]
            ],
        }
        if latest is not None:
            out["kpa"] = [round(float(v), 2) for v in latest.kpa]
            out["valves"] = latest.valves
        if self.publisher is not None:
            out["telemetry"] = {"sent": self.publisher.sent, "dropped": self.publisher.dropped}
        if self.viz is not None:
            out["viz"] = self.viz.status()
        elif self.viz_error:
            out["viz"] = {"error": self.viz_error}
        if self.recorder is not None:
            out["recorder"] = recorder_status(self.recorder)
        return out

    def view_status(self) -> dict[str, Any]:
        """The live view's ``/tail/daemon`` message: the state and the recorder's disk."""
        sup = self.daemon.supervisor
        recorder = None if self.recorder is None else recorder_status(self.recorder, full=True)
        return {"state": sup.state.name, "reason": sup.reason, "recorder": recorder}

    def _feedback_status(self) -> dict[str, Any]:
        """The configured setting, what is in effect, and the identified model of the chain."""
        latest = self.daemon.latest
        pipeline = self.daemon.pipeline
        model = getattr(pipeline, "feedback", None)
        in_effect = "off" if latest is None else latest.feedback
        if latest is not None and model is not None:
            in_effect = model.learns_from  # … and whether from the frames or the estimate
        out: dict[str, Any] = {"setting": self.cfg.ppc.feedback, "in_effect": in_effect}
        estimator = getattr(pipeline, "estimator", None)
        if estimator is not None:
            out["estimator"] = estimator  # the net the estimate comes from
            error = getattr(pipeline, "estimator_error", None)
            if error:
                out["estimator_error"] = error
            error = getattr(pipeline, "reach_error", None)
            if error:
                out["reach_error"] = error  # aims stay within the IK's bound
        if model is not None:
            out.update(model.figures())
            memory = self.memory
            out["state"] = (
                {"loaded": False, "why": "not kept"} if memory is None else memory.status()
            )
        return out

    async def _keep_state(self, memory: FeedbackMemory) -> None:
        """Save what the feedback learned every `SAVE_EVERY_S`, in a worker thread: an fsync
        on a slow card must not hold up the datagrams this thread serves."""
        while True:
            await asyncio.sleep(SAVE_EVERY_S)
            await asyncio.to_thread(memory.save)

    async def run(self) -> int:
        """Serve until SIGTERM/SIGINT (exit 0) or a failed tick loop (exit 1)."""
        self._aio = asyncio.get_running_loop()
        self._done = asyncio.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            self._aio.add_signal_handler(sig, self.daemon.inputs.request_stop, sig.name)
        try:
            await self.server.start()
        except OSError as exc:
            net = self.cfg.net
            raise ConfigError(
                "net.port", f"cannot listen on {net.bind}:{net.port}: {exc.strerror or exc}"
            ) from exc
        self.publisher = TelemetryPublisher(
            self.cfg.net.telemetry, self.server.key, extra=self.server.subscribers
        )
        if self.viz_wanted:
            await self._start_viz()
        log.info(
            "daemon.start",
            rate_hz=self.cfg.control.rate_hz,
            backend=self.cfg.hardware.backend,
            ppc=self.daemon.inputs.ppc_unavailable or "ready",
            recording=None if self.recorder is None else str(self.recorder.path),
        )
        memory = self.memory
        if memory is not None:
            memory.load()  # before the tick runs: it starts from what was learned
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        unshare = self._share_realtime()
        gc.collect()
        gc.freeze()
        self.loop_thread.start()
        saver = None if memory is None else asyncio.create_task(self._keep_state(memory))
        try:
            await self._done.wait()
        finally:
            # Cancelled (the program around us is unwinding): the tick must still shut the
            # valves and end, or the join below waits for a loop that never stops.
            self.daemon.inputs.request_stop("runtime cancelled")
            for sig in (signal.SIGTERM, signal.SIGINT):
                self._aio.remove_signal_handler(sig)
            if saver is not None:
                saver.cancel()
                with suppress(asyncio.CancelledError):
                    await saver
            self.loop_thread.join()
            unshare()
            if memory is not None and memory.save():
                log.info("feedback.state_saved", path=str(memory.path))
            self.server.close()
            self.publisher.close()
            if self.viz is not None:
                await self.viz.close()
            gc.unfreeze()
        error = self.loop_thread.error
        if error is not None:
            log.error("daemon.failed", error=f"{type(error).__name__}: {error}")
            self.notifier.stopping(f"tick loop failed: {error}")
            return 1
        self.exit_reason = self.daemon.supervisor.reason
        self.notifier.stopping(self.exit_reason)
        log.info(
            "daemon.stop",
            reason=self.exit_reason,
            ticks=self.daemon.ticks,
            valves=self.daemon.hw.valves.bits,
        )
        return 0

    def _share_realtime(self) -> Callable[[], None]:
        """The threads that share the GIL with a real-time tick run real-time too (below it):
        this one (asyncio), the recorder's writer and the log writer."""
        if not self.cfg.control.realtime_priority:
            return lambda: None
        writer = logs.writer()
        restore, refused = share_realtime(
            [
                threading.current_thread(),
                None if self.recorder is None else self.recorder.thread,
                None if writer is None else writer.thread,
            ]
        )
        if refused is not None:
            log.warning("daemon.realtime_refused", priority=SHARED_PRIORITY, error=refused)
        return restore

    async def _start_viz(self) -> None:
        """The live view is a convenience: if it cannot listen, the daemon runs without it."""
        viz = self.cfg.viz
        server = FoxgloveServer(
            viz.bind,
            viz.port,
            Clock(time.time(), time.monotonic()),
            max_clients=viz.max_clients,
            client_buffer_kb=viz.client_buffer_kb,
            update_hz=viz.update_hz,
            metadata={"rate_hz": f"{self.cfg.control.rate_hz:g}"},
            status=self.view_status,
        )
        try:
            await server.start()
        except OSError as exc:
            self.viz_error = f"cannot listen on {viz.bind}:{viz.port}: {exc.strerror or exc}"
            log.warning("viz.unavailable", reason=self.viz_error)
            return
        self.viz = server


def recorder_status(recorder: Recorder, full: bool = False) -> dict[str, Any]:
    """The recorder's state and its disk, from what the writer thread last measured (no I/O
    here: this runs on the asyncio thread for STATUS and on the live view's flush). ``full``
    adds the folder and the cap: the live view has room, a STATUS reply (one datagram, near
    its 1472 bytes on a busy daemon) has not."""
    out: dict[str, Any] = {
        "state": recorder.state,
        "path": str(recorder.path),
        "chunks": recorder.chunks_written,
        "error": None if recorder.error is None else str(recorder.error),
    }
    disk = recorder.disk
    if disk is not None:
        free = disk.free_bytes
        out["free_mb"] = None if free is None else round(free / MB, 1)
        out["used_mb"] = round(disk.used_bytes / MB, 1)
        out["deleted"] = disk.deleted
        if full:
            out["dir"] = str(disk.root)
            out["max_mb"] = round(disk.policy.max_bytes / MB, 1) if disk.retain else None
    return out


def recording_header(cfg: Config) -> dict[str, Any]:
    return {
        "config": to_dict(cfg),
        "states": {s.name: int(s) for s in State},
        "rate_hz": cfg.control.rate_hz,
    }
