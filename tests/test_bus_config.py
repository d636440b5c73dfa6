"""Bus selection follows python-can's conventions; the interface is configuration."""

import socket
from pathlib import Path

import pytest

from hil import bus as busmod
from hil.bus import open_bus, parse_bus_kwargs, resolve_bus_config
from hil.errors import BusError, ParameterError


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))  # no ~/.canrc of the developer's
    monkeypatch.setattr("can.util.CONFIG_FILES", [str(tmp_path / ".canrc")])


def test_default_without_socketcan_is_udp_multicast_with_own_port(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(busmod, "socketcan_available", lambda channel="vcan0": False)
    cfg = resolve_bus_config(udp_port=40123)
    assert cfg.interface == "udp_multicast"
    assert cfg.kwargs["port"] == 40123
    assert "udp_multicast" in cfg.reason


def test_default_with_vcan0_is_socketcan(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(busmod, "socketcan_available", lambda channel="vcan0": True)
    cfg = resolve_bus_config(udp_port=40123)
    assert (cfg.interface, cfg.channel) == ("socketcan", "vcan0")
    assert "port" not in cfg.kwargs


def test_environment_overrides_default(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "bench7")
    cfg = resolve_bus_config()
    assert (cfg.interface, cfg.channel) == ("virtual", "bench7")
    assert "environment" in cfg.reason


def test_command_line_overrides_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    cfg = resolve_bus_config(interface="udp_multicast", channel="239.74.163.9", udp_port=40001)
    assert cfg.interface == "udp_multicast" and cfg.kwargs["port"] == 40001
    assert "command line" in cfg.reason


def test_config_file(tmp_path: Path) -> None:
    path = tmp_path / "bench.ini"
    path.write_text("[default]\ninterface = virtual\nchannel = rig3\nbitrate = 500000\n")
    cfg = resolve_bus_config(config_file=str(path))
    assert (cfg.interface, cfg.channel, cfg.bitrate) == ("virtual", "rig3", 500000)
    with pytest.raises(ParameterError, match="does not exist"):
        resolve_bus_config(config_file=str(tmp_path / "missing.ini"))


def test_unknown_interface_is_a_clear_error() -> None:
    with pytest.raises(BusError, match="bad bus configuration"):
        resolve_bus_config(interface="warp-drive")


def test_bus_kwargs_parsing() -> None:
    assert parse_bus_kwargs(["port=43200", "fd=false", "name=x"]) == {
        "port": 43200,
        "fd": False,
        "name": "x",
    }
    with pytest.raises(ParameterError):
        parse_bus_kwargs(["nonsense"])


def test_opening_socketcan_without_kernel_support_says_how_to_create_vcan0() -> None:
    if hasattr(socket, "AF_CAN") and busmod.socketcan_available():
        pytest.skip("this host has SocketCAN and vcan0")
    cfg = busmod.BusConfig("socketcan", "vcan0")
    with pytest.raises(BusError, match="ip link add dev vcan0 type vcan"):
        open_bus(cfg)
