"""Pressure predictive control at run time: exported nets in, set-points out, every tick.

This is runtime code (core dependencies only); training lives in `tailctl.learn`, evaluation
in `tailctl.evaluation`, and neither is imported from here. Modules (imported on demand, so
``tailctl.ppc.trajectories`` stays light for clients):

- `metadata`   the ``<name>.json`` model-file format and its checks (shared with `learn`)
- `models`     onnxruntime sessions (1 thread, sequential, no spinning) checked against the
               metadata; `ModelError` names the file and the fault
- `stream`     one run() per tick with the recurrent state carried (`StreamingSession`)
- `lean`       the exporter's graphs folded to RNN → MatMul → Add
- `chain`      IK → FK → P-comp for one tick, as separate sessions or one fused graph
- `linear`     the ridge-regression baseline (``models/linear.json``), loaded and applied
- `feedback`   task-space feedback: the chain identified online from the tip, its inversion
- `laps`       learning per lap on a repeating path: period detection, per-phase corrections
- `feedback_state`  the feedback's model of the tail kept across starts (a state file)
- `pipeline`   `Pipeline`: modes, look-ahead, clipping, resets, FK estimate — the daemon's
               `SetpointPipeline`; `open_pipeline(dir, mode, min_kpa, max_kpa)`
- `trajectories`  target shapes (circle, hexagon, square, quasi-static, random curves, a
                  path that never repeats)
"""
