"""Shared test configuration: tests marked ``socketcan`` need a real vcan0."""

import pytest

from hil.bus.config import socketcan_available


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if socketcan_available("vcan0"):
        return
    skip = pytest.mark.skip(
        reason="needs SocketCAN with vcan0 up (this kernel has no AF_CAN or no vcan0); "
        "run 'make test-vm' (a qemu VM with vcan0) or create vcan0, see README"
    )
    for item in items:
        if "socketcan" in item.keywords:
            item.add_marker(skip)
