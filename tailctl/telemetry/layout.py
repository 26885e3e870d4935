"""The Foxglove layout a lab starts from (`tailctl viz layout > tailctl.json`, then Foxglove →
Layouts → Import): pressure vs set-point per channel, valve drive, Y and Z against the target
over time, the Y–Z path, the state timeline and the loop's lateness and drops.

Panels are Foxglove's own (``Plot``, ``StateTransitions``); message paths name the topics of
`tailctl.telemetry.channels` (``/tail/pressure.kpa[3]``). An XY plot is a ``Plot`` whose x
axis is another field of the same message (``xAxisVal: custom``).
"""

from __future__ import annotations

from typing import Any

from tailctl.telemetry.channels import N_CHANNELS


def _path(value: str) -> dict[str, Any]:
    return {"value": value, "enabled": True, "timestampMethod": "receiveTime"}


def _plot(title: str, paths: list[str], x_path: str | None = None) -> dict[str, Any]:
    config: dict[str, Any] = {
        "title": title,
        "paths": [_path(p) for p in paths],
        "showLegend": True,
        "legendDisplay": "floating",
        "showXAxisLabels": True,
        "showYAxisLabels": True,
        "isSynced": x_path is None,
        "xAxisVal": "timestamp" if x_path is None else "custom",
    }
    if x_path is None:
        config["followingViewWidth"] = 30
    else:
        config["xAxisPath"] = {"value": x_path, "enabled": True}
    return config


def _split(panels: list[Any], direction: str) -> Any:
    """Equal panes: a binary tree of splits, as Foxglove stores a mosaic."""
    if len(panels) == 1:
        return panels[0]
    half = len(panels) // 2
    return {
        "first": _split(panels[:half], direction),
        "second": _split(panels[half:], direction),
        "direction": direction,
        "splitPercentage": round(100 * half / len(panels), 2),
    }


def layout() -> dict[str, Any]:
    """The layout as Foxglove's JSON (the shape its Layouts → Export writes)."""
    config: dict[str, Any] = {}
    for k in range(N_CHANNELS):
        config[f"Plot!ch{k}"] = _plot(
            f"channel {k}: kPa vs set-point",
            [f"/tail/pressure.kpa[{k}]", f"/tail/setpoint.kpa[{k}]"],
        )
    config["Plot!valves"] = _plot(
        "valve drive (+1 inflate, -1 deflate)",
        [f"/tail/valves.drive[{k}]" for k in range(N_CHANNELS)],
    )
    for axis in ("y", "z"):
        config[f"Plot!{axis}"] = _plot(
            f"{axis.upper()} vs target (mm)",
            [f"/tail/target.{axis}", f"/tail/tip.estimate.{axis}", f"/tail/mocap.{axis}"],
        )
    config["Plot!path_target"] = _plot("Y-Z path: target", ["/tail/target.z"], "/tail/target.y")
    config["Plot!path_fk"] = _plot(
        "Y-Z path: FK estimate", ["/tail/tip.estimate.z"], "/tail/tip.estimate.y"
    )
    config["Plot!path_mocap"] = _plot("Y-Z path: mocap", ["/tail/mocap.z"], "/tail/mocap.y")
    config["StateTransitions!state"] = {
        "paths": [_path("/tail/state.name")],
        "isSynced": True,
    }
    config["Plot!loop"] = _plot(
        "loop lateness (µs) and drops",
        ["/tail/loop.lateness_us", "/tail/drops.net", "/tail/drops.telemetry"],
    )
    half = N_CHANNELS // 2  # a column per segment: proximal 0-4, distal 5-9
    channels = _split(
        [
            _split([f"Plot!ch{k}" for k in range(half)], "column"),
            _split([f"Plot!ch{k}" for k in range(half, N_CHANNELS)], "column"),
        ],
        "row",
    )
    tip = _split(["Plot!y", "Plot!z"], "column")
    paths = _split(["Plot!path_target", "Plot!path_fk", "Plot!path_mocap"], "column")
    status = _split(["StateTransitions!state", "Plot!valves", "Plot!loop"], "column")
    return {
        "configById": config,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": _split([channels, tip, paths, status], "row"),
    }
