"""The emulator behaves as three CANopen devices to a third-party master: the ``canopen``
library's RemoteNode (no code of this project's master). The emulator runs on a python-can
virtual bus in a thread; time is a fake clock the test moves, one SYNC period per SYNC, and the
test waits for frames (blocking queue reads), never for time.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator

import canopen
import pytest

from hil.canopen.cia408 import ValveState
from hil.canopen.devices import EMCY_RESET, EMCY_RPDO_TIMEOUT
from hil.canopen.od import Abort

from .helpers import EmulatorThread, Tap, emulator, start

EDS = {
    5: "dbc/cia406_position_sensor.eds",
    16: "dbc/cia408_directional_valve.eds",
    17: "dbc/cia408_pressure_valve.eds",
}


@pytest.fixture
def net() -> Iterator[tuple[EmulatorThread, canopen.Network, Tap, dict[int, canopen.RemoteNode]]]:
    with emulator(duration_s=2.0) as emu:
        network = canopen.Network()
        tap = Tap()
        network.listeners.append(tap)
        network.connect(interface="virtual", channel=emu.channel)
        nodes = {i: network.add_node(i, path) for i, path in EDS.items()}
        try:
            start(emu)
            yield emu, network, tap, nodes
        finally:
            network.disconnect()


def _sync(
    emu: EmulatorThread, network: canopen.Network, tap: Tap, *expect: int
) -> dict[int, bytes]:
    """One SYNC period: time moves 1 ms, SYNC out, then the TPDOs ``expect`` in (by COB-ID)."""
    emu.advance_ms(1.0)
    network.sync.transmit()
    return {cob: bytes(tap.expect(cob).data) for cob in expect}


def _aborts(code: int) -> pytest.RaisesContext[canopen.SdoAbortedError]:
    return pytest.raises(canopen.SdoAbortedError, match=f"0x{code:08X}")


def test_remote_node_master_full_session(net) -> None:
    emu, network, tap, nodes = net
    sensor, dv, pv = nodes[5], nodes[16], nodes[17]

    # boot-ups of 5, 16, 17 (one byte 0x00 on 0x700 + id)
    for node_id in (5, 16, 17):
        assert bytes(tap.expect(0x700 + node_id).data) == b"\x00"

    # identity
    assert sensor.sdo[0x1000].raw & 0xFFFF == 0x0196
    assert dv.sdo[0x1000].raw & 0xFFFF == 0x0198
    assert pv.sdo[0x1000].raw & 0xFFFF == 0x0198
    for node, product in ((sensor, 0x406), (dv, 0x4081), (pv, 0x4082)):
        assert node.sdo[0x1018][1].raw == 0x48494C45
        assert node.sdo[0x1018][2].raw == product
    assert "CiA 406" in sensor.sdo[0x1008].raw  # a segmented upload

    # realistic aborts for bad writes
    with _aborts(Abort.READ_ONLY):
        dv.sdo[0x1000].raw = 1
    with _aborts(Abort.NO_OBJECT):
        dv.sdo.download(0x2345, 0, b"\x01")
    with _aborts(Abort.NO_SUBINDEX):
        dv.sdo.download(0x1018, 9, b"\x01\x00\x00\x00")
    with _aborts(Abort.LENGTH_HIGH):
        dv.sdo.download(0x6040, 0, b"\x01\x00\x00\x00")
    with _aborts(Abort.VALUE_HIGH):
        dv.sdo[0x6300][1].raw = 20000  # beyond 16384 = 100 %
    with _aborts(Abort.VALUE_HIGH):
        dv.sdo[0x6043].raw = 3  # a pressure mode on the directional valve (EDS limits 1..2)

    # realistic aborts for bad mappings
    with _aborts(Abort.UNSUPPORTED_ACCESS):
        sensor.sdo[0x1A00][0].raw = 0  # the mapping of a valid PDO
    with _aborts(Abort.INVALID_VALUE):
        sensor.sdo[0x1800][1].raw = 0x1A5  # a new COB-ID while valid
    sensor.sdo[0x1802][1].raw = 0x80000385  # TPDO3 stays invalid: may be remapped
    with _aborts(Abort.NOT_MAPPABLE):
        sensor.sdo[0x1A02][1].raw = 0x60050120  # 0x6005:01 is not PDO-mappable
    with _aborts(Abort.NO_OBJECT):
        sensor.sdo[0x1A02][1].raw = 0x70000010
    sensor.sdo[0x1A02][1].raw = 0x60040020
    sensor.sdo[0x1A02][2].raw = 0x60040020
    sensor.sdo[0x1A02][3].raw = 0x60040020
    with _aborts(Abort.PDO_LENGTH):
        sensor.sdo[0x1A02][0].raw = 3  # 96 bits
    with _aborts(Abort.INVALID_VALUE):
        sensor.sdo[0x1802][2].raw = 250  # reserved transmission type

    # remap the sensor's TPDO1 (the library's order: invalidate, type, count 0, entries, count,
    # re-enable): position, then the warnings instead of the alarms, synchronous
    sensor.tpdo.read()
    t1 = sensor.tpdo[1]
    t1.clear()
    t1.add_variable(0x6004)
    t1.add_variable(0x6505)
    t1.trans_type = 1
    t1.enabled = True
    t1.save()
    assert sensor.sdo[0x1A00][0].raw == 2
    assert sensor.sdo[0x1A00][2].raw == 0x65050010
    sensor.tpdo[2].enabled = False  # the default synchronous TPDO2: off
    sensor.tpdo[2].save()

    # valves: device mode 1 (setpoint via bus) and control modes, read back
    for node, mode in ((dv, 2), (pv, 3)):
        node.sdo[0x6042].raw = 1
        node.sdo[0x6043].raw = mode
        assert node.sdo[0x6042].raw == 1
        assert node.sdo[0x6043].raw == mode
        node.tpdo.read()
        node.rpdo.read()
        for n in (1,):
            node.tpdo[n].enabled = False
            node.rpdo[n].enabled = False
        node.tpdo[2].trans_type = 1
        node.rpdo[2].trans_type = 1
        node.rpdo[2].event_timer = 20  # RPDO deadline 20 ms
        node.tpdo.save()
        node.rpdo.save()
        assert node.sdo[0x1401][2].raw == 1
        assert node.sdo[0x1401][5].raw == 20

    # NMT start; SYNC: the remapped sensor TPDO1 (6 bytes: position u32, warnings u16) and the
    # valves' TPDO2 (status word, actual value)
    network.nmt.state = "OPERATIONAL"
    got = _sync(emu, network, tap, 0x185, 0x290, 0x291)
    assert len(got[0x185]) == 6
    position, warnings = struct.unpack("<IH", got[0x185])
    assert warnings == 0
    assert position == round(0.2 / 1e-7)  # mid-stroke: 0.2 m from the sensor's zero
    assert struct.unpack("<Hh", got[0x290])[0] == ValveState.INIT

    # the climb 0x08 -> 0x09 -> 0x0B -> 0x0F, each step confirmed on 0x6041
    for node in (dv, pv):
        for cw, state in (
            (0x08, ValveState.INIT),
            (0x09, ValveState.DISABLED),
            (0x0B, ValveState.HOLD),
            (0x0F, ValveState.ACTIVE),
        ):
            node.sdo[0x6040].raw = cw
            assert node.sdo[0x6041].raw & 0xF == state
    with _aborts(Abort.DEVICE_STATE):
        dv.sdo[0x6042].raw = 2  # no mode change while ACTIVE
    with _aborts(Abort.DEVICE_STATE):
        pv.sdo[0x6043].raw = 4

    # setpoints move the cylinder: +20 % spool (2 V), 50 % pressure (105 bar), by RPDO2
    # (synchronous: applied at the next SYNC), for 100 SYNC periods
    first = None
    for _ in range(100):
        network.send_message(0x310, struct.pack("<Hh", 0x0F, 3277))
        network.send_message(0x311, struct.pack("<Hh", 0x0F, 8192))
        got = _sync(emu, network, tap, 0x185, 0x290, 0x291)
        y = struct.unpack("<IH", got[0x185])[0] * 1e-7 - 0.2
        first = y if first is None else first
    assert y - first > 2e-3  # u1 > 0 extends the rod: millimetres in 0.1 s
    assert struct.unpack("<Hh", got[0x290]) == (ValveState.ACTIVE, 3277)  # actual = setpoint
    assert struct.unpack("<Hh", got[0x291]) == (ValveState.ACTIVE, 8192)
    assert dv.sdo[0x6300][1].raw == 3277
    assert emu.rig.plant.k >= 99

    # RPDO timeout: no RPDO for 20 ms -> EMCY 0x8250 and FAULT_HOLD (status 0011b)
    for _ in range(25):
        got = _sync(emu, network, tap, 0x185, 0x290, 0x291)
    emcy = bytes(tap.expect(0x80 + 16).data)
    assert struct.unpack_from("<H", emcy)[0] == EMCY_RPDO_TIMEOUT
    assert emcy[2] & 0x10  # error register: communication error
    assert struct.unpack_from("<H", bytes(tap.expect(0x80 + 17).data))[0] == EMCY_RPDO_TIMEOUT
    assert struct.unpack("<Hh", got[0x290])[0] == ValveState.FAULT_HOLD
    assert dv.sdo[0x6041].raw & 0xF == ValveState.FAULT_HOLD
    assert pv.sdo[0x6041].raw & 0xF == ValveState.FAULT_HOLD
    # FAULT_HOLD applies the hold setpoint (spool 0x6314:01 = 0, pressure 0x6394:01 = 50 bar)
    assert emu.rig.outputs() == (0.0, pytest.approx(50e5 / 2.1e6, abs=1e-3))

    # the fault reset is a rising edge of bit 3, not its level
    dv.sdo[0x6040].raw = 0x0B  # bit 3 still 1 (the RPDOs carried 0x0F): no edge, no reset
    assert dv.sdo[0x6041].raw & 0xF == ValveState.FAULT_HOLD
    dv.sdo[0x6040].raw = 0x03
    assert dv.sdo[0x6041].raw & 0xF == ValveState.FAULT_HOLD
    dv.sdo[0x6040].raw = 0x0B  # the edge
    assert dv.sdo[0x6041].raw & 0xF == ValveState.HOLD
    reset = bytes(tap.expect(0x80 + 16).data)
    assert struct.unpack_from("<H", reset)[0] == EMCY_RESET and reset[2] == 0

    # NMT stop: no more PDOs; reset communication: a boot-up, PRE-OPERATIONAL, the climb again
    network.nmt.state = "STOPPED"
    emu.advance_ms(1.0)
    network.sync.transmit()
    dv.nmt.send_command(0x82)
    assert bytes(tap.expect(0x710).data) == b"\x00"
    assert dv.sdo[0x6041].raw & 0xF == ValveState.INIT
    assert dv.sdo[0x1401][2].raw == 255  # the communication objects are back to the EDS
    seen = {m.arbitration_id for m in tap.drain()}
    assert not seen & {0x185, 0x290, 0x291}  # nothing after the stop
