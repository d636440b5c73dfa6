"""Malformed frames injected with can-utils' ``cansend`` on vcan0: rejected, counted, never acted on.

The frames come from another process through the kernel (not from the project's own encoder on
the same socket), and the listeners are the project's nodes fed from a :class:`BusPort` on vcan0,
exactly as in ``hil plant`` / ``hil controller``. Each malformed frame must raise its own counter
by one and leave the valves (or the controller's answer) untouched; a valid frame sent last must
then be acted on, which proves the listener was live all along.

Skipped where there is no vcan0 (see tests/conftest.py) or no ``cansend``. In CI these run inside
the VM of scripts/ci_vm_stage.py; the counters also go to the JUnit report as suite properties.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from collections.abc import Callable

import pytest

from controller.controllers import ControllerConfig, make_controller
from hil.bus.config import BusConfig, id_filters, open_bus
from hil.bus.port import BusPort
from hil.core.scenario import Scenario
from hil.nodes.controller import ControllerNode
from hil.nodes.plant import PlantEmulator
from hil.wire.codec import Codec
from hil.wire.e2e import e2e_p01_crc
from hil.wire.frames import (
    PositionSample,
    ValveCommand,
    encode_command,
    encode_position,
)
from hil.wire.profile import load_profile
from hil.wire.types import Frame

CANSEND = shutil.which("cansend")
pytestmark = [
    pytest.mark.socketcan,
    pytest.mark.skipif(CANSEND is None, reason="cansend (Debian package can-utils) not found"),
]
VCAN = BusConfig("socketcan", "vcan0")
# No timing is asserted: under the CI VM's software emulation a process start costs ~50x.
RECV_TIMEOUT_S = 30.0


def cansend(frame: str) -> None:
    """Put one frame on vcan0 from a separate process, in cansend's ``ID#DATA`` syntax."""
    assert CANSEND is not None
    subprocess.run([CANSEND, "vcan0", frame], check=True, timeout=120)


def as_cansend(frame_id: int, data: bytes) -> str:
    return f"{frame_id:03X}#{data.hex().upper()}"


def with_crc(data_id: int, data: bytearray) -> bytes:
    """Recompute the E2E profile 1 CRC (byte 0): a well-formed frame with bad content."""
    data[0] = e2e_p01_crc(data_id, data[1:])
    return bytes(data)


def inject(port: BusPort, frame: str, counts: Callable[[], dict[str, int]]) -> Frame | None:
    """cansend ``frame``; return what the port delivers (None for counted error/remote frames).

    Waits until a frame is delivered or one of the ``counts`` (the port's own counters) moved,
    so a slow VM is never mistaken for a dropped frame.
    """
    before = counts()
    cansend(frame)
    deadline = time.monotonic() + RECV_TIMEOUT_S
    while time.monotonic() < deadline:
        got = port.recv(1.0)
        if got is not None or counts() != before:
            return got
    raise AssertionError(f"{frame} sent with cansend never reached the port")


def test_plant_rejects_malformed_commands_from_cansend(
    record_testsuite_property: Callable[[str, object], None],
) -> None:
    emu = PlantEmulator(Scenario(duration_s=0.01), Codec(load_profile("default")))
    ctrl_codec = Codec(load_profile("default"))
    command = ctrl_codec.messages("command")[0]
    assert command.data_id is not None
    # what a valid command looks like, and one the valves must never follow
    evil = encode_command(ctrl_codec, ValveCommand(0, -9.0, 9.5))[0]
    good = encode_command(ctrl_codec, ValveCommand(0, 1.5, 4.0))[0]
    bad_crc = bytes([evil.data[0] ^ 0x5A]) + evil.data[1:]
    mode_3 = bytearray(evil.data)
    mode_3[1] = (mode_3[1] & 0x0F) | (3 << 4)  # Mode is 0..2 in the DBC
    injected = [
        ("110#0102", "rejected_wrong_dlc"),
        ("7AB#0011223344556677", "rejected_unknown_id"),
        (as_cansend(0x110, bad_crc), "rejected_wrong_crc"),
        (as_cansend(0x110, with_crc(command.data_id, mode_3)), "rejected_out_of_range"),
        ("110#R", "remote_frames"),  # counted by the port
        ("20000080#0000000000000000", "error_frames"),  # CAN_ERR_FLAG: counted by the port
    ]
    port = BusPort(open_bus(VCAN))
    try:
        for frame, counter in injected:
            got = inject(port, frame, lambda: dict(port.counters.counts))
            if got is not None:
                emu.on_frame(got, 0.0)
            seen = emu.counters.get(counter) + port.counters.get(counter)
            assert seen == 1, f"{frame}: {counter} = {seen}"
            assert emu.applied_sample is None, f"{frame} was actuated"
        got = inject(port, as_cansend(good.arbitration_id, good.data), lambda: {})
        assert got == good
        emu.on_frame(got, 0.0)
    finally:
        port.close()
    record_testsuite_property("plant_counters", json.dumps(emu.counters.counts, sort_keys=True))
    record_testsuite_property("plant_port_counters", json.dumps(port.counters.counts))
    assert emu.counters.counts == {
        "rejected_wrong_dlc": 1,
        "rejected_unknown_id": 1,
        "rejected_wrong_crc": 1,
        "rejected_out_of_range": 1,
    }
    assert port.counters.counts == {"remote_frames": 1, "error_frames": 1}
    assert port.frames_rx == 5
    # only the valid command is in force, from the start of the interval (lockstep)
    assert emu.applied_sample == 0
    emu.advance(lockstep=True)
    assert emu.applied == pytest.approx((1.5, 4.0), abs=1e-9)


def test_controller_rejects_malformed_positions_from_cansend(
    record_testsuite_property: Callable[[str, object], None],
) -> None:
    scenario = Scenario(duration_s=0.01)
    ctrl = make_controller("ofdesc", ControllerConfig(), scenario.trajectory, scenario.period_s)
    node = ControllerNode(ctrl, Codec(load_profile("default")), scenario.period_s, scenario.samples)
    sensor = Codec(load_profile("default"))
    position = sensor.messages("position")[0]
    fault = encode_position(sensor, PositionSample(0, 0.001, sensor_status=1))[0]
    good = encode_position(sensor, PositionSample(0, 0.001))[0]  # next alive counter
    bad_crc = bytes([good.data[0] ^ 0x01]) + good.data[1:]
    # as in `hil controller`: kernel filters pass the position frames only
    port = BusPort(open_bus(VCAN, can_filters=id_filters({position.frame_id})))
    try:
        # the unknown ID is dropped by the kernel: the port sees the wrong-DLC frame first
        cansend("7AB#0011223344556677")
        for frame, counter in [
            ("100#01", "rejected_wrong_dlc"),
            (as_cansend(0x100, bad_crc), "rejected_wrong_crc"),
            (as_cansend(0x100, fault.data), "rejected_sensor_fault"),
        ]:
            got = inject(port, frame, lambda: {})
            assert got is not None and got.arbitration_id == 0x100
            assert node.on_frame(got, 0) == [], f"{frame} was answered"
            assert node.counters.get(counter) == 1, f"{frame}: {counter}"
        assert node.answered == 0
        got = inject(port, as_cansend(good.arbitration_id, good.data), lambda: {})
        assert got == good
        answer = node.on_frame(got, 0)
        node.after_send()
    finally:
        port.close()
    record_testsuite_property("controller_counters", json.dumps(node.counters.counts))
    assert node.answered == 1
    assert port.frames_rx == 4  # 7AB never arrived
    assert node.counters.get("rejected_unknown_id") == 0
    assert len(answer) == 1
    decoded = Codec(load_profile("default")).decode(*answer[0])
    assert decoded.message == "ValveCommand" and decoded.sample == 0  # the valid one answered
