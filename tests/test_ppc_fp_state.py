"""Loading and stepping the PPC leaves the calling thread's floating-point state alone.

onnxruntime can set flush-to-zero on the thread that runs a session; in the daemon that is
the thread that loads the models, and in the tests every later test in the process.
"""

from __future__ import annotations

import sys

import numpy as np

from tailctl.config import load
from tailctl.ppc.pipeline import pipeline_from_config


def subnormals_survive() -> bool:
    half_of_smallest_normal = sys.float_info.min / np.float64(2.0)
    return bool(half_of_smallest_normal > 0.0)


def test_pipeline_keeps_subnormal_floats() -> None:
    assert subnormals_survive()
    pipeline = pipeline_from_config(load(None))
    ahead = np.array([12.0, -4.0])  # the target `lookahead` ticks on
    for tick in range(5):
        pipeline.step(tick, np.array([10.0, -5.0]), ahead)
        pipeline.estimate(np.full(10, 101.325))
    assert subnormals_survive()
