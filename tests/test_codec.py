"""Wire format: exact bytes, E2E CRC and counter vectors, strict ranges, DBC-driven scaling."""

import math
import random
from pathlib import Path

import cantools
import pytest

from hil.codec import Codec, Frame, load_profile, sample_delta
from hil.e2e import COUNTER_MODULUS, crc8_j1850, e2e_p01_crc
from hil.errors import DecodeError, EncodeError, ProfileError
from hil.frames import (
    GroupAssembler,
    Mode,
    PositionSample,
    ValveCommand,
    command_from_fields,
    encode_command,
    encode_position,
)

DBC_DIR = Path(__file__).resolve().parent.parent / "dbc"


def test_crc8_sae_j1850_check_value() -> None:
    # The catalogued check value of CRC-8/SAE-J1850 (init 0xFF, xorout 0xFF) for "123456789".
    assert crc8_j1850(b"123456789") == 0x4B


def _bitwise_crc(data: bytes) -> int:
    crc = 0x00
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


def _autosar_chain(data_id: int, payload: bytes) -> int:
    """AUTOSAR's call sequence: Crc_CalculateCRC8(.., start 0xFF, not first) chained, then ^0xFF."""

    def call(chunk: bytes, start: int) -> int:
        return crc8_j1850(chunk, init=start ^ 0xFF, xorout=0xFF)

    crc = call(bytes([data_id & 0xFF]), 0xFF)
    crc = call(bytes([data_id >> 8]), crc)
    crc = call(payload, crc)
    return crc ^ 0xFF


@pytest.mark.parametrize("seed", range(20))
def test_e2e_p01_crc_equals_autosar_call_chain_and_bitwise(seed: int) -> None:
    rng = random.Random(seed)
    data_id = rng.randrange(0, 65536)
    payload = bytes(rng.randrange(256) for _ in range(7))
    ref = _autosar_chain(data_id, payload)
    assert e2e_p01_crc(data_id, payload) == ref
    assert ref == _bitwise_crc(bytes([data_id & 0xFF, data_id >> 8]) + payload)


def test_position_frame_exact_bytes() -> None:
    c = Codec(load_profile("default"))
    (f,) = encode_position(c, PositionSample(0x1234, 0.0123456))
    assert f.arbitration_id == 0x100 and not f.is_extended_id
    # byte 0 CRC, byte 1: counter 0 | status 0, bytes 2-3 sample LE, bytes 4-7 position in 0.1 um
    raw = round(0.0123456 / 1e-7)
    assert f.data[1:] == bytes([0x00, 0x34, 0x12]) + raw.to_bytes(4, "little", signed=True)
    assert f.data[0] == e2e_p01_crc(4352, f.data[1:])  # Data ID 0x1100 from the DBC attribute


def test_command_frame_exact_bytes_negative_u1() -> None:
    c = Codec(load_profile("default"))
    (f,) = encode_command(c, ValveCommand(7, -3.21, 2.38, Mode.ACTIVE))
    assert f.arbitration_id == 0x110
    assert f.data[1] == (Mode.ACTIVE << 4) | 0  # mode in the high nibble, alive 0
    assert f.data[2:4] == (7).to_bytes(2, "little")
    assert f.data[4:6] == (-3210).to_bytes(2, "little", signed=True)
    assert f.data[6:8] == (2380).to_bytes(2, "little")


def test_alive_counter_runs_0_to_14() -> None:
    c = Codec(load_profile("default"))
    seen = [c.decode(*encode_position(c, PositionSample(k, 0.0))[0]).alive for k in range(32)]
    assert seen == [k % COUNTER_MODULUS for k in range(32)]
    assert max(seen) == 14


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 0.25, -0.2000001])
def test_position_range_refused_at_encode(bad: float) -> None:
    c = Codec(load_profile("default"))
    with pytest.raises(EncodeError, match="Position"):
        encode_position(c, PositionSample(0, bad))


@pytest.mark.parametrize(("u1", "u2"), [(10.5, 2.0), (math.nan, 2.0), (1.0, -0.1), (1.0, math.inf)])
def test_command_range_refused_and_nothing_returned(u1: float, u2: float) -> None:
    c = Codec(load_profile("default"))
    with pytest.raises(EncodeError):
        encode_command(c, ValveCommand(0, u1, u2))


def test_decode_rejects_wrong_dlc_unknown_id_bad_crc() -> None:
    c = Codec(load_profile("default"))
    (f,) = encode_position(c, PositionSample(3, 0.01))
    with pytest.raises(DecodeError) as e:
        c.decode(f.arbitration_id, f.data[:7])
    assert e.value.reason == "wrong_dlc"
    with pytest.raises(DecodeError) as e:
        c.decode(0x555, f.data)
    assert e.value.reason == "unknown_id"
    flipped = bytes([f.data[0], f.data[1], f.data[2] ^ 0x01, *f.data[3:]])
    with pytest.raises(DecodeError) as e:
        c.decode(f.arbitration_id, flipped)
    assert e.value.reason == "wrong_crc"


def test_decode_rejects_out_of_range_value_with_valid_crc() -> None:
    c = Codec(load_profile("default"))
    payload = bytearray(8)
    payload[4:8] = (3_000_000).to_bytes(4, "little", signed=True)  # 0.3 m > 0.2 m
    payload[0] = e2e_p01_crc(4352, bytes(payload[1:]))
    with pytest.raises(DecodeError) as e:
        c.decode(0x100, bytes(payload))
    assert e.value.reason == "out_of_range"


@pytest.mark.parametrize("profile", ["default", "canopen"])
def test_codec_bytes_equal_cantools_encoder(profile: str) -> None:
    """Our compiled layout against cantools' own packer, every message, random values."""
    prof = load_profile(profile)
    db = cantools.database.load_file(str(prof.dbc_path))
    c = Codec(prof)
    rng = random.Random(1)
    for m in prof.messages:
        msg = db.get_message_by_name(m.name)
        for _ in range(50):
            values = {}
            mapped = {sig.name for sig in m.fields.values()}
            mapped |= {x.name for x in (m.sample, m.alive, m.crc) if x is not None}
            for s in msg.signals:
                if s.name not in mapped:
                    values[s.name] = max(s.minimum or 0, 0)  # unmapped: our encoder writes 0
                    continue
                lo = s.minimum if s.minimum is not None else 0
                hi = s.maximum if s.maximum is not None else 2**s.length - 1
                raw_lo = math.ceil((lo - s.offset) / s.scale)
                raw_hi = math.floor((hi - s.offset) / s.scale)
                values[s.name] = rng.randint(raw_lo, raw_hi) * s.scale + s.offset
            expected = bytearray(msg.encode(values, strict=True))
            logical = {
                f: values[sig.name] * sig.si_per_unit
                for f, sig in m.fields.items()
                if not sig.values
            }
            logical.update(
                {
                    f: next(k for k, w in sig.values.items() if w == values[sig.name])
                    for f, sig in m.fields.items()
                    if sig.values and values[sig.name] in sig.values.values()
                }
            )
            if len(logical) != len(m.fields):
                continue  # a random word that is not one of the mapped mode codes
            sample = int(values[m.sample.name]) if m.sample else None
            ours = c._encode_message(m, logical, sample)
            if m.alive is not None:
                expected[m.alive.start // 8] &= ~(0xF << (m.alive.start % 8)) & 0xFF
                expected[m.alive.start // 8] |= c.decode(*ours).alive << (m.alive.start % 8)
            if m.crc_byte is not None:
                expected[m.crc_byte] = ours.data[m.crc_byte]
            assert ours.data == bytes(expected), m.name


MOTOROLA_DBC = """VERSION ""
NS_ :
BS_:
BU_: A B
BO_ 512 Pos: 8 A
 SG_ Position : 7|32@0- (1E-006,0) [-0.2|0.2] "m" B
 SG_ Counter : 39|16@0+ (1,0) [0|65535] "" B
BO_ 513 Cmd: 6 B
 SG_ U1 : 7|16@0- (0.01,0) [-10|10] "V" A
 SG_ U2 : 23|12@0+ (0.005,0) [0|10] "V" A
 SG_ Counter : 27|16@0+ (1,0) [0|65535] "" A
"""


def _write_rig(tmp_path: Path) -> Path:
    (tmp_path / "rig.dbc").write_text(MOTOROLA_DBC)
    (tmp_path / "rig.toml").write_text(
        'name = "rig"\ndbc = "rig.dbc"\n'
        '[messages.Pos]\ngroup = "position"\nsample = "Counter"\nfields = { position_m = "Position" }\n'
        '[messages.Cmd]\ngroup = "command"\nsample = "Counter"\nfields = { u1_v = "U1", u2_v = "U2" }\n'
    )
    return tmp_path / "rig.toml"


def test_a_rig_with_motorola_byte_order_needs_only_a_dbc_and_a_map(tmp_path: Path) -> None:
    path = _write_rig(tmp_path)
    prof = load_profile(path)
    c = Codec(prof)
    db = cantools.database.load_file(str(tmp_path / "rig.dbc"))
    (f,) = encode_command(c, ValveCommand(513, -4.25, 7.5))
    assert f.data == db.get_message_by_name("Cmd").encode({"U1": -4.25, "U2": 7.5, "Counter": 513})
    part = c.decode(*f)
    assert command_from_fields(part.sample, part.fields) == ValveCommand(513, -4.25, 7.5)
    (p,) = encode_position(c, PositionSample(9, -0.123456))
    assert db.get_message_by_name("Pos").decode(p.data)["Position"] == pytest.approx(-0.123456)


def test_changing_a_scale_in_the_dbc_changes_the_bytes_not_the_code(tmp_path: Path) -> None:
    path = _write_rig(tmp_path)
    before = encode_command(Codec(load_profile(path)), ValveCommand(1, 5.0, 5.0))[0].data
    (tmp_path / "rig.dbc").write_text(
        MOTOROLA_DBC.replace("(0.01,0) [-10|10]", "(0.02,1) [-10|10]")
    )
    c2 = Codec(load_profile(path))
    after = encode_command(c2, ValveCommand(1, 5.0, 5.0))[0]
    assert after.data != before
    assert c2.decode(*after).fields["u1_v"] == pytest.approx(5.0)


def test_canopen_command_spans_two_rpdos_and_assembles() -> None:
    c = Codec(load_profile("canopen"))
    frames = encode_command(c, ValveCommand(42, 10.0, 5.0, Mode.ACTIVE))
    assert [f.arbitration_id for f in frames] == [0x210, 0x211]
    assert int.from_bytes(frames[0].data[2:4], "little", signed=True) == 16384  # +100 %
    assert int.from_bytes(frames[1].data[2:4], "little", signed=True) == 8192  # 50 %
    assert int.from_bytes(frames[0].data[0:2], "little") == 0x000F  # controlword ACTIVE
    asm = GroupAssembler(c, "command")
    assert asm.add(c.decode(*frames[0])) is None
    fields = asm.add(c.decode(*frames[1]))
    assert fields is not None
    assert command_from_fields(42, fields) == ValveCommand(42, 10.0, 5.0, Mode.ACTIVE)


def test_canopen_position_has_1um_resolution() -> None:
    c = Codec(load_profile("canopen"))
    (f,) = encode_position(c, PositionSample(5, 0.0123456))
    assert f.arbitration_id == 0x185
    assert int.from_bytes(f.data[0:4], "little", signed=True) == 12346


def test_profile_errors_are_clear(tmp_path: Path) -> None:
    with pytest.raises(ProfileError, match="not found"):
        load_profile(tmp_path / "nope.toml")
    (tmp_path / "bad.toml").write_text(
        f'dbc = "{DBC_DIR / "hil_ehs.dbc"}"\n[messages.Nope]\ngroup = "position"\n'
    )
    with pytest.raises(ProfileError, match="not in the DBC"):
        load_profile(tmp_path / "bad.toml")
    (tmp_path / "bad2.toml").write_text(
        f'dbc = "{DBC_DIR / "hil_ehs.dbc"}"\n[messages.SensorPosition]\ngroup = "position"\n'
        'sample = "SampleCounter"\nfields = { position_m = "Position" }\n'
    )
    with pytest.raises(ProfileError, match="command"):
        load_profile(tmp_path / "bad2.toml")


def test_sample_counter_distance_wraps() -> None:
    assert sample_delta(0, 65535) == 1
    assert sample_delta(65535, 0) == -1
    assert sample_delta(10, 5) == 5


def test_frame_is_plain_data() -> None:
    f = Frame(0x100, b"\x00" * 8)
    assert f.is_extended_id is False
