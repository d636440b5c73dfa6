"""The CAN bridge in-process: emulator and controller threads on python-can's virtual bus."""

import math

import numpy as np
import pytest

from hil.codec import Codec, Frame, load_profile
from hil.e2e import e2e_p01_crc
from hil.frames import PositionSample, ValveCommand, encode_command, encode_position
from hil.plant_node import PlantEmulator
from hil.run import run_inprocess
from hil.sim import Scenario, simulate
from hil.wire import WireModel

SHORT = Scenario(duration_s=0.5)


@pytest.mark.parametrize(
    ("name", "profile"),
    [("ofdc", "default"), ("ofdesc", "default"), ("ofdesc", "canopen"), ("pid", "canopen")],
)
def test_lockstep_on_virtual_bus_equals_offline_with_wire_quantisation(
    name: str, profile: str
) -> None:
    result, emu, node = run_inprocess(name, SHORT, profile=profile)
    wire = WireModel(profile)
    offline = simulate(name, SHORT, measure=wire.measure, actuate=wire.actuate)
    for col in ("y_m", "u1_v", "u2_v", "p1_pa", "p2_pa", "yd_m", "x2_hat_mps"):
        np.testing.assert_array_equal(result.series[col], offline.series[col], err_msg=col)
    assert result.energy_j == pytest.approx(offline.energy_j, rel=1e-12)
    assert emu.result()["missed_samples"] == 0
    assert node.answered == SHORT.samples
    assert emu.rejected() == 0


def test_canopen_quantisation_is_coarser_than_default() -> None:
    """1 um sensor and 16384-step setpoints: the wire is visible in the command."""
    y = 0.01234567
    assert WireModel("default").measure(y) == pytest.approx(y, abs=0.5e-7)
    assert abs(WireModel("canopen").measure(y) - y) > 1e-7
    assert WireModel("canopen").measure(y) == pytest.approx(y, abs=0.5e-6)


def _emulator() -> tuple[PlantEmulator, Codec]:
    codec = Codec(load_profile("default"))
    return PlantEmulator(Scenario(duration_s=0.01), codec), codec


def test_emulator_rejects_and_counts_bad_command_frames() -> None:
    emu, _ = _emulator()
    sender = Codec(load_profile("default"))
    (good,) = encode_command(sender, ValveCommand(0, 4.0, 2.0))
    bad_crc = Frame(good.arbitration_id, bytes([good.data[0] ^ 0xFF, *good.data[1:]]))
    short = Frame(good.arbitration_id, good.data[:5])
    unknown = Frame(0x7AB, good.data)
    payload = bytearray(good.data)
    payload[4:6] = (12000).to_bytes(2, "little", signed=True)  # 12 V: outside [-10, 10]
    payload[0] = e2e_p01_crc(4368, bytes(payload[1:]))
    out_of_range = Frame(good.arbitration_id, bytes(payload))
    for f in (bad_crc, short, unknown, out_of_range):
        emu.on_frame(f, 0.0)
    assert emu.counters.counts == {
        "rejected_wrong_crc": 1,
        "rejected_wrong_dlc": 1,
        "rejected_unknown_id": 1,
        "rejected_out_of_range": 1,
    }
    assert not emu.has_answer()
    emu.advance(lockstep=True)
    assert emu.applied[0] == 0.0  # nothing of a rejected frame was actuated
    emu.on_frame(encode_command(sender, ValveCommand(1, 4.0, 2.0))[0], 0.0)
    assert emu.has_answer() and emu._pending[-1][1] == (4.0, 2.0)


def test_emulator_ignores_stale_and_future_commands() -> None:
    emu, _ = _emulator()
    sender = Codec(load_profile("default"))
    emu.on_frame(encode_command(sender, ValveCommand(5, 1.0, 2.0))[0], 0.0)  # from the future
    assert emu.counters.get("rejected_future_sample") == 1
    emu.on_frame(encode_command(sender, ValveCommand(0, 1.0, 2.0))[0], 0.0)
    emu.on_frame(encode_command(sender, ValveCommand(0, 3.0, 2.0))[0], 0.0)  # duplicate
    assert emu.counters.get("rejected_duplicate") == 1


def test_sensor_frame_carries_the_true_position_at_dbc_resolution() -> None:
    emu, _ = _emulator()
    (f,) = emu.sensor_frames()
    part = Codec(load_profile("default")).decode(*f)
    assert part.sample == 0 and part.fields["position_m"] == pytest.approx(emu.x[0], abs=1e-7)


def test_controller_node_answers_each_sample_once_and_repeats_on_resend() -> None:
    from controller import ControllerConfig, make_controller
    from controller.trajectory import Sine
    from hil.controller_node import ControllerNode

    sensor = Codec(load_profile("default"))
    ctrl = make_controller("ofdc", ControllerConfig(), Sine(), 1e-3)
    node = ControllerNode(ctrl, Codec(load_profile("default")), 1e-3)
    (f0,) = encode_position(sensor, PositionSample(0, 0.0))
    cmds = node.on_frame(f0, 0)
    assert len(cmds) == 1
    (f0_again,) = encode_position(sensor, PositionSample(0, 0.0))  # a retransmission
    again = node.on_frame(f0_again, 1)
    assert again == cmds and node.counters.get("repeated_samples") == 1
    assert node.answered == 1
    (f3,) = encode_position(sensor, PositionSample(3, 0.0005))
    node.on_frame(f3, 2)
    assert node.k == 3 and node.counters.get("skipped_samples") == 2
    bad = Frame(f3.arbitration_id, bytes([f3.data[0] ^ 1, *f3.data[1:]]))
    assert node.on_frame(bad, 3) == []
    assert node.counters.get("rejected_wrong_crc") == 1
    assert math.isfinite(node.controller.u1_v)
