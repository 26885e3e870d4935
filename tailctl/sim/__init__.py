"""Digital twin of the soft tail behind the mock buses: the CI test rig and the data source.

MuJoCo mechanics (6 × 40 mm links on 2-DOF bending joints, tendons for the 10 channels,
222.4 g, horizontal, gravity −Z), ISO 6358 pneumatics with valve dead times and a leak,
Prandtl–Ishlinskii hysteresis, SSC sensors through the mock AD7606s and a 120 Hz mocap
stream. Needs the ``sim`` extra (mujoco, numba, matplotlib).

Channels: 0–4 = segment 1 (proximal joints 1–3), 5–9 = segment 2 (distal joints 4–6);
channel ``5·s + j`` is the chamber at ``72°·j`` from +Y towards +Z. Tip Q = centre of the
distal end plate, reported as (y, z) mm in the tail-base frame (tail along −X, Z up).

Public API (others code against these names)::

    from tailctl.sim import SimRig, TailTwin, TwinParams, WallClockRunner

    rig = SimRig(cfg, params=TwinParams(), seed=0)   # mock_buses + twin + open_hardware
    rig.hardware.valves.write(states)                # the real drivers, byte-accurate
    rig.twin.step(0.02)                              # lock-step: deterministic, fast
    rig.hardware.read().kpa                          # sensors via AD7606 + PressureSensor
    rig.twin.time, rig.twin.pressures_kpa, rig.twin.tip_mm   # s, np[10] kPa, np[2] (y, z) mm
    rig.twin.on_mocap(lambda t, y, z: ...)           # 120 Hz frames, noise, latency
    saved = rig.twin.state(); rig.twin.restore(saved)
    with WallClockRunner(rig.twin):                  # paced thread for the real daemon
        ...

    TailTwin(cfg, buses: MockBuses, params=TwinParams(), seed=0) attaches to any MockBuses.

    rig = SimRig(cfg, base=MovingBase(cfg.mount, Sway("yaw", 13.0, 2.6, 3)))  # on a torso
    rig.twin.tip_world_mm; rig.twin.on_mocap(cb, frame="world")   # Q in the world frame

`TwinParams` documents every physical default; `randomised(params, rng, Randomisation())`
draws a sibling tail for domain randomisation (conductance, volume, stiffness, hysteresis,
dead time, supply pressure). Faults for HIL tests: ``plumbing`` (valve pair/sensor k piped to
chamber channel plumbing[k]) and ``leak_factor`` (per-chamber leak multiplier).

A second family, unlike the chain, sits behind the same buses: ``SimRig(cfg,
params=ContinuumParams())`` or ``continuum_tail(seed)`` gives a `ContinuumTail`
(constant-curvature segments, underdamped, Bouc–Wen hysteresis; `tailctl.sim.continuum`,
docs/plants.md). Both are a `tailctl.sim.plant.Plant`; ``--plant`` picks one on the verbs.
"""

from __future__ import annotations

import importlib
from typing import Any

# Loaded on first use, so `import tailctl.sim.params` needs neither mujoco nor numba.
_EXPORTS = {
    "ContinuumParams": "tailctl.sim.continuum_params",
    "ContinuumTail": "tailctl.sim.continuum",
    "MovingBase": "tailctl.sim.base",
    "Plant": "tailctl.sim.plant",
    "Randomisation": "tailctl.sim.params",
    "SimRig": "tailctl.sim.rig",
    "TailTwin": "tailctl.sim.twin",
    "TwinParams": "tailctl.sim.params",
    "TwinState": "tailctl.sim.twin",
    "WallClockRunner": "tailctl.sim.clock",
    "randomised": "tailctl.sim.params",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'tailctl.sim' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)
