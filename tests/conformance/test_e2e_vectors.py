"""docs/protocol.md section 2: the E2E test vectors, against this suite's CRC (implemented from the
text of section 2) and against cantools' encoding of the same values from the DBC.

The document's table, row by row: the parameter set's check value, the catalogue CRC-8/SAE-J1850
for contrast, the CRC input bytes and CRC of one SensorPosition and one ValveCommand, and the two
complete frames. Plus the helpers of sections 2.1 and 2.2 checked against the rules as written.
"""

import cantools
import pytest

from .wire import (
    DBC_DIR,
    INITIAL,
    OK,
    OK_SOME_LOST,
    REPEATED,
    WRONG_SEQUENCE,
    AliveRx,
    AliveTx,
    Codec,
    Unwrapper,
    crc8,
    crc8_sae_j1850,
    distance,
    e2e_crc,
    e2e_crc_input,
    pack_raw,
)

CHECK_INPUT = b"123456789"

# (message, Data ID, raw signal values, document's CRC input, document's CRC, document's frame)
VECTORS = [
    pytest.param(
        "SensorPosition",
        0x1100,
        {"AliveCounter": 3, "SensorStatus": 0, "SampleCounter": 7, "Position": 0.0123},
        "00 11 03 07 00 78 e0 01 00",
        0x55,
        "100#5503070078E00100",
        id="SensorPosition",
    ),
    pytest.param(
        "ValveCommand",
        0x1110,
        {"AliveCounter": 5, "Mode": 2, "SampleCounter": 7, "U1": 1.234, "U2": 2.5},
        "10 11 25 07 00 d2 04 c4 09",
        0x12,
        "110#12250700D204C409",
        id="ValveCommand",
    ),
]


def candump(frame_id: int, data: bytes) -> str:
    return f"{frame_id:03X}#{data.hex().upper()}"


def test_crc_check_value_of_the_parameter_set() -> None:
    assert crc8(CHECK_INPUT) == 0x37
    # the same parameters spelled out: polynomial 0x1D, init 0x00, no reflection, no final XOR
    assert crc8(CHECK_INPUT, poly=0x1D, init=0x00, xorout=0x00) == 0x37


def test_catalogue_crc8_sae_j1850_for_contrast() -> None:
    assert crc8_sae_j1850(CHECK_INPUT) == 0x4B
    assert crc8_sae_j1850(CHECK_INPUT) != crc8(CHECK_INPUT)


def test_autosar_chained_calls_cancel() -> None:
    """Section 2: Crc_CalculateCRC8 chained with start value 0xFF and final XOR 0xFF per call
    (the first call's start value 0xFF XOR 0xFF = 0) equals one run with init 0, no final XOR."""

    def autosar_call(data: bytes, start: int) -> int:  # Crc_CalculateCRC8, not the first call
        return crc8(data, init=start ^ 0xFF, xorout=0xFF)

    data = bytes([0x00, 0x11]) + bytes.fromhex("03070078e00100")
    crc = 0xFF
    for chunk in (data[:1], data[1:2], data[2:]):
        crc = autosar_call(chunk, crc)
    assert crc ^ 0xFF == crc8(data) == 0x55


@pytest.mark.parametrize(("name", "data_id", "raw_values", "crc_in", "crc", "frame"), VECTORS)
def test_vector_frames(
    name: str, data_id: int, raw_values: dict, crc_in: str, crc: int, frame: str
) -> None:
    codec = Codec("default")
    spec = codec.spec(name)
    assert spec.data_id == data_id, "the Data ID is the DBC's E2E_DataID attribute"
    db = cantools.database.load_file(str(DBC_DIR / "hil_ehs.dbc"))
    msg = db.get_message_by_name(name)

    # this suite's own bit packing (not cantools) with the CRC byte still 0
    phys = dict(raw_values)
    raws = {s.name: round((phys.get(s.name, 0) - s.offset) / s.scale) for s in msg.signals}
    mine = pack_raw(msg, raws)
    # cantools' encoding of the same values from the DBC
    by_cantools = msg.encode({"CRC": 0, **phys}, scaling=True, strict=True)
    assert mine == by_cantools

    assert e2e_crc_input(data_id, mine, 0) == bytes.fromhex(crc_in)
    assert crc8(bytes.fromhex(crc_in)) == crc
    assert e2e_crc(data_id, mine, 0) == crc

    complete_cantools = msg.encode({"CRC": crc, **phys}, scaling=True, strict=True)
    assert candump(msg.frame_id, complete_cantools) == frame
    # the codec of this suite, from logical SI values
    spec_fields = {f.signal: f.name for f in spec.fields.values()}
    logical = {spec_fields[s]: v for s, v in phys.items() if s in spec_fields}
    ours = codec.encode(name, logical, alive=phys["AliveCounter"], sample=phys["SampleCounter"])
    assert candump(spec.frame_id, ours) == frame

    # and back: cantools decodes the document's frame to the same values
    decoded = msg.decode(bytes.fromhex(frame.split("#")[1]), decode_choices=False)
    assert decoded["CRC"] == crc
    for sig, value in phys.items():
        assert decoded[sig] == pytest.approx(value, abs=1e-9)
    assert codec.decode(msg.frame_id, complete_cantools).crc_ok


def test_a_changed_byte_or_data_id_breaks_the_crc() -> None:
    codec = Codec("default")
    good = bytes.fromhex("5503070078E00100")
    assert codec.decode(0x100, good).crc_ok
    for i in range(1, 8):
        bad = bytearray(good)
        bad[i] ^= 0x01
        assert not codec.decode(0x100, bytes(bad)).crc_ok, f"byte {i}"
    # the Data ID is part of the CRC: the same payload under ValveCommand's Data ID differs
    assert e2e_crc(0x1110, good, 0) != 0x55


def test_rounding_half_to_even() -> None:
    """Section 1.1: raw = round((value / si_per_unit - offset) / scale), round half to even."""
    codec = Codec("default")
    spec = codec.spec("ValveCommand")
    assert codec.raw_of(spec, "u1_v", 0.0025) == 2  # 2.5 mV -> 2
    assert codec.raw_of(spec, "u1_v", 0.0035) == 4  # 3.5 mV -> 4
    assert codec.raw_of(spec, "u1_v", -0.0025) == -2


def test_alive_counter_sequence() -> None:
    """Section 2.1: 0, 1, ..., 14, 0, ...; 15 is never sent."""
    tx = AliveTx()
    seq = [tx.take() for _ in range(40)]
    assert seq[:16] == [*range(15), 0]
    assert 15 not in seq


def test_alive_counter_classification() -> None:
    rx = AliveRx()
    assert rx.classify(5) == INITIAL
    assert rx.classify(6) == OK
    assert rx.classify(8) == OK_SOME_LOST
    assert rx.classify(8) == REPEATED
    assert rx.classify(12) == WRONG_SEQUENCE  # delta 4
    assert rx.classify(13) == OK  # resynchronised on the wrong-sequence frame
    assert rx.classify(0) == OK_SOME_LOST  # 13 -> 0 is delta 2 (mod 15)
    assert rx.classify(14) == WRONG_SEQUENCE  # delta 14


def test_sample_counter_unwrapping() -> None:
    """Section 2.2: d = ((new - old + 32768) mod 65536) - 32768, k_new = k_old + d."""
    assert distance(0, 65535) == 1
    assert distance(65535, 0) == -1
    assert distance(32767, 0) == 32767
    assert distance(32768, 0) == -32768
    un = Unwrapper()
    ks = [un(c) for c in (65533, 65534, 65535, 0, 1, 2)]
    assert ks == [65533, 65534, 65535, 65536, 65537, 65538]
