"""Config: embedded defaults per DESIGN §3, round trip, and key-path errors."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import yaml

from tailctl.cli import main
from tailctl.config import Config, ConfigError, dump, from_dict, load, to_dict


def test_defaults_describe_the_pi_wiring() -> None:
    cfg = load(None)
    assert cfg.i2c.bus == 1
    assert (cfg.valves.inflate_address, cfg.valves.deflate_address) == (0x20, 0x21)
    assert cfg.valves.active_low
    assert [(p.inflate, p.deflate) for p in cfg.valves.map] == [(k, k) for k in range(10)]
    assert [(d.bus, d.cs) for d in cfg.adc.devices] == [(0, 0), (0, 1)]
    assert cfg.adc.range_v == 5.0
    assert [(s.device, s.channel) for s in cfg.sensors.map] == [(k // 8, k % 8) for k in range(10)]
    assert (cfg.sensors.full_scale_kpa, cfg.sensors.supply_v) == (413.685, 5.0)
    assert (cfg.limits.min_kpa, cfg.limits.max_kpa) == (40.0, 210.0)


def test_dump_is_accepted_back_unchanged(tmp_path: Path) -> None:
    cfg = load(None)
    path = tmp_path / "tailctl.yaml"
    path.write_text(dump(cfg))
    again = load(path)
    assert to_dict(again) == to_dict(cfg)


def _with(path: list[str | int], value: object) -> dict:
    data = copy.deepcopy(to_dict(Config()))
    node = data
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return data


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (
            _with(["valves", "map", 3, "inflate"], 17),
            "valves.map[3].inflate: pin 17 out of range 0..15",
        ),
        ({"valves": {"colour": "red"}}, "valves.colour: unknown key"),
        ({"vlaves": {}}, "vlaves: unknown key"),
        ({"i2c": {"bus": "one"}}, "i2c.bus: expected an integer, got 'one'"),
        ({"valves": {"active_low": 1}}, "valves.active_low: expected true or false, got 1"),
        ({"limits": {"max_kpa": 900}}, "limits.max_kpa: kPa 900 out of range 0..500"),
        (
            {"valves": {"inflate_address": 0x30}},
            "valves.inflate_address: address 0x30 out of range",
        ),
        ({"adc": {"range_v": 7.5}}, "adc.range_v: 7.5 is not one of: 5.0, 10.0"),
        ({"control": {"rate_hz": float("nan")}}, "control.rate_hz: expected a finite number"),
        (
            _with(["valves", "map", 4, "inflate"], 2),
            "valves.map[4].inflate: pin 2 of expander 0x20 is already valves.map[2].inflate",
        ),
        (
            _with(["sensors", "map", 9], {"device": 0, "channel": 0}),
            "sensors.map[9]: device 0 channel 0 is already sensors.map[0]",
        ),
        (
            _with(["valves", "map", 0, "deflate"], 10),
            "valves.map[0].deflate: pin 10 of expander 0x21 is already adc.convst",
        ),
        (
            {"limits": {"min_kpa": 150, "max_kpa": 120}},
            "limits: min_kpa 150 must be below max_kpa 120",
        ),
        ({"mount": {"predict_ms": -5}}, "mount.predict_ms: ms -5 out of range 0..1000"),
        ({"mount": {"rate_window_ms": 5}}, "mount.rate_window_ms: ms 5 out of range 20..2000"),
    ],
)
def test_errors_name_the_key_path(data: dict, message: str) -> None:
    with pytest.raises(ConfigError) as err:
        from_dict(data)
    assert str(err.value).startswith(message)


def test_inflate_and_deflate_of_one_channel_on_one_pin() -> None:
    # One expander for both roles: channel 5's two valves may not share a pin.
    data = _with(["valves", "deflate_address"], 0x20)
    data["adc"]["convst"]["address"] = 0x20
    data["adc"]["convst"]["pin"] = 15
    for k in range(5):
        data["valves"]["map"][k]["deflate"] = 10 + k
    data["valves"]["map"][5]["deflate"] = 5
    with pytest.raises(
        ConfigError,
        match=r"valves.map\[5\].deflate: pin 5 of expander 0x20 is already valves.map\[5\].inflate",
    ):
        from_dict(data)


def test_config_check_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good = tmp_path / "good.yaml"
    good.write_text(dump(load(None)))
    assert main(["config", "check", str(good)]) == 0
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(_with(["valves", "map", 3, "inflate"], 17)))
    assert main(["config", "check", str(bad)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["tailctl: config error: valves.map[3].inflate: pin 17 out of range 0..15"]
    broken = tmp_path / "broken.yaml"
    broken.write_text("valves: [1, 2\n")
    assert main(["config", "check", str(broken)]) == 1
    assert "not valid YAML at line" in capsys.readouterr().err
    assert main(["config", "check", str(tmp_path / "missing.yaml")]) == 1
    assert "cannot read config" in capsys.readouterr().err


def test_config_show_defaults_is_checkable(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["config", "show", "--defaults"]) == 0
    shown = tmp_path / "shown.yaml"
    shown.write_text(capsys.readouterr().out)
    assert main(["config", "check", str(shown)]) == 0


def test_usage_errors_exit_2() -> None:
    with pytest.raises(SystemExit) as exc:
        main(["valves", "set", "3", "sideways", "--mock"])
    assert exc.value.code == 2


# ---------------------------------------------------------------- configuration reference

DOC = Path(__file__).parents[1] / "docs" / "configuration.md"


def _key_paths(node: dict, prefix: str = "") -> list[str]:
    """Every key of a config as plain data, read independently of the reference's walker."""
    paths: list[str] = []
    for name, value in node.items():
        path = f"{prefix}{name}"
        if prefix:
            paths.append(path)
        if isinstance(value, dict):
            paths += _key_paths(value, f"{path}.")
        elif isinstance(value, list) and value and isinstance(value[0], dict):
            paths += _key_paths(value[0], f"{path}[].")
    return paths


def test_configuration_reference_is_current() -> None:
    from tailctl.commands.config import REGENERATE, reference

    assert DOC.read_text() == reference(), f"docs/configuration.md is stale: run `{REGENERATE}`"


def test_configuration_reference_has_every_key_and_its_meaning() -> None:
    from tailctl.commands.config import missing_meanings, reference, unused_meanings

    text = reference()
    keys = _key_paths(to_dict(Config()))
    assert len(keys) > 100
    assert [k for k in keys if f"\n| `{k}` |" not in text] == []
    assert missing_meanings() == [], "add each key's one line to MEANINGS in commands/config.py"
    assert unused_meanings() == [], "a meaning in MEANINGS names a key that is gone"


def test_config_reference_writes_the_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tailctl.commands.config import reference

    out = tmp_path / "configuration.md"
    assert main(["config", "reference", "--out", str(out)]) == 0
    assert out.read_text() == reference()
    assert capsys.readouterr().out.startswith(f"{out}: ")
    assert main(["config", "reference"]) == 0
    assert capsys.readouterr().out == reference()
