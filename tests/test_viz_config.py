"""The live view's and the recorder's config keys: defaults, key-path errors, and how
``viz.enabled: null`` resolves (on with `run --sim` / demo, off in the service)."""

from __future__ import annotations

import asyncio
import socket

import pytest

from tailctl.config import ConfigError, from_dict
from tailctl.daemon import Runtime
from tailctl.hal.rig import open_hardware


def test_defaults() -> None:
    cfg = from_dict(None)
    assert cfg.viz.enabled is None and (cfg.viz.bind, cfg.viz.port) == ("0.0.0.0", 8765)
    assert cfg.viz.max_clients == 4 and cfg.viz.client_buffer_kb == 1024
    assert cfg.viz.update_hz == 5.0
    assert cfg.recorder.format == "mcap"


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"viz": {"port": 70000}}, "viz.port: port 70000 out of range 0..65535"),
        ({"viz": {"enabled": "yes"}}, "viz.enabled: expected true or false, got 'yes'"),
        ({"viz": {"max_clients": 0}}, "viz.max_clients: clients 0 out of range 1..32"),
        ({"viz": {"colour": "red"}}, "viz.colour: unknown key"),
        ({"viz": {"update_hz": 0}}, "viz.update_hz: Hz 0 out of range 1..50"),
        ({"recorder": {"format": "hdf5"}}, "recorder.format: 'hdf5' is not one of: mcap, npz"),
    ],
)
def test_bad_values_name_their_key(data: dict, message: str) -> None:
    with pytest.raises(ConfigError) as err:
        from_dict(data)
    assert str(err.value).startswith(message)


@pytest.mark.parametrize(
    ("enabled", "default", "wanted"),
    [(None, False, False), (None, True, True), (True, False, True), (False, True, False)],
)
def test_null_means_the_callers_default(enabled: bool | None, default: bool, wanted: bool) -> None:
    cfg = from_dict({"hardware": {"backend": "mock"}, "viz": {"enabled": enabled}})
    hardware = open_hardware(cfg)
    try:
        assert Runtime(cfg, hardware, viz_default=default).viz_wanted is wanted
    finally:
        hardware.close()


def test_a_taken_port_leaves_the_daemon_without_the_live_view() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        cfg = from_dict(
            {"hardware": {"backend": "mock"}, "viz": {"bind": "127.0.0.1", "port": port}}
        )
        hardware = open_hardware(cfg)
        try:
            runtime = Runtime(cfg, hardware, viz_default=True)
            asyncio.run(runtime._start_viz())
        finally:
            hardware.close()
    assert runtime.viz is None
    assert runtime.viz_error.startswith(f"cannot listen on 127.0.0.1:{port}")
    assert runtime.status()["viz"] == {"error": runtime.viz_error}
