"""Bus selection follows python-can's conventions; the interface is configuration."""

import socket
from pathlib import Path

import pytest

from hil.bus import config as busmod
from hil.bus.config import open_bus, parse_bus_kwargs, resolve_bus_config
from hil.core.errors import BusError, ParameterError


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))  # no ~/.canrc of the developer's
    monkeypatch.setattr("can.util.CONFIG_FILES", [str(tmp_path / ".canrc")])


def test_default_without_socketcan_is_hil_local_with_own_channel(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(busmod, "socketcan_available", lambda channel="vcan0": False)
    cfg = resolve_bus_config(udp_port=40123)
    assert cfg.interface == "hil_local"
    assert cfg.channel is not None and cfg.channel.startswith("hil-")
    assert "port" not in cfg.kwargs  # the udp port is for udp_multicast only
    assert "hil_local" in cfg.reason and "udp_multicast" in cfg.reason
    other = resolve_bus_config(udp_port=40123)
    assert other.channel != cfg.channel  # every resolution (run) gets its own channel
    given = resolve_bus_config(run_channel="hil-run-7")
    assert (given.interface, given.channel) == ("hil_local", "hil-run-7")


def test_explicit_udp_multicast_still_gets_its_own_port() -> None:
    cfg = resolve_bus_config(interface="udp_multicast", udp_port=40123)
    assert (cfg.interface, cfg.channel) == ("udp_multicast", busmod.UDP_GROUP)
    assert cfg.kwargs["port"] == 40123
    assert "command line" in cfg.reason


def test_explicit_hil_local_without_channel_gets_its_own() -> None:
    a = resolve_bus_config(interface="hil_local")
    b = resolve_bus_config(interface="hil_local")
    assert a.interface == "hil_local" and a.channel and b.channel and a.channel != b.channel
    assert resolve_bus_config(interface="hil_local", channel="rig2").channel == "rig2"
    assert resolve_bus_config(interface="hil_local", run_channel="r9").channel == "r9"


def test_hil_local_config_round_trips_through_child_arguments(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """run.py resolves once and gives ``as_args()`` to both children: same channel in both."""
    import argparse

    from hil.bus.config import add_bus_options

    monkeypatch.setattr(busmod, "socketcan_available", lambda channel="vcan0": False)
    cfg = resolve_bus_config(bitrate=500000, udp_port=40123)
    p = argparse.ArgumentParser()
    add_bus_options(p)
    args = p.parse_args(cfg.as_args())
    child = resolve_bus_config(
        interface=args.interface,
        channel=args.channel,
        bitrate=args.bitrate,
        config_file=args.can_config,
        kwargs=parse_bus_kwargs(args.bus_kwarg),
        udp_port=40999,  # a child's own port must not matter for hil_local
    )
    assert (child.interface, child.channel, child.bitrate) == ("hil_local", cfg.channel, 500000)
    assert dict(child.kwargs) == dict(cfg.kwargs)
    bus_a, bus_b = open_bus(cfg), open_bus(child)
    try:
        import can

        bus_a.send(can.Message(arbitration_id=0x42, data=b"\x01\x02", is_extended_id=False))
        got = bus_b.recv(1.0)
        assert got is not None and (got.arbitration_id, bytes(got.data)) == (0x42, b"\x01\x02")
    finally:
        bus_a.shutdown()
        bus_b.shutdown()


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
