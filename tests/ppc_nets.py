"""Random-weight nets in the DESIGN §5 streaming form, exported by the tests themselves.

They stand in for trained models wherever a test needs real ONNX files with known shapes and
metadata in the `tailctl.ppc.metadata` format: the loader's validation, the pipeline's
arithmetic, the daemon's refusal of a bad model. Tiny sizes keep the tests fast.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from tailctl.learn import export as ex
from tailctl.learn.nets import NetSpec, build
from tailctl.ppc import metadata as md

torch.set_num_threads(1)

#: Normalisation the fake nets carry: pressures around 100 kPa, tip around 0 mm.
P_MEAN, P_STD = 100.0, 25.0
T_MEAN, T_STD = 0.0, 50.0
DP_MEAN, DP_STD = 0.0, 5.0


class StreamNet(nn.Module):
    """Normalise → LSTM|GRU → FC1 → FC2 → de-normalise, state in and out (paper Fig. 3)."""

    def __init__(self, meta: md.ModelMetadata) -> None:
        super().__init__()
        n_in, n_out = len(meta.inputs), len(meta.outputs)
        arch = meta.architecture
        self.cell = arch["cell"]
        rnn = nn.LSTM if self.cell == "lstm" else nn.GRU
        self.rnn = rnn(n_in, arch["hidden"], batch_first=True)
        self.fc1 = nn.Linear(arch["hidden"], arch["fc1"])
        self.fc2 = nn.Linear(arch["fc1"], n_out)
        for key in ("input_mean", "input_std", "output_mean", "output_std"):
            self.register_buffer(key, torch.tensor(meta.normalisation[key], dtype=torch.float32))

    def forward(self, x, h0, c0=None):  # type: ignore[no-untyped-def]
        xn = (x - self.input_mean) / self.input_std
        if self.cell == "lstm":
            out, (h1, c1) = self.rnn(xn, (h0, c0))
        else:
            out, h1 = self.rnn(xn, h0)
        y = self.fc2(self.fc1(out)) * self.output_std + self.output_mean
        return (y, h1, c1) if self.cell == "lstm" else (y, h1)


def _norm(name: str) -> dict:
    ins, outs = md.feature_names(name)
    stats = {
        "p": (P_MEAN, P_STD),
        "y": (T_MEAN, T_STD),
        "z": (T_MEAN, T_STD),
        "e": (T_MEAN, T_STD),
        "d": (DP_MEAN, DP_STD),
    }

    def mean_std(names: list[str]) -> tuple[list[float], list[float]]:
        # Slightly different per feature so a swapped or truncated vector is detectable.
        m = [stats[n[0]][0] + 0.5 * k for k, n in enumerate(names)]
        s = [stats[n[0]][1] + 0.25 * k for k, n in enumerate(names)]
        return m, s

    im, isd = mean_std(ins)
    om, osd = mean_std(outs)
    return {
        "in_graph": True,
        "input_mean": im,
        "input_std": isd,
        "output_mean": om,
        "output_std": osd,
    }


def metadata(name: str, hidden: int, fc1: int, cell: str = "lstm") -> md.ModelMetadata:
    ins, outs = md.feature_names(name)
    states = ["h0", "c0"] if cell == "lstm" else ["h0"]
    rmse = {k: 1.0 for k in md.rmse_keys(name)}
    return md.ModelMetadata(
        name=name,
        role=f"test net {name}",
        architecture={"cell": cell, "hidden": hidden, "fc1": fc1, "dropout": 0.5, "layers": 1},
        inputs=ins,
        outputs=outs,
        onnx={
            "stream": f"{name}.onnx",
            "sequence": f"{name}.seq.onnx",
            "opset": 17,
            "stream_inputs": ["x", *states],
            "stream_outputs": ["y", *[s.replace("0", "1") for s in states]],
            "sha256": {},
        },
        state={"initial": "zeros", "shape": [1, 1, hidden]},
        normalisation=_norm(name),
        sample_period_s=md.SAMPLE_PERIOD_S,
        lookahead=md.IKP_LOOKAHEAD if name == "ikp" else 0,
        data={"fingerprint": "sha256:test", "train_sets": [], "test_sets": [], "source": "test"},
        train_rmse=rmse,
        test_rmse=rmse,
        test_rmse_sets=[rmse],
        command="tests/ppc_nets.py",
        created="2026-01-01T00:00:00Z",
        tailctl_version="test",
        torch_version=torch.__version__,
    )


def export_net(
    directory: Path,
    name: str,
    hidden: int = 8,
    fc1: int = 6,
    cell: str = "lstm",
    seed: int = 0,
    flat: bool = False,
) -> md.ModelMetadata:
    """Write ``<name>.onnx``, ``<name>.seq.onnx`` and ``<name>.json`` with random weights
    (``flat``: a read-out of zero weights, so the outputs never move with the inputs)."""
    torch.manual_seed(seed)
    meta = metadata(name, hidden, fc1, cell)
    net = StreamNet(meta).eval()
    if flat:
        with torch.no_grad():
            net.fc2.weight.zero_()
    n_in = len(meta.inputs)
    state = torch.zeros(1, 1, hidden)
    states = (state, state) if cell == "lstm" else (state,)
    names_in = meta.onnx["stream_inputs"]
    names_out = meta.onnx["stream_outputs"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for form, steps, axes in (
            ("stream", 1, None),
            ("sequence", 5, {"x": {1: "T"}, "y": {1: "T"}}),
        ):
            torch.onnx.export(
                net,
                (torch.zeros(1, steps, n_in), *states),
                str(directory / meta.onnx[form]),
                input_names=names_in,
                output_names=names_out,
                dynamic_axes=axes,
                opset_version=17,
                dynamo=False,
            )
    for form in ("stream", "sequence"):
        f = meta.onnx[form]
        meta.onnx["sha256"][f] = md.sha256_file(directory / f)
    meta.write(directory)
    return meta


def export_set(
    directory: Path, sizes: dict[str, tuple[int, int]] | None = None, seed: int = 0
) -> Path:
    """The standard nets, the estimator among them (tiny unless ``sizes`` says otherwise), into
    ``directory``."""
    directory.mkdir(parents=True, exist_ok=True)
    sizes = sizes or {}
    for k, name in enumerate(md.NAMES):
        hidden, fc1 = sizes.get(name, (8, 6))
        export_net(directory, name, hidden, fc1, "gru" if name == "ik_gru" else "lstm", seed + k)
    return directory


def export_seqnet(directory: Path, spec: NetSpec, seed: int = 0) -> Path:
    """An FK as the trainer's `SeqNet` with ``spec``'s front end (play operators, linear path)
    and cell, random weights, written by the trainer's exporter into ``directory``."""
    rng = np.random.default_rng(seed)
    x = P_MEAN + rng.normal(0.0, P_STD, (200, 10))
    y = rng.normal(T_MEAN, T_STD, (200, 2))
    torch.manual_seed(seed)
    net = build("fk", x, y, spec)
    with torch.no_grad():
        for p in net.parameters():  # outputs of about their std: tens of mm
            p.normal_(0.0, p.shape[-1] ** -0.5)
    rmse = {"y_mm": 1.0, "z_mm": 1.0}
    ex.export(net, "fk", directory, x[:50], {"fingerprint": "sha256:test"}, rmse, [rmse], "test")
    return directory


#: Paper Table I sizes, for latency measurements.
TABLE_I = {
    "fk": (164, 70),
    "ik": (160, 196),
    "ikp": (160, 196),
    "pcomp": (128, 64),
    "ik_gru": (160, 196),
    "estimator": (164, 70),
}
