"""Model metadata: the `<name>.json` that travels with every exported network (DESIGN §5).

This module is the contract between the training pipeline (`tailctl.learn`) and the runtime
(`tailctl.ppc`): it is plain JSON + numpy, no torch, so the runtime may read it on the Pi.

Files per network ``<name>`` in a models directory::

    <name>.onnx        streaming form: one tick per run()
    <name>.seq.onnx    full-sequence form: any number of ticks per run() (batch use, eval)
    <name>.json        this metadata

Names: ``fk`` (pressures → tip), ``ik`` (tip → pressures), ``ikp`` (tip 10 ticks ahead →
pressures), ``pcomp`` (tip error → pressure correction), ``ik_gru`` (IK with a GRU cell).

ONNX graphs (opset in ``onnx.opset``), all float32, batch 1:

* streaming, LSTM: inputs ``x[1,1,F]``, ``h0[1,1,S]``, ``c0[1,1,S]`` → outputs ``y[1,1,O]``,
  ``h1[1,1,S]``, ``c1[1,1,S]``; feed ``h1``/``c1`` back as the next tick's ``h0``/``c0``.
  S = H + M (``state.shape``): the cell's H and the front end's memory M (see architecture),
  opaque to a runtime.
* streaming, GRU: inputs ``x``, ``h0`` → outputs ``y``, ``h1`` (no cell state).
* sequence: the same names, but ``x[1,T,F]`` and ``y[1,T,O]`` with T dynamic; ``h1``/``c1``
  are the state after the last step, so a sequence run can be continued by streaming.
* The state starts at zeros (``state.initial == "zeros"``), after a reset too.
* Physical units in and out: normalisation is **inside the graph** (``normalisation.in_graph``
  is true); the runtime must not apply it again. The mean/std are given so a runtime or a
  test can check a graph against its metadata.

JSON keys (``format == "tailctl-model/1"``)::

    format          "tailctl-model/1"
    name            "fk" | "estimator" | "ik" | "ikp" | "pcomp" | "ik_gru" ("estimator": an FK
                    kept for the tip estimate from measured pressures, see `tailctl.ppc.pipeline`)
    role            what the net maps, one line of prose
    architecture    {"cell": "lstm"|"gru", "hidden": H, "fc1": N, "dropout": 0.5, "layers": 1,
                     "play": [r…], "taps": D}: play-operator half-widths (input-std units)
                    of the Prandtl–Ishlinskii front end, [] for none; with K of them on F
                    inputs the front end keeps its P = K·F outputs as state; D > 0: a
                    linear path, a causal FIR of D ticks on the cell's F + P inputs added
                    to the output, keeping the last D − 1 of them (M = (D − 1)·(F + P)
                    numbers, the play outputs among them) as state; 0 for none, then
                    M = P (`tailctl.learn.nets`); "unseen_weight": the IK family's loss
                    weight on the pressure directions the tip does not show (1: plain MSE;
                    absent in files made before it existed; `tailctl.learn.observable`)
    inputs          list of feature names in order, length F, e.g. FK ["p0_kpa", …, "p9_kpa"]
                    (kPa abs, channel k), IK/IKP ["y_mm", "z_mm"], P-comp ["ey_mm", "ez_mm"]
                    (target minus FK estimate)
    outputs         list of output names in order, length O: FK ["y_mm", "z_mm"], IK/IKP
                    ["p0_kpa", …, "p9_kpa"], P-comp ["dp0_kpa", …, "dp9_kpa"]
                    (any channel count N ≥ 1: p0_kpa … p{N-1}_kpa; the file format does not
                    fix N, the valve bank that runs the PPC does, and checks it there)
    onnx            {"stream": "<name>.onnx", "sequence": "<name>.seq.onnx", "opset": int,
                     "stream_inputs": ["x","h0","c0"], "stream_outputs": ["y","h1","c1"],
                     "sha256": {"<file>": hex digest}}   (GRU: no c0/c1)
    state           {"initial": "zeros", "shape": [1, 1, H + M]}
    normalisation   {"in_graph": true, "input_mean": [F], "input_std": [F],
                     "output_mean": [O], "output_std": [O]}
    sample_period_s 0.02 (one tick; the net was trained at this rate)
    lookahead       ticks: 0 for fk/ik/pcomp/ik_gru; 10 for ikp, meaning at tick i the input
                    is the target for tick i + 10 and the output is the set-point for tick i
                    (trained on the prediction data set: P_i paired with T_{i+10})
    data            {"fingerprint": "sha256:…", "train_sets": [...], "test_sets": [...],
                     "source": free text (e.g. "twin, domain-randomised")}
    train_rmse      FK {"y_mm", "z_mm"}; IK/IKP/ik_gru {"kpa"} (streaming evaluation);
                    P-comp {"y_mm", "z_mm"}: the tip it leaves through the FK on its own
                    trajectories ({"kpa"} in files made before 2026-12-24)
    test_rmse       same keys, mean over the test sets
    test_rmse_sets  list of per-test-set dicts with the same keys
    baseline        the linear FIR the net was scored against on the same split
                    (`tailctl.learn.baseline`): {"kind": "fir", "taps": int, "inputs": what
                    its history is of, "test_rmse": {same keys}, "test_rmse_sets": [...],
                    "ratio": {key: net test RMSE / FIR test RMSE}}; {} in files made
                    before the baseline existed (P-comp's FIR maps its input history, the
                    tip error, to ΔP, fitted through the FK on P-comp's own split).
                    IK family, also "unseen_kpa": the test pressures' spread along the
                    directions the tip does not show (the floor of an IK that guesses their
                    mean), and, when an FK was at hand, "task_space": {"through": "fk",
                    "net_mm", "fir_mm", "recorded_mm": {"y_mm", "z_mm"}, "ratio"}: the tip
                    error the FK gives the net's, the FIR's and the recorded pressures.
    command         the exact command line that produced the files
    created         ISO-8601 UTC; tailctl_version; torch_version

`ModelMetadata` below reads and validates this format; `feature_names` gives the standard
names so every producer and consumer spells them alike.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "tailctl-model/1"
N_CHANNELS = 10
SAMPLE_PERIOD_S = 0.02
IKP_LOOKAHEAD = 10
NAMES = ("fk", "estimator", "ik", "ikp", "pcomp", "ik_gru")
#: Nets mapping pressures to the tip: the chain's FK and the estimator.
FK_NAMES = ("fk", "estimator")


class MetadataError(ValueError):
    """A model metadata file that is missing, malformed or inconsistent; names the file."""


def pressure_names(prefix: str = "p", n: int = N_CHANNELS) -> list[str]:
    return [f"{prefix}{k}_kpa" for k in range(n)]


def feature_names(name: str, n_channels: int = N_CHANNELS) -> tuple[list[str], list[str]]:
    """(input names, output names) of a standard network on ``n_channels`` pressures."""
    tip = ["y_mm", "z_mm"]
    p = pressure_names(n=n_channels)
    table = {
        "fk": (p, tip),
        "estimator": (p, tip),
        "ik": (tip, p),
        "ikp": (tip, p),
        "ik_gru": (tip, p),
        "pcomp": (["ey_mm", "ez_mm"], pressure_names("dp", n_channels)),
    }
    if name not in table:
        raise MetadataError(f"unknown network name {name!r} (expected one of {NAMES})")
    return table[name]


def rmse_keys(name: str) -> tuple[str, ...]:
    """The FKs are scored by the tip they predict, P-comp by the tip it leaves through the FK
    (it is trained on that, `tailctl.learn.pcomp`), the IK family in kPa."""
    return ("y_mm", "z_mm") if name in (*FK_NAMES, "pcomp") else ("kpa",)


#: P-comps exported before 2026-12-24 were fitted to ΔP targets and report kPa.
LEGACY_RMSE_KEYS = {"pcomp": ("kpa",)}


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass(frozen=True)
class ModelMetadata:
    name: str
    role: str
    architecture: dict[str, Any]
    inputs: list[str]
    outputs: list[str]
    onnx: dict[str, Any]
    state: dict[str, Any]
    normalisation: dict[str, Any]
    sample_period_s: float
    lookahead: int
    data: dict[str, Any]
    train_rmse: dict[str, float]
    test_rmse: dict[str, float]
    test_rmse_sets: list[dict[str, float]]
    command: str
    created: str
    tailctl_version: str
    torch_version: str
    # Optional on read: models exported before the baseline existed still load.
    baseline: dict[str, Any] = field(default_factory=dict)
    format: str = field(default=FORMAT)

    @property
    def cell(self) -> str:
        return str(self.architecture["cell"])

    @property
    def hidden(self) -> int:
        return int(self.architecture["hidden"])

    @property
    def state_size(self) -> int:
        """H + M: the cell's state and the front end's memory (see architecture)."""
        n_play = len(self.inputs) * len(self.architecture.get("play", []))
        taps = int(self.architecture.get("taps", 0))
        memory = (taps - 1) * (len(self.inputs) + n_play) if taps else n_play
        return self.hidden + memory

    @property
    def channels(self) -> int:
        """Pressure channels: FK's inputs, every other net's outputs."""
        return len(self.inputs if self.name in FK_NAMES else self.outputs)

    def norm(self, key: str) -> np.ndarray:
        return np.asarray(self.normalisation[key], dtype=np.float64)

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)

    def write(self, directory: Path) -> Path:
        path = Path(directory) / f"{self.name}.json"
        path.write_text(self.to_json() + "\n")
        return path

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "<metadata>") -> ModelMetadata:
        if d.get("format") != FORMAT:
            raise MetadataError(f"{where}: format is {d.get('format')!r}, expected {FORMAT!r}")
        names = {f for f in cls.__dataclass_fields__}
        missing = sorted(names - d.keys() - {"baseline"})
        if missing:
            raise MetadataError(f"{where}: missing keys {missing}")
        meta = cls(**{k: d[k] for k in names if k in d})
        meta.validate(where)
        return meta

    @classmethod
    def read(cls, path: str | Path) -> ModelMetadata:
        p = Path(path)
        try:
            d = json.loads(p.read_text())
        except (OSError, ValueError) as exc:
            raise MetadataError(f"{p}: {exc}") from exc
        if not isinstance(d, dict):
            raise MetadataError(f"{p}: top level is not an object")
        return cls.from_dict(d, str(p))

    def validate(self, where: str = "<metadata>") -> None:
        """Internal consistency (names, sizes, normalisation lengths); not the ONNX graph."""
        if self.name not in NAMES:
            raise MetadataError(f"{where}: name {self.name!r} not one of {NAMES}")
        if self.cell not in ("lstm", "gru"):
            raise MetadataError(f"{where}: architecture.cell {self.cell!r} not lstm|gru")
        if self.channels < 1:
            raise MetadataError(f"{where}: no pressure channels")
        want_in, want_out = feature_names(self.name, self.channels)
        if self.inputs != want_in or self.outputs != want_out:
            raise MetadataError(
                f"{where}: features {self.inputs} -> {self.outputs}, "
                f"expected {want_in} -> {want_out}"
            )
        n_in, n_out = len(self.inputs), len(self.outputs)
        for key, n in (
            ("input_mean", n_in),
            ("input_std", n_in),
            ("output_mean", n_out),
            ("output_std", n_out),
        ):
            values = self.normalisation.get(key)
            if not isinstance(values, list) or len(values) != n:
                raise MetadataError(f"{where}: normalisation.{key} must list {n} numbers")
            if key.endswith("std") and min(values) <= 0:
                raise MetadataError(f"{where}: normalisation.{key} has a non-positive entry")
        if self.state.get("shape") != [1, 1, self.state_size]:
            raise MetadataError(f"{where}: state.shape must be [1, 1, {self.state_size}]")
        expected_lookahead = IKP_LOOKAHEAD if self.name == "ikp" else 0
        if self.lookahead != expected_lookahead:
            raise MetadataError(f"{where}: lookahead of {self.name} must be {expected_lookahead}")
        state_names = ["h0", "c0"] if self.cell == "lstm" else ["h0"]
        if self.onnx.get("stream_inputs") != ["x", *state_names]:
            raise MetadataError(f"{where}: onnx.stream_inputs must be {['x', *state_names]}")
        keys = rmse_keys(self.name)
        legacy = LEGACY_RMSE_KEYS.get(self.name)
        if legacy is not None and set(legacy) <= set(self.test_rmse):
            keys = legacy
        for key in keys:
            if key not in self.test_rmse:
                raise MetadataError(f"{where}: test_rmse lacks {key!r}")

    def check_files(self, directory: str | Path) -> None:
        """Both ONNX files exist and match the digests recorded at export."""
        for key in ("stream", "sequence"):
            path = Path(directory) / self.onnx[key]
            if not path.is_file():
                raise MetadataError(f"{path}: missing (listed in {self.name}.json)")
            want = self.onnx.get("sha256", {}).get(self.onnx[key])
            if want is not None and sha256_file(path) != want:
                raise MetadataError(f"{path}: sha256 differs from {self.name}.json")
