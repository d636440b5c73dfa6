"""The network profile dbc/cia408.toml: its content, its validation, and the agreement of its PDO
layouts with the DBC and the EDS files; the scalings against the codec bindings."""

from __future__ import annotations

from pathlib import Path

import canopen
import cantools
import pytest

from hil.canopen.profile import MapEntry, Scaling, load_network_profile
from hil.canopen.wire import layout_problems, message_problems, pdo_codec
from hil.core.errors import ProfileError
from plant_emulator.params import PlantParams

DBC = Path(__file__).resolve().parents[2] / "dbc"


def test_profile_content() -> None:
    p = load_network_profile("cia408")
    assert p.node_ids == {"sensor": 5, "directional_valve": 16, "pressure_valve": 17}
    assert p.bitrate == 1_000_000 and p.timing == "sync" and p.sync_period_us == 1000
    assert p.master_node_id == 1
    assert p.nodes["directional_valve"].control_mode == 2
    assert p.nodes["pressure_valve"].control_mode == 3
    assert p.nodes["pressure_valve"].hold_setpoint is not None
    assert p.nodes["pressure_valve"].hold_setpoint.value["sync"] == 3901
    for node in p.nodes.values():
        assert node.eds.is_file()
        for pdo in (*node.rpdos, *node.tpdos):
            assert pdo.transmission["sync"] == 1  # SYNC mode: every PDO synchronous
            assert pdo.transmission["event"] in (254, 255)
    # per-mode values and the lockstep overrides
    sensor_sdo = {(w.index, w.sub): w.value for w in p.nodes["sensor"].sdo}
    assert sensor_sdo[(0x6200, 0)] == {"sync": 0, "event": 1}
    assert p.timeouts_for("lockstep").rpdo_deadline_ms > p.timeouts_for("sync").rpdo_deadline_ms
    assert p.consumer_timeouts_ms("sync") == (150, 150)


def test_pdo_layouts_agree_with_dbc_and_eds() -> None:
    """Every PDO of the profile: its DBC message has its COB-ID, its length and, signal by
    signal, the mapping's offsets, lengths and signedness of the EDS objects."""
    assert layout_problems(load_network_profile()) == []


def test_the_check_finds_disagreements() -> None:
    """The same check on the older CANopen-style DBC (dbc/canopen_ehs.dbc): its 0x185 carries a
    sample counter no stock sensor maps, so it disagrees with the sensor's default TPDO1."""
    db = cantools.database.load_file(str(DBC / "canopen_ehs.dbc"))
    od = canopen.import_od(str(DBC / "cia406_position_sensor.eds"), 5)
    default_tpdo1 = (MapEntry(0x6004, 0, 32), MapEntry(0x6503, 0, 16))
    problems = message_problems(
        db.get_message_by_name("PositionSensor_TPDO1"), default_tpdo1, od, "tpdo"
    )
    assert any("DLC 7" in p for p in problems)
    assert any("signedness" in p for p in problems)  # an INTEGER32 there, UNSIGNED32 in CiA 406
    # and a mapping into the wrong direction is found
    ours = cantools.database.load_file(str(DBC / "cia408_pdo.dbc"))
    od_dv = canopen.import_od(str(DBC / "cia408_directional_valve.eds"), 16)
    wrong = (MapEntry(0x6041, 0, 16), MapEntry(0x6300, 1, 16))  # a status word into an RPDO
    problems = message_problems(ours.get_message_by_name("DV_RPDO2"), wrong, od_dv, "rpdo")
    assert any("cannot be mapped into a RPDO" in p for p in problems)


def test_scalings_agree_with_the_codec() -> None:
    p = load_network_profile()
    s = p.scaling
    codec = pdo_codec(p)
    krv = PlantParams().prv_gain_pa_per_v
    sig = {name: m.fields[name] for m in codec.messages("command") for name in m.fields}
    assert sig["u1_v"].scale == pytest.approx(100 / s.setpoint_full_scale)
    assert sig["u1_v"].si_per_unit == pytest.approx(s.spool_full_scale_v / 100)
    assert sig["u2_v"].si_per_unit == pytest.approx(s.pressure_full_scale_pa / 100 / krv)
    ps = next(m.fields["ps_pa"] for m in codec.messages("telemetry") if "ps_pa" in m.fields)
    assert ps.si_per_unit == pytest.approx(s.pressure_full_scale_pa / 100)
    pos = codec.messages("position")[0].fields["position_m"]
    assert pos.scale == pytest.approx(s.position_step_m) and pos.offset == s.position_zero_m
    # the device-unit conversions
    assert s.spool_raw(10.0) == 16384 and s.spool_v(-8192) == -5.0
    assert s.pressure_raw(10.5e6) == 8192 and s.pressure_pa(16384) == 21e6
    assert s.position_raw(0.0123) == 2123000
    assert s.position_m(2123000) == pytest.approx(0.0123, abs=1e-12)
    assert Scaling().setpoint_full_scale == 16384  # not the 32-bit 100000


def test_codec_round_trip_of_a_command() -> None:
    codec = pdo_codec(load_network_profile())
    enc = codec.message_encoder("PV_RPDO2")
    frame = enc.encode([5.0 if n == "u2_v" else 0x0F for n in enc.field_names])
    assert frame.arbitration_id == 0x311 and frame.data == bytes.fromhex("0f000020")  # 8192: 50 %
    assert codec.decode(*frame).fields == {"u2_v": pytest.approx(5.0), "mode": 15.0}


def _variant(tmp_path: Path, old: str, new: str) -> Path:
    text = (DBC / "cia408.toml").read_text()
    assert old in text
    path = tmp_path / "variant.toml"
    path.write_text(text.replace(old, new, 1).replace('"cia4', f'"{DBC}/cia4'))
    return path


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("node_id = 16", "node_id = 5", "distinct"),
        ("node_id = 16", "node_id = 200", "1..127"),
        ('timing = "sync"', 'timing = "fast"', "timing"),
        ("cob_id = 0x291", "cob_id = 0x290", "share a COB-ID"),
        ("cob_id = 0x291", "cob_id = 0x601", "not a PDO identifier"),
        ('eds = "cia408_pressure_valve.eds"', 'eds = "missing.eds"', "does not exist"),
        ('mapping = ["6041:00/16", "6381:01/16"]', 'mapping = ["6041:00/12"]', "whole bytes"),
        ('mapping = ["6041:00/16", "6381:01/16"]', 'mapping = ["6041-16"]', "bad mapping entry"),
        ("pressure_full_scale_pa = 21.0e6", "pressure_full_scale_pa = -1.0", "finite and > 0"),
    ],
)
def test_bad_profiles_are_refused(tmp_path: Path, old: str, new: str, message: str) -> None:
    with pytest.raises(ProfileError, match=message):
        load_network_profile(_variant(tmp_path, old, new))


def test_unknown_profile() -> None:
    with pytest.raises(ProfileError, match="not found"):
        load_network_profile("no-such-profile")
