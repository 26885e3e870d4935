"""The paper's §III.D as one run: FK, IK, IKP, IK-GRU from the data set, then ΔP targets and
P-comp, each net saved as a checkpoint in a run folder that `export_run` turns into ONNX.

A checkpoint (``<run>/<name>.pt``) holds the weights, sizes, normalisation, the streaming
RMSE on the training sets and on each test set, the data fingerprint and the command line,
i.e. everything the metadata needs, so export is a separate, repeatable step.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tailctl.learn import dataset as dsmod
from tailctl.learn import export as exmod
from tailctl.learn import observable, pcomp
from tailctl.learn.baseline import FIR_TAPS, Fir, fit_fir, rmse_per_output
from tailctl.learn.nets import DEFAULT, NetSpec, SeqNet, build
from tailctl.learn.train import TrainConfig, fit, stream_rmse
from tailctl.ppc.metadata import rmse_keys

Log = Callable[[str], None]
#: Fine-tuning's rate, as a fraction of the net's own: it refines a solution (measured in
#: docs/results.md, *Choosing the constants*: 3 sets of a held-out tail).
FINE_TUNE_LR = 0.3
RECORDED_NETS = ("fk", "estimator", "ik", "ikp", "ik_gru")
IK_FAMILY = ("ik", "ikp", "ik_gru")
ALL_NETS = (*RECORDED_NETS, "pcomp")
VAL_FRACTION = 0.15


@dataclasses.dataclass(frozen=True)
class PcompConfig:
    trajectories: int = 200
    ticks: int = 960
    test_fraction: float = 0.1
    # The tail's valve limits (kPa), widened per channel to every recorded pressure, so a data
    # set in other units is never clamped to a range it never reached.
    p_limits: tuple[float, float] = (40.0, 210.0)
    through_fk: pcomp.ThroughFk = dataclasses.field(default_factory=pcomp.ThroughFk)
    dp_std_fraction: float = 0.1


def rmse_dict(name: str, err_rms: np.ndarray) -> dict[str, float]:
    """Per-output RMSE → the metadata keys: the tip per axis (the FKs, and P-comp scored by
    the tip it leaves through the FK), pressure nets over all channels."""
    if rmse_keys(name) == ("y_mm", "z_mm"):
        return {"y_mm": float(err_rms[0]), "z_mm": float(err_rms[1])}
    return {"kpa": float(np.sqrt(np.mean(err_rms**2)))}


def _pooled_rmse(net: SeqNet, pairs: Sequence[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """RMSE per output over several whole sequences, each run from the zero state."""
    sq = [stream_rmse(net, x, y) ** 2 * len(x) for x, y in pairs]
    return np.sqrt(np.sum(sq, axis=0) / sum(len(x) for x, _ in pairs))


def fir_baseline(
    name: str,
    fir: Fir,
    test_pairs: Sequence[tuple[np.ndarray, np.ndarray]],
    net_test_sets: Sequence[dict[str, float]],
) -> dict[str, Any]:
    """The linear FIR on the net's own input history (fitted on the net's training split),
    scored on each of the net's test sets."""
    sets = [rmse_dict(name, rmse_per_output(fir.predict(x), y)) for x, y in test_pairs]
    return baseline_entry(name, "history of the net's inputs, 0.64 s", sets, net_test_sets)


def baseline_entry(
    name: str,
    inputs: str,
    fir_sets: Sequence[dict[str, float]],
    net_test_sets: Sequence[dict[str, float]],
) -> dict[str, Any]:
    """A net's ``baseline`` metadata: its FIR's test figures per set, their mean, and the
    net's mean over the FIR's, per key."""
    keys = rmse_keys(name)
    fir_mean = {k: float(np.mean([s[k] for s in fir_sets])) for k in keys}
    net_mean = {k: float(np.mean([s[k] for s in net_test_sets])) for k in keys}
    return {
        "kind": "fir",
        "taps": FIR_TAPS,
        "inputs": inputs,
        "test_rmse": fir_mean,
        "test_rmse_sets": list(fir_sets),
        "ratio": {k: net_mean[k] / fir_mean[k] for k in keys},
    }


def versus_baseline(name: str, info: dict[str, Any]) -> str:
    """One line: the net's test RMSE beside the FIR's and their ratio, per output."""
    base = info["baseline"]
    parts = []
    for k in rmse_keys(name):
        net = float(np.mean([s[k] for s in info["test_rmse_sets"]]))
        parts.append(
            f"{k} net {net:.3g} vs FIR {base['test_rmse'][k]:.3g} (ratio {base['ratio'][k]:.2f})"
        )
    return f"{name}: test " + ", ".join(parts)


def ik_floor_line(name: str, baseline: dict[str, Any]) -> str:
    """One line: the floor of an IK's pressure RMSE, and its pressures in task space."""
    line = f"{name}: floor {baseline['unseen_kpa']:.3g} kPa (the pressures the tip does not show)"
    ts = baseline.get("task_space")
    if ts is None:
        return line + "; no FK to score the tip through"
    net, fir, ratio = ts["net_mm"], ts["fir_mm"], ts["ratio"]
    return (
        f"{line}; tip through the FK net {net['y_mm']:.3g} / {net['z_mm']:.3g} mm vs FIR "
        f"{fir['y_mm']:.3g} / {fir['z_mm']:.3g} (ratio {ratio['y_mm']:.2f} / {ratio['z_mm']:.2f})"
    )


def save_checkpoint(path: Path, net: SeqNet, info: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(
        {
            "spec": dataclasses.asdict(net.spec),
            "state_dict": net.state_dict(),
            "n_in": net.n_in,
            "n_out": net.n_out,
            **info,
        },
        tmp,
    )
    tmp.replace(path)


def _run_fk(run: Path) -> SeqNet | None:
    path = run / "fk.pt"
    return load_checkpoint(path)[0] if path.is_file() else None


def load_checkpoint(path: Path) -> tuple[SeqNet, dict[str, Any]]:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no checkpoint (train that net first)")
    ck = torch.load(path, weights_only=False)
    spec = NetSpec(**{**ck["spec"], "play": tuple(ck["spec"].get("play", ()))})
    zeros_in, zeros_out = np.zeros(ck["n_in"]), np.zeros(ck["n_out"])
    net = SeqNet(spec, zeros_in, np.ones(ck["n_in"]), zeros_out, np.ones(ck["n_out"]))
    net.load_state_dict(ck["state_dict"])
    net.eval()
    return net, ck


def fine_tuning(
    cfg: TrainConfig, start: SeqNet | None, name: str, x: np.ndarray, y: np.ndarray
) -> TrainConfig:
    """The training config for a net that starts from ``start`` (None: from scratch), which
    must take this data's inputs and outputs."""
    if start is None:
        return cfg
    if (start.n_in, start.n_out) != (x.shape[1], y.shape[1]):
        raise dsmod.DatasetError(
            f"{name}: the net to fine-tune maps {start.n_in} → {start.n_out} features, this "
            f"data set {x.shape[1]} → {y.shape[1]}"
        )
    return dataclasses.replace(cfg, lr=cfg.lr or start.spec.lr * FINE_TUNE_LR, keep_start=True)


def data_info(ds: dsmod.Dataset) -> dict[str, Any]:
    return {
        "fingerprint": ds.fingerprint(),
        "train_sets": [ds.sets[i].name for i in ds.train],
        "test_sets": [ds.sets[i].name for i in ds.test],
        "source": ds.source,
    }


def _recorded(ds: dsmod.Dataset, idx: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """Pressures and tip of the sets ``idx``, concatenated."""
    return (
        np.concatenate([ds.sets[i].kpa for i in idx]),
        np.concatenate([ds.sets[i].tip for i in idx]),
    )


def ik_loss_weight(net: SeqNet, kpa: np.ndarray, tip: np.ndarray) -> np.ndarray | None:
    """An IK-family net's loss matrix (`tailctl.learn.observable`) in its normalised outputs,
    from the training sets' pressures and tip, or None for plain MSE."""
    if net.spec.unseen_weight >= 1.0:
        return None
    basis = observable.tip_directions(kpa, tip, net.y_std.double().numpy())
    return observable.loss_matrix(basis, net.spec.unseen_weight)


def task_space(
    name: str, net: SeqNet, fir: Fir, fk: SeqNet, ds: dsmod.Dataset, train_kpa: np.ndarray
) -> dict[str, Any]:
    """An IK's pressures scored where they matter: the tip the FK puts them at against the
    recorded tip of the same tick, per test set, for the net and the FIR (pressures clipped
    to the range of ``train_kpa``), beside the FK's own error on the recorded pressures."""
    lo, hi = train_kpa.min(axis=0), train_kpa.max(axis=0)
    sets: dict[str, list[dict[str, float]]] = {"net": [], "fir": [], "recorded": []}
    for i in ds.test:
        x, p_rec = dsmod.pairs(name, ds.sets[i])
        tip = ds.sets[i].tip[: len(x)]
        for key, p in (("net", net.run(x)), ("fir", fir.predict(x)), ("recorded", p_rec)):
            reached = fk.run(np.clip(p, lo, hi))
            sets[key].append(rmse_dict("fk", rmse_per_output(reached, tip)))
    mean = {
        k: {a: float(np.mean([s[a] for s in v])) for a in ("y_mm", "z_mm")} for k, v in sets.items()
    }
    return {
        "through": "fk",
        "net_mm": mean["net"],
        "fir_mm": mean["fir"],
        "recorded_mm": mean["recorded"],
        "ratio": {a: mean["net"][a] / mean["fir"][a] for a in ("y_mm", "z_mm")},
    }


def train_recorded(
    name: str,
    ds: dsmod.Dataset,
    run: Path,
    cfg: TrainConfig,
    command: str,
    spec: NetSpec | None = None,
    log: Log = print,
    start: SeqNet | None = None,
    fk: SeqNet | None = None,
) -> dict[str, Any]:
    """Train one of FK / IK / IKP / IK-GRU on the data set; save ``run/<name>.pt``.
    With ``start`` (`tailctl.learn.warmstart`), fine-tune that net (its sizes and
    normalisation) instead of a new one. An IK-family net is also scored in task space
    through ``fk`` (default: the run's FK checkpoint, when there is one)."""
    train_pairs = [dsmod.pairs(name, ds.sets[i]) for i in ds.train]
    test_pairs = [dsmod.pairs(name, ds.sets[i]) for i in ds.test]
    parts = [dsmod.split_validation(x, y, VAL_FRACTION) for x, y in train_pairs]
    fit_pairs = [p[0] for p in parts]
    # Validation: each set's last part, run as the continuation of the whole set.
    val_from = [len(p[0][0]) for p in parts]
    torch.manual_seed(cfg.seed)
    net = start or build(
        name,
        np.concatenate([x for x, _ in fit_pairs]),
        np.concatenate([y for _, y in fit_pairs]),
        spec or DEFAULT[name],
    )
    cfg = fine_tuning(cfg, start, name, *fit_pairs[0])
    recorded = _recorded(ds, ds.train) if name in IK_FAMILY else None
    weight = None if recorded is None else ik_loss_weight(net, *recorded)
    if weight is not None:
        log(
            f"{name}: loss weight {net.spec.unseen_weight:g} on the pressure directions the "
            "tip does not show"
        )
    hist = fit(net, fit_pairs, train_pairs, cfg, log, name, val_from, weight)
    test_sets = [rmse_dict(name, stream_rmse(net, x, y)) for x, y in test_pairs]
    fir = fit_fir(train_pairs)
    baseline = fir_baseline(name, fir, test_pairs, test_sets)
    if recorded is not None:
        tip_basis = observable.tip_directions(*recorded)
        mean = np.concatenate([y for _, y in train_pairs]).mean(axis=0)
        baseline["unseen_kpa"] = observable.unseen_spread(
            [y for _, y in test_pairs], mean, tip_basis
        )
        judge = fk if fk is not None else _run_fk(run)
        if judge is not None:
            baseline["task_space"] = task_space(name, net, fir, judge, ds, recorded[0])
    info = {
        "name": name,
        "train_rmse": rmse_dict(name, _pooled_rmse(net, train_pairs)),
        "test_rmse_sets": test_sets,
        "baseline": baseline,
        "data": data_info(ds),
        "command": command,
        "x_check": test_pairs[0][0][:200],
        "history": dataclasses.asdict(hist),
    }
    save_checkpoint(run / f"{name}.pt", net, info)
    log(f"{name}: train {info['train_rmse']}  test {info['test_rmse_sets']}")
    log(versus_baseline(name, info))
    if "unseen_kpa" in baseline:
        log(ik_floor_line(name, baseline))
    return info


def train_pcomp(
    ds: dsmod.Dataset,
    run: Path,
    cfg: TrainConfig,
    pcfg: PcompConfig,
    command: str,
    spec: NetSpec | None = None,
    log: Log = print,
    start: SeqNet | None = None,
    fk: SeqNet | None = None,
) -> dict[str, Any]:
    """P-comp and its FIR, each fitted through the frozen FK (``fk``, default the run's) on
    the IK of ``run``'s trajectories (`tailctl.learn.pcomp`), fine-tuning ``start`` if given."""
    if fk is None:
        fk, _ = load_checkpoint(run / "fk.pt")
    ik, _ = load_checkpoint(run / "ik.pt")
    kpa, tips = _recorded(ds, ds.train)
    ws = pcomp.Workspace.from_tips(tips)
    trajs = pcomp.make_trajectories(pcfg.trajectories, pcfg.ticks, ws, seed=cfg.seed)
    limits = (
        torch.as_tensor(np.minimum(pcfg.p_limits[0], kpa.min(axis=0)), dtype=torch.float32),
        torch.as_tensor(np.maximum(pcfg.p_limits[1], kpa.max(axis=0)), dtype=torch.float32),
    )
    log(
        f"pcomp: {pcfg.trajectories} trajectories x {pcfg.ticks} ticks; workspace centre "
        f"({ws.centre[0]:.1f}, {ws.centre[1]:.1f}) mm, r {ws.radius_mm:.0f} mm"
    )
    s = pcomp.ik_streams(fk, ik, trajs)
    n = len(trajs.targets)
    n_test = max(1, round(n * pcfg.test_fraction))
    n_val = max(1, round(n * pcfg.test_fraction))
    order = np.random.default_rng([cfg.seed, 11]).permutation(n)
    test_i, val_i, fit_i = order[:n_test], order[n_test : n_test + n_val], order[n_test + n_val :]
    through = dataclasses.replace(
        pcfg.through_fk,
        seed=cfg.seed,
        max_epochs=min(cfg.max_epochs, pcfg.through_fk.max_epochs),
        max_seconds=min(cfg.max_seconds or math.inf, pcfg.through_fk.max_seconds),
        p_limits=limits,
    )
    torch.manual_seed(cfg.seed)
    if start is not None:
        fine_tuning(cfg, start, "pcomp", s.error[0].numpy(), s.p_md[0].numpy())  # checks sizes
        net = start
        through = dataclasses.replace(through, lr=through.lr * FINE_TUNE_LR)
    else:
        net = compensator_net(s, spec or DEFAULT["pcomp"], pcfg.dp_std_fraction)
    fir = pcomp.FirCompensator(FIR_TAPS, net.x_mean, net.x_std, net.y_std)
    pcomp.fit_through_fk(fir, fir, fk, s, fit_i, val_i, through, log, label="pcomp FIR")
    hist = pcomp.fit_through_fk(net, pcomp.net_compensator(net), fk, s, fit_i, val_i, through, log)

    def mm(idx: np.ndarray, comp: pcomp.Compensator | None) -> dict[str, float]:
        return rmse_dict("pcomp", pcomp.tracking_mm(fk, s, idx, comp, through))

    test_sets = [mm(test_i, pcomp.net_compensator(net))]
    fir_sets = [mm(test_i, fir)]
    ik_only = mm(test_i, None)
    info = {
        "name": "pcomp",
        "train_rmse": mm(fit_i, pcomp.net_compensator(net)),
        "test_rmse_sets": test_sets,
        "baseline": baseline_entry(
            "pcomp",
            "history of the tip error E_T, 0.64 s; fitted through the FK as the net",
            fir_sets,
            test_sets,
        ),
        "data": {
            **data_info(ds),
            "trajectories": n,
            "ticks": pcfg.ticks,
            "test_trajectories": int(n_test),
            "fk_sim": {"ik_only_mm": ik_only, "fir_mm": fir_sets[0], "ppc_mm": test_sets[0]},
        },
        "command": command,
        "x_check": s.error[test_i[0], :200].double().numpy(),
        "history": dataclasses.asdict(hist),
    }
    save_checkpoint(run / "pcomp.pt", net, info)
    log(
        f"pcomp: the tip through the FK, test: IK alone y_mm {ik_only['y_mm']:.3g}, "
        f"z_mm {ik_only['z_mm']:.3g}"
    )
    log(versus_baseline("pcomp", info))
    return info


def compensator_net(s: pcomp.Streams, spec: NetSpec, dp_std_fraction: float) -> SeqNet:
    """A fresh P-comp whose output starts at zero (no compensation), normalised on E_T and,
    there being no ΔP data, on a fraction of each channel's spread in the IK's pressures."""
    error = s.error.reshape(-1, s.error.shape[-1]).double().numpy()
    p_std = s.p_md.reshape(-1, s.p_md.shape[-1]).double().numpy().std(axis=0)
    net = SeqNet(
        spec,
        error.mean(axis=0),
        np.maximum(error.std(axis=0), 1e-3),
        np.zeros(len(p_std)),
        np.maximum(dp_std_fraction * p_std, 1e-3),
    )
    torch.nn.init.zeros_(net.fc2.weight)
    torch.nn.init.zeros_(net.fc2.bias)
    return net


def export_run(run: Path, out: Path, names: Sequence[str], log: Log = print) -> list[Path]:
    """Every named checkpoint of ``run`` → ONNX (both forms) + metadata in ``out``."""
    written = []
    for name in names:
        net, ck = load_checkpoint(run / f"{name}.pt")
        meta = exmod.export(
            net,
            name,
            out,
            ck["x_check"],
            ck["data"],
            ck["train_rmse"],
            ck["test_rmse_sets"],
            ck["command"],
            ck.get("baseline"),
        )
        keys = rmse_keys(name)
        log(
            f"exported {name}: {out / meta.onnx['stream']} (+ .seq.onnx, .json); test "
            + ", ".join(f"{k} {meta.test_rmse[k]:.2f}" for k in keys)
        )
        written.append(out / f"{name}.json")
    return written
