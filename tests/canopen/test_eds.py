"""The EDS files in dbc/: up to date with their generator, parsed by the canopen library, holding
the objects the network needs with the CiA 301/406/408 defaults."""

from __future__ import annotations

import canopen
import canopen.objectdictionary as cod
import pytest

from hil.canopen import eds

FILES = {
    5: "cia406_position_sensor.eds",
    16: "cia408_directional_valve.eds",
    17: "cia408_pressure_valve.eds",
}
COMMON = (0x1000, 0x1001, 0x1005, 0x1006, 0x1008, 0x1014, 0x1016, 0x1017, 0x1018, 0x1029, 0x1200)


def _od(node_id: int) -> cod.ObjectDictionary:
    return canopen.import_od(str(eds.DBC_DIR / FILES[node_id]), node_id)


@pytest.mark.parametrize("make", eds.DESCRIPTIONS)
def test_files_are_what_the_generator_writes(make) -> None:
    d = make()
    on_disk = (eds.DBC_DIR / d.file_name).read_text()
    assert on_disk == eds.eds_text(d), f"regenerate with: python -m hil.canopen.eds ({d.file_name})"


@pytest.mark.parametrize("node_id", sorted(FILES))
def test_common_objects_and_identity(node_id: int) -> None:
    od = _od(node_id)
    for index in COMMON:
        assert index in od, f"0x{index:04X} missing"
    assert od[0x1014].default == 0x80 + node_id
    assert od[0x1005].default == 0x80
    assert [od[0x1018][s].default for s in (1,)] == [eds.VENDOR_ID]
    assert od[0x1017].data_type == cod.UNSIGNED16  # heartbeat in ms, the CiA 301 unit
    assert od[0x1200][1].default == 0x600 + node_id
    assert od[0x1200][2].default == 0x580 + node_id


def test_device_types() -> None:
    assert _od(5)[0x1000].default & 0xFFFF == 0x0196
    assert _od(16)[0x1000].default & 0xFFFF == 0x0198
    assert _od(17)[0x1000].default & 0xFFFF == 0x0198
    assert _od(16)[0x1000].default != _od(17)[0x1000].default  # the upper word: the modes


def test_sensor_objects() -> None:
    od = _od(5)
    for index in (0x6004, 0x6005, 0x6200, 0x6500, 0x6503, 0x6505):
        assert index in od
    assert od[0x6004].data_type == cod.UNSIGNED32 and od[0x6004].pdo_mappable
    assert od[0x6005][1].default == 100  # 100 nm position step
    assert od[0x6503].pdo_mappable and od[0x6505].pdo_mappable
    assert 0x1400 not in od  # a sensor receives no PDO
    # CiA 406 defaults: TPDO1 on 0x180 + id, cyclic (254), position and alarms
    assert od[0x1800][1].default == 0x185 and od[0x1800][2].default == 254
    assert od[0x1A00][1].default == 0x60040020 and od[0x1A00][2].default == 0x65030010


@pytest.mark.parametrize(("node_id", "setpoint"), [(16, 0x6300), (17, 0x6380)])
def test_valve_objects_and_default_pdos(node_id: int, setpoint: int) -> None:
    od = _od(node_id)
    for index in (0x6040, 0x6041, 0x6042, 0x6043, setpoint, setpoint + 1, setpoint + 0x14):
        assert index in od, f"0x{index:04X} missing"
    assert od[0x6040].pdo_mappable and od[0x6040].writable
    assert od[0x6041].pdo_mappable and not od[0x6041].writable
    assert not od[0x6042].pdo_mappable  # the device mode: by SDO only
    assert od[setpoint][1].data_type == cod.INTEGER16 and od[setpoint][1].max == 16384
    assert od[setpoint + 0x11][1].default == 16384  # reference value: 16384 = 100 %
    # CiA 408 default PDOs: RPDO1 0x6040; RPDO2 0x6040 + setpoint; TPDO1 0x6041; TPDO2 + actual
    assert od[0x1400][1].default == 0x200 + node_id
    assert od[0x1401][1].default == 0x300 + node_id
    assert od[0x1800][1].default == 0x180 + node_id
    assert od[0x1801][1].default == 0x280 + node_id
    assert [od[0x1600][s].default for s in range(od[0x1600][0].default + 1)][1:] == [0x60400010]
    assert [od[0x1601][1].default, od[0x1601][2].default] == [0x60400010, setpoint << 16 | 0x0110]
    assert [od[0x1A00][1].default] == [0x60410010]
    assert [od[0x1A01][1].default, od[0x1A01][2].default] == [
        0x60410010,
        (setpoint + 1) << 16 | 0x0110,
    ]
    assert od[0x1402][1].default & 0x80000000  # PDO 3 and 4: free, invalid


@pytest.mark.parametrize("node_id", sorted(FILES))
def test_default_mappings_are_mappable(node_id: int) -> None:
    """Every default mapping entry names a mappable object of its length, in the right
    direction: the devices boot into a valid configuration."""
    od = _od(node_id)
    for base, writable in ((0x1600, True), (0x1A00, False)):
        for index in range(base, base + 4):
            if index not in od:
                continue
            for s in range(1, od[index][0].default + 1):
                raw = od[index][s].default
                obj = od[raw >> 16]
                var = obj if isinstance(obj, cod.ODVariable) else obj[raw >> 8 & 0xFF]
                assert var.pdo_mappable, f"{index:04X}:{s} maps {raw:08X}"
                assert len(var) == raw & 0xFF
                assert var.writable if writable else var.readable
