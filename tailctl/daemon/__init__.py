"""The control daemon: one tick as a function of time, the deadline loop, the asyncio side.

Modules: `inputs` (slots the asyncio side fills), `tick` (`Daemon`: one tick, no clock),
`loop` (`DeadlineLoop`: the tick thread), `lockstep` (`LockStep`: a virtual clock),
`runtime` (`Runtime`: asyncio). The names below are re-exported here.

Three layers, on purpose:

* `Daemon.tick(now)` runs exactly one tick in the fixed order — read pressures → supervise →
  set-points → valve decisions → valve write → publish — for the time ``now`` (monotonic
  seconds). It owns no clock and never sleeps, so a lock-step driver can run the daemon and
  the twin as fast as the CPU allows (`LockStep`: data generation, closed-loop evaluation).
* `DeadlineLoop` calls the tick on absolute ``time.monotonic()`` deadlines from a dedicated
  thread: sleep to just before the deadline, spin the rest, skip (and count) deadlines that an
  overrun made impossible, never burst. Chosen by measurement (``tests/bench/wakeup.py``,
  50 Hz, the 2-core development machine): asyncio's timer woke 0.75 ms late at p50 and 3 ms
  at p99; a thread sleeping to the deadline 0.15 / 0.2 ms; sleeping to 0.3 ms before it and
  spinning 2 / 7 µs. SCHED_FIFO for this thread (``control.realtime_priority``) removes the
  multi-millisecond outliers the normal scheduler gives on a busy machine; the threads that
  share the GIL with it run FIFO 1 (`realtime`), or a process that preempts one of them
  while it holds the GIL delays the tick as much.
* `Runtime` is the asyncio side: the UDP server, telemetry, recorder, signals, sd_notify and
  lifecycle. It reaches the tick only through `Inputs`, whose slots hold the latest value,
  so the tick never waits for the network.

Lock-step use (no threads, no sleeping; ``step(dt)`` advances whatever is behind the buses)::

    rig = SimRig(cfg)                                  # mock buses + twin + real drivers
    daemon = Daemon(cfg, rig.hardware)
    steps = LockStep(daemon, rig.twin.step)
    daemon.inputs.put_command(Command.RESUME, steps.now)
    daemon.inputs.put_pressure(np.full(10, 120.0), steps.now)
    records = steps.run(seconds=2.0)                   # 100 `TickRecord`s

Set-points come from the source the newest input selected. PRESSURE rows (kind 5) are a plan
of set-points, row i for the i-th tick after the tick that takes it up; TARGET rows (and
TORSO angles, turned into targets by end-point compensation) feed a `TargetBuffer` that the
PPC pipeline (`SetpointPipeline`, e.g. `tailctl.ppc.Pipeline`) turns into set-points. Without
a pipeline, target input is refused and counted under ``no-ppc`` with the reason, and the
daemon stays in PRESSURE mode.
"""

from tailctl.daemon.inputs import Chunk, Inputs, SetpointPipeline, route
from tailctl.daemon.lockstep import LockStep
from tailctl.daemon.loop import SPIN_S, SWITCH_INTERVAL_S, DeadlineLoop, LoopStats
from tailctl.daemon.runtime import Runtime, recording_header
from tailctl.daemon.tick import NO_POINT, Daemon, TickRecord

__all__ = [
    "NO_POINT",
    "SPIN_S",
    "SWITCH_INTERVAL_S",
    "Chunk",
    "Daemon",
    "DeadlineLoop",
    "Inputs",
    "LockStep",
    "LoopStats",
    "Runtime",
    "SetpointPipeline",
    "TickRecord",
    "recording_header",
    "route",
]
