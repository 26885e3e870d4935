"""Streaming execution: one run() per tick, recurrent state carried from tick to tick.

A session whose graph has state inputs (``h0``, ``c0`` …) and matching state outputs
(``h1``, ``c1`` …) is stepped with `StreamingSession.step`; the state outputs of one call
become the state inputs of the next, so a tick costs one LSTM step instead of re-running a
window. `reset` returns the state to zeros, as the nets were trained to start.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import onnxruntime as ort


class StreamingSession:
    """Steps an onnxruntime session, feeding its state outputs back as its state inputs."""

    def __init__(
        self,
        session: ort.InferenceSession,
        states: Mapping[str, str],
        state_shapes: Mapping[str, Sequence[int]],
        outputs: Sequence[str],
    ) -> None:
        """``states`` maps each state input to the output that carries it to the next tick."""
        self.session = session
        self._state_in = list(states)
        self._fetch = [*outputs, *states.values()]
        self._n_out = len(outputs)
        self._zeros = {k: np.zeros(state_shapes[k], dtype=np.float32) for k in self._state_in}
        self._feed: dict[str, np.ndarray] = {}
        self.reset()

    def reset(self) -> None:
        self._feed = {k: v.copy() for k, v in self._zeros.items()}

    def step(self, inputs: Mapping[str, np.ndarray]) -> list[np.ndarray]:
        """Run one tick; returns the non-state outputs in the order given at construction."""
        self._feed.update(inputs)
        result = self.session.run(self._fetch, self._feed)
        for name, value in zip(self._state_in, result[self._n_out :], strict=True):
            self._feed[name] = value
        return result[: self._n_out]

    def state(self) -> dict[str, np.ndarray]:
        """A copy of the current recurrent state (for tests and for saving a run)."""
        return {k: self._feed[k].copy() for k in self._state_in}
