"""Real SocketCAN on vcan0: codec frames through the kernel, kernel filters, a lockstep loop,
error frames. Malformed frames from cansend: test_malformed.py.

Skipped (with the reason) where the kernel has no AF_CAN or vcan0 does not exist. In CI they run
in the VM of scripts/ci_vm_stage.py; natively: create vcan0, then ``make test-socketcan``.
"""

import can
import numpy as np
import pytest

from hil.analysis.resolution import ProfileResolution
from hil.analysis.sim import simulate
from hil.bus.config import BusConfig, id_filters, open_bus, to_message
from hil.bus.port import BusPort
from hil.core.scenario import Scenario
from hil.orchestration.inprocess import run_inprocess
from hil.wire.codec import Codec
from hil.wire.frames import PositionSample, ValveCommand, encode_command, encode_position
from hil.wire.profile import load_profile

pytestmark = pytest.mark.socketcan
VCAN = BusConfig("socketcan", "vcan0")


def test_codec_frames_travel_through_vcan0_unchanged() -> None:
    codec = Codec(load_profile("default"))
    tx = BusPort(open_bus(VCAN))
    rx = BusPort(open_bus(VCAN))
    try:
        frames = encode_position(codec, PositionSample(77, 0.0421)) + encode_command(
            codec, ValveCommand(77, -2.5, 3.3)
        )
        for f in frames:
            tx.send(f)
        got = [rx.recv(2.0) for _ in frames]
        assert got == frames
        decoded = [Codec(load_profile("default")).decode(*g) for g in got if g is not None]
        assert decoded[0].fields["position_m"] == pytest.approx(0.0421, abs=1e-7)
        assert decoded[1].fields["u1_v"] == pytest.approx(-2.5)
    finally:
        tx.close()
        rx.close()


def test_kernel_receive_filters_drop_other_ids() -> None:
    codec = Codec(load_profile("default"))
    tx = BusPort(open_bus(VCAN))
    rx = BusPort(open_bus(VCAN, can_filters=id_filters({0x100})))
    try:
        tx.send(encode_command(codec, ValveCommand(1, 1.0, 1.0))[0])  # 0x110: filtered out
        tx.send(encode_position(codec, PositionSample(1, 0.01))[0])  # 0x100: passes
        first = rx.recv(2.0)
        assert first is not None and first.arbitration_id == 0x100
        assert rx.recv(0.2) is None
    finally:
        tx.close()
        rx.close()


def test_lockstep_loop_on_vcan0_equals_offline() -> None:
    sc = Scenario(duration_s=0.3)
    result, emu, node = run_inprocess("ofdesc", sc, interface="socketcan", channel="vcan0")
    wire = ProfileResolution("default")
    offline = simulate("ofdesc", sc, measure=wire.measure, actuate=wire.actuate)
    # lockstep must not depend on speed (this runs in a slow VM in CI): if it differs, the
    # counters usually say why (a wall-clock timeout that fired, a retransmission)
    why = f"plant {emu.result()['counters']}, controller {node.result()['counters']}"
    np.testing.assert_array_equal(result.series["y_m"], offline.series["y_m"], err_msg=why)
    np.testing.assert_array_equal(result.series["u1_v"], offline.series["u1_v"], err_msg=why)
    assert emu.result()["missed_samples"] == 0


def test_error_frames_are_counted_not_fatal() -> None:
    """An error frame on vcan0 reaches the port, is counted, and the next frame still arrives.

    The kernel delivers error frames only to sockets whose CAN_RAW_ERR_FILTER matches; python-can's
    socketcan bus sets it to all classes unless ``ignore_rx_error_frames``. The deaf bus is the
    control: without the filter the error frame never shows, so the count is the kernel's doing.
    """
    codec = Codec(load_profile("default"))
    port = BusPort(open_bus(VCAN))
    deaf = can.Bus(interface="socketcan", channel="vcan0", ignore_rx_error_frames=True)
    tx = can.Bus(interface="socketcan", channel="vcan0")
    position = encode_position(codec, PositionSample(5, 0.02))[0]
    try:
        tx.send(can.Message(arbitration_id=0x20000080, is_error_frame=True, data=bytes(8)))
        tx.send(to_message(position))
        assert port.recv(10.0) is None  # the error frame: dropped, counted
        assert port.counters.counts == {"error_frames": 1}
        assert port.recv(10.0) == position  # not fatal: the next frame is delivered
        assert port.frames_rx == 1
        got = deaf.recv(10.0)
        assert got is not None and not got.is_error_frame
        assert got.arbitration_id == position.arbitration_id
    finally:
        tx.shutdown()
        deaf.shutdown()
        port.close()
