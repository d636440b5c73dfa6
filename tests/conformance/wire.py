"""The wire protocol of docs/protocol.md, implemented from that page, the DBC and the profile TOML.

Nothing here comes from the project's packages (``hil``, ``controller``, ``plant_emulator``): a
foreign node written from the document alone. cantools reads the DBC (section 1: the DBC is the
only description of the frames), ``tomllib`` reads the device profile.

- :func:`crc8` / :func:`e2e_crc`: section 2 (CRC-8, polynomial 0x1D, initial value 0x00, no
  reflection, no final XOR, over the Data ID low byte, high byte, then the payload bytes except
  the CRC byte).
- :class:`AliveTx` / :class:`AliveRx`: section 2.1 (the sender's counter 0..14 and the receiver's
  classification INITIAL / OK / OK_SOME_LOST / REPEATED / WRONG_SEQUENCE).
- :func:`unwrap`: section 2.2 (the 16-bit sample counter's signed distance).
- :class:`Codec`: section 1.1 (raw = round((value / si_per_unit - offset) / scale), unfilled
  fields, range checks) with the E2E header of section 2.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cantools

REPO = Path(__file__).resolve().parents[2]
DBC_DIR = REPO / "dbc"

# --------------------------------------------------------------------------------------------
# section 2: CRC


def crc8(data: bytes, poly: int = 0x1D, init: int = 0x00, xorout: int = 0x00) -> int:
    """Bitwise MSB-first CRC-8 (no reflection). The defaults are the protocol's parameter set."""
    crc = init & 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ xorout


def crc8_sae_j1850(data: bytes) -> int:
    """The catalogue CRC-8/SAE-J1850 (init 0xFF, final XOR 0xFF): for contrast only."""
    return crc8(data, init=0xFF, xorout=0xFF)


def e2e_crc_input(data_id: int, data: bytes, crc_byte: int = 0) -> bytes:
    """The bytes the CRC runs over: Data ID low byte, high byte, then every payload byte except
    the CRC byte, in order."""
    payload = bytes(b for i, b in enumerate(data) if i != crc_byte)
    return bytes([data_id & 0xFF, (data_id >> 8) & 0xFF]) + payload


def e2e_crc(data_id: int, data: bytes, crc_byte: int = 0) -> int:
    return crc8(e2e_crc_input(data_id, data, crc_byte))


# --------------------------------------------------------------------------------------------
# section 2.1: alive counter

ALIVE_MOD = 15  # 0..14; 15 is never sent


class AliveTx:
    """A sender's alive counter of one message: 0, 1, ..., 14, 0, ... (every transmission)."""

    def __init__(self, start: int = 0) -> None:
        self.next_value = start % ALIVE_MOD
        self.last: int | None = None

    def take(self) -> int:
        value = self.next_value
        self.last = value
        self.next_value = (value + 1) % ALIVE_MOD
        return value

    def skip(self, n: int = 1) -> None:
        """Consume n values without sending them (a frame lost on the wire)."""
        for _ in range(n):
            self.take()

    def peek(self, ahead: int = 0) -> int:
        return (self.next_value + ahead) % ALIVE_MOD


INITIAL, OK, OK_SOME_LOST, REPEATED, WRONG_SEQUENCE = (
    "INITIAL",
    "OK",
    "OK_SOME_LOST",
    "REPEATED",
    "WRONG_SEQUENCE",
)


class AliveRx:
    """A receiver's classification of a frame that passed its CRC (section 2.1)."""

    def __init__(self) -> None:
        self.last: int | None = None

    def classify(self, alive: int) -> str:
        if self.last is None:
            status = INITIAL
        else:
            delta = (alive - self.last) % ALIVE_MOD
            status = {1: OK, 2: OK_SOME_LOST, 0: REPEATED}.get(delta, WRONG_SEQUENCE)
        if status != REPEATED:
            self.last = alive
        return status


# --------------------------------------------------------------------------------------------
# section 2.2: sample counter


def distance(new16: int, old16: int) -> int:
    """Signed distance d = ((new - old + 32768) mod 65536) - 32768."""
    return ((new16 - old16 + 32768) % 65536) - 32768


class Unwrapper:
    """k from the 16-bit SampleCounter, starting from the first counter seen."""

    def __init__(self) -> None:
        self.k: int | None = None

    def __call__(self, counter16: int) -> int:
        if self.k is None:
            self.k = counter16
            return counter16
        k = self.k + distance(counter16, self.k % 65536)
        self.k = max(self.k, k)
        return k


# --------------------------------------------------------------------------------------------
# section 1: profiles and the codec

_SI_PER_UNIT = {
    "": 1.0,
    "m": 1.0,
    "mm": 1e-3,
    "um": 1e-6,
    "V": 1.0,
    "mV": 1e-3,
    "bar": 1e5,
    "L/min": 1e-3 / 60.0,
    "J": 1.0,
    "W": 1.0,
    "m/s": 1.0,
    "m/s^2": 1.0,
    "m/s^3": 1.0,
}


@dataclass
class Field:
    name: str  # logical field (u1_v, ...)
    signal: str
    si_per_unit: float | None = None  # None: from the signal's unit
    values: dict[int, int] | None = None  # logical word -> raw (enumerations of the profile)


@dataclass
class MessageSpec:
    name: str
    frame_id: int
    length: int
    group: str
    crc: str | None
    alive: str | None
    sample: str | None
    fields: dict[str, Field]
    data_id: int | None
    msg: Any = field(repr=False)


class Codec:
    """Frames of one device profile, from its TOML and DBC only."""

    def __init__(self, profile: str = "default") -> None:
        path = DBC_DIR / f"{profile}.toml"
        with path.open("rb") as f:
            self.toml = tomllib.load(f)
        self.db = cantools.database.load_file(str(DBC_DIR / self.toml["dbc"]))
        self.specs: dict[str, MessageSpec] = {}
        for name, entry in self.toml["messages"].items():
            msg = self.db.get_message_by_name(name)
            fields: dict[str, Field] = {}
            for logical, spec in entry.get("fields", {}).items():
                if isinstance(spec, str):
                    fields[logical] = Field(logical, spec)
                else:
                    values = spec.get("values")
                    fields[logical] = Field(
                        logical,
                        spec["signal"],
                        spec.get("si_per_unit"),
                        {int(k): int(v) for k, v in values.items()} if values else None,
                    )
            data_id = None
            attr = msg.dbc.attributes.get("E2E_DataID") if msg.dbc else None
            if attr is not None and entry.get("crc"):
                data_id = int(attr.value)
            self.specs[name] = MessageSpec(
                name,
                msg.frame_id,
                msg.length,
                entry.get("group", ""),
                entry.get("crc"),
                entry.get("alive"),
                entry.get("sample"),
                fields,
                data_id,
                msg,
            )
        self.by_id = {s.frame_id: s for s in self.specs.values()}

    def spec(self, name_or_id: str | int) -> MessageSpec:
        if isinstance(name_or_id, int):
            return self.by_id[name_or_id]
        return self.specs[name_or_id]

    def signal(self, message: str, signal: str) -> Any:
        return self.spec(message).msg.get_signal_by_name(signal)

    def si_per_unit(self, f: Field, sig: Any) -> float:
        if f.si_per_unit is not None:
            return f.si_per_unit
        return _SI_PER_UNIT[sig.unit or ""]

    def crc_byte(self, spec: MessageSpec) -> int:
        assert spec.crc is not None
        sig = spec.msg.get_signal_by_name(spec.crc)
        assert sig.start % 8 == 0 and sig.length == 8, "the CRC is byte-aligned 8 bits"
        return sig.start // 8

    # ---- encoding

    def raw_of(self, spec: MessageSpec, logical: str, value: float) -> int:
        f = spec.fields[logical]
        sig = spec.msg.get_signal_by_name(f.signal)
        if f.values is not None:
            return f.values[int(value)]
        return round((value / self.si_per_unit(f, sig) - sig.offset) / sig.scale)

    def encode(
        self,
        name: str,
        values: dict[str, float] | None = None,
        *,
        alive: int | None = None,
        sample: int | None = None,
        raw: dict[str, int] | None = None,
        crc: int | None = None,
    ) -> bytes:
        """A frame from logical values (SI) and/or raw signal values; the CRC is computed unless
        given. No range check: tests build bad frames with it (use :meth:`in_range`)."""
        spec = self.spec(name)
        raws: dict[str, int] = {}
        for sig in spec.msg.signals:  # section 1.1: unfilled -> DBC minimum if positive, else 0
            minimum = sig.minimum if sig.minimum is not None else 0
            raws[sig.name] = round((minimum - sig.offset) / sig.scale) if minimum > 0 else 0
        for logical, value in (values or {}).items():
            raws[spec.fields[logical].signal] = self.raw_of(spec, logical, value)
        if spec.alive and alive is not None:
            raws[spec.alive] = alive
        if spec.sample and sample is not None:
            raws[spec.sample] = sample % 65536
        raws.update(raw or {})
        data = bytearray(pack_raw(spec.msg, raws))
        if spec.crc:
            assert spec.data_id is not None
            cb = self.crc_byte(spec)
            data[cb] = e2e_crc(spec.data_id, bytes(data), cb) if crc is None else crc
        return bytes(data)

    # ---- decoding

    def decode(self, frame_id: int, data: bytes) -> Decoded:
        spec = self.by_id[frame_id]
        raws = unpack_raw(spec.msg, data)
        crc_ok = True
        if spec.crc:
            assert spec.data_id is not None
            cb = self.crc_byte(spec)
            crc_ok = data[cb] == e2e_crc(spec.data_id, data, cb)
        values: dict[str, float] = {}
        in_range = True
        for logical, f in spec.fields.items():
            sig = spec.msg.get_signal_by_name(f.signal)
            r = raws[f.signal]
            phys = r * sig.scale + sig.offset
            if sig.minimum is not None and phys < sig.minimum - 1e-12 * max(1, abs(sig.minimum)):
                in_range = False
            if sig.maximum is not None and phys > sig.maximum + 1e-12 * max(1, abs(sig.maximum)):
                in_range = False
            if f.values is not None:
                inverse = {v: k for k, v in f.values.items()}
                values[logical] = inverse.get(r, -1)
            else:
                values[logical] = phys * self.si_per_unit(f, sig)
        return Decoded(
            spec.name,
            frame_id,
            bytes(data),
            raws,
            values,
            crc_ok,
            len(data) == spec.length,
            in_range,
            raws.get(spec.alive) if spec.alive else None,
            raws.get(spec.sample) if spec.sample else None,
        )


@dataclass
class Decoded:
    name: str
    frame_id: int
    data: bytes
    raw: dict[str, int]
    values: dict[str, float]
    crc_ok: bool
    dlc_ok: bool
    in_range: bool
    alive: int | None
    sample: int | None


def pack_raw(msg: Any, raws: dict[str, int]) -> bytes:
    """Little-endian (Intel) bit packing of raw signal values, done by hand (not cantools), so
    that the vectors test checks two independent encoders against the document."""
    word = 0
    for sig in msg.signals:
        assert sig.byte_order == "little_endian", "the profiles use Intel signals only"
        r = raws.get(sig.name, 0) & ((1 << sig.length) - 1)  # two's complement for signed
        word |= r << sig.start
    return word.to_bytes(msg.length, "little")


def unpack_raw(msg: Any, data: bytes) -> dict[str, int]:
    word = int.from_bytes(bytes(data[: msg.length]).ljust(msg.length, b"\0"), "little")
    out: dict[str, int] = {}
    for sig in msg.signals:
        r = (word >> sig.start) & ((1 << sig.length) - 1)
        if sig.is_signed and r >> (sig.length - 1):
            r -= 1 << sig.length
        out[sig.name] = r
    return out


# enumerations of the default profile (DBC VAL_ tables)
DISABLE, HOLD, ACTIVE = 0, 1, 2
VALVE_DISABLED, VALVE_HOLD, VALVE_ACTIVE, VALVE_FAULT = 0, 1, 2, 3
CTRL_INIT, CTRL_ACTIVE, CTRL_FAULT, CTRL_HOLD = 0, 1, 2, 3
