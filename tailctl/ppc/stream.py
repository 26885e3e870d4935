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
    """Steps an onnxruntime session, feeding its state outputs back as its state inputs.

    With static float shapes (the streaming export) every input, output and state lives in
    a buffer bound to the session once (two bindings whose state buffers swap roles each
    tick), so a tick allocates nothing inside onnxruntime: measured here, 37 µs median and
    ~105 µs p99 for the fused PPC against 57 / 185 µs with a feed dictionary.
    """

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
        self._outputs = list(outputs)
        self._fetch = [*outputs, *states.values()]
        self._n_out = len(outputs)
        self._zeros = {k: np.zeros(state_shapes[k], dtype=np.float32) for k in self._state_in}
        self._feed: dict[str, np.ndarray] = {}
        args = {a.name: a for a in (*session.get_inputs(), *session.get_outputs())}
        self._bound = all(
            args[n].type == "tensor(float)" and all(isinstance(d, int) for d in args[n].shape)
            for n in args
        )
        if self._bound:
            self._bind(states, args)
        self.reset()

    def _bind(self, states: Mapping[str, str], args: Mapping[str, ort.NodeArg]) -> None:
        def buffer(name: str) -> np.ndarray:
            return np.zeros(args[name].shape, dtype=np.float32)

        def attach(io: ort.IOBinding, name: str, array: np.ndarray, output: bool) -> None:
            bind = io.bind_output if output else io.bind_input
            bind(name, "cpu", 0, np.float32, list(array.shape), array.ctypes.data)

        inputs = [a.name for a in self.session.get_inputs() if a.name not in states]
        self._in = {n: buffer(n) for n in inputs}
        self._out = {n: buffer(n) for n in self._outputs}
        self._state = {k: (buffer(k), buffer(k)) for k in self._state_in}
        self._io = []
        for phase in (0, 1):
            io = self.session.io_binding()
            for name, array in self._in.items():
                attach(io, name, array, output=False)
            for name, array in self._out.items():
                attach(io, name, array, output=True)
            for name, carried in states.items():
                attach(io, name, self._state[name][phase], output=False)
                attach(io, carried, self._state[name][1 - phase], output=True)
            self._io.append(io)
        self._phase = 0

    def reset(self) -> None:
        if self._bound:
            for pair in self._state.values():
                for array in pair:
                    array.fill(0.0)
            self._phase = 0
        else:
            self._feed = {k: v.copy() for k, v in self._zeros.items()}

    def step(self, inputs: Mapping[str, np.ndarray]) -> list[np.ndarray]:
        """Run one tick; returns the non-state outputs in the order given at construction."""
        if not self._bound:
            self._feed.update(inputs)
            result = self.session.run(self._fetch, self._feed)
            for name, value in zip(self._state_in, result[self._n_out :], strict=True):
                self._feed[name] = value
            return result[: self._n_out]
        for name, value in inputs.items():
            self._in[name][...] = value
        self.session.run_with_iobinding(self._io[self._phase])
        self._phase ^= 1
        return [self._out[n].copy() for n in self._outputs]

    def state(self) -> dict[str, np.ndarray]:
        """A copy of the current recurrent state (for tests and for saving a run)."""
        if self._bound:
            return {k: pair[self._phase].copy() for k, pair in self._state.items()}
        return {k: self._feed[k].copy() for k in self._state_in}
