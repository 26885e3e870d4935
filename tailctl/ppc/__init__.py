"""Pressure predictive control at run time: exported nets in, set-points out, every tick.

Modules (imported on demand, so ``tailctl.ppc.trajectories`` stays light for clients):

- `models`     onnxruntime sessions (1 thread, sequential, no spinning) checked against the
               ``<name>.json`` metadata; `ModelError` names the file and the fault
- `stream`     one run() per tick with the recurrent state carried (`StreamingSession`)
- `lean`       the exporter's graphs folded to RNN → MatMul → Add
- `chain`      IK → FK → P-comp for one tick, as separate sessions or one fused graph
- `linear`     the ridge-regression baseline (``models/linear.json``)
- `pipeline`   `Pipeline`: modes, look-ahead, clipping, resets, FK estimate — the daemon's
               `SetpointPipeline`; `open_pipeline(dir, mode, min_kpa, max_kpa)`
- `evaluate`, `scoring`, `report`   `tailctl eval`: FK-simulation and closed loop on the twin
- `latency`    `tailctl bench ppc`: streaming vs the paper's 100-sample window
- `demo`       `tailctl demo`: the daemon on the twin, shapes streamed over UDP
- `trajectories`  target shapes (circle, hexagon, square, quasi-static, random curves)
"""
