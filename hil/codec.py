"""One codec between CAN frames and SI values, compiled from a DBC plus a device profile.

The DBC (read with cantools) is the only description of the frames: IDs, lengths, signal
positions, byte orders, scales, offsets, ranges, units and the E2E Data IDs (message attribute
``E2E_DataID``). The profile (a small TOML file next to the DBC) only says which message carries
which *logical* field of the controller's I/O (``position_m``, ``u1_v``, ``u2_v``, ...) and which
signals are the E2E CRC, alive counter and sample counter. A rig with other IDs, scales and byte
orders is served by a new DBC plus profile; no code changes.

Signal layouts are compiled once into shift/mask form (Intel and Motorola), so encoding and
decoding cost a few microseconds; tests check the bytes against cantools' own encoder.

Pure: no bus, no clock. A frame is a :class:`Frame` (id, data); the I/O layer sends it.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import cantools

from hil.e2e import COUNTER_MODULUS, e2e_p01_crc
from hil.errors import DecodeError, EncodeError, ProfileError
from plant_emulator.params import BAR, LPM

DBC_DIR = Path(__file__).resolve().parent.parent / "dbc"
BUILTIN_PROFILES = {"default": DBC_DIR / "default.toml", "canopen": DBC_DIR / "canopen.toml"}

#: SI value of one DBC unit. A signal whose unit is not here needs ``si_per_unit`` in the profile.
UNIT_TO_SI: dict[str, float] = {
    "": 1.0,
    "m": 1.0,
    "mm": 1e-3,
    "um": 1e-6,
    "V": 1.0,
    "mV": 1e-3,
    "Pa": 1.0,
    "bar": BAR,
    "L/min": LPM,
    "m^3/s": 1.0,
    "W": 1.0,
    "J": 1.0,
    "m/s": 1.0,
    "m/s^2": 1.0,
    "m/s^3": 1.0,
    "s": 1.0,
}

#: Logical fields per group, and whether a profile must map them.
GROUP_FIELDS: dict[str, dict[str, bool]] = {
    "position": {"position_m": True, "sensor_status": False},
    "command": {"u1_v": True, "u2_v": True, "mode": False},
    "telemetry": {
        "p1_pa": False,
        "p2_pa": False,
        "ps_pa": False,
        "valve_state": False,
        "velocity_mps": False,
        "supply_flow_m3ps": False,
        "power_drawn_w": False,
        "energy_drawn_j": False,
        "energy_throttle_j": False,
        "rejected_frames": False,
        "missed_samples": False,
        "watchdog_trips": False,
    },
    "status": {
        "controller_state": False,
        "tracking_error_m": False,
        "velocity_estimate_mps": False,
        "x3_estimate_mps2": False,
        "x4_estimate_mps3": False,
        "d1_estimate_mps2": False,
    },
}
REQUIRED_GROUPS = ("position", "command")
SAMPLE_MODULUS = 1 << 16


class Frame(NamedTuple):
    """A CAN frame as bytes: what the I/O layer puts on a bus."""

    arbitration_id: int
    data: bytes
    is_extended_id: bool = False


class DecodedPart(NamedTuple):
    """One received message decoded to SI: the part of a logical group it carries."""

    group: str
    message: str
    sample: int | None
    alive: int | None
    fields: dict[str, float]


@dataclass(frozen=True)
class CompiledSignal:
    """A DBC signal in shift/mask form, with its SI conversion and limits."""

    name: str
    start: int
    length: int
    big_endian: bool
    signed: bool
    scale: float
    offset: float
    minimum: float | None
    maximum: float | None
    si_per_unit: float
    shift: int  # into the little-endian (Intel) or big-endian (Motorola) integer of the frame
    values: Mapping[int, int] = field(default_factory=dict)  # logical -> raw (e.g. mode words)
    mask: int = 0  # (1 << length) - 1, set in __post_init__

    def __post_init__(self) -> None:
        object.__setattr__(self, "mask", (1 << self.length) - 1)

    def to_raw(self, value_si: float, message: str) -> int:
        if self.values:
            code = int(value_si)
            if code != value_si or code not in self.values:
                raise EncodeError(
                    f"{message}.{self.name}: value {value_si!r} has no code "
                    f"(allowed {sorted(self.values)})"
                )
            return self.values[code]
        if not math.isfinite(value_si):
            raise EncodeError(f"{message}.{self.name}: refusing non-finite value {value_si!r}")
        phys = value_si / self.si_per_unit
        if (self.minimum is not None and phys < self.minimum - 1e-9 * abs(self.scale)) or (
            self.maximum is not None and phys > self.maximum + 1e-9 * abs(self.scale)
        ):
            raise EncodeError(
                f"{message}.{self.name}: {phys!r} is outside the DBC range "
                f"[{self.minimum}, {self.maximum}]"
            )
        raw = round((phys - self.offset) / self.scale)
        lo, hi = (
            (-(1 << (self.length - 1)), (1 << (self.length - 1)) - 1)
            if self.signed
            else (
                0,
                self.mask,
            )
        )
        if not lo <= raw <= hi:
            raise EncodeError(f"{message}.{self.name}: raw {raw} does not fit {self.length} bits")
        return raw & self.mask

    def from_raw(self, raw: int) -> float:
        if self.signed and raw & (1 << (self.length - 1)):
            raw -= 1 << self.length
        if self.values:
            for code, word in self.values.items():
                if word == raw:
                    return float(code)
            return math.nan  # an unknown mode word: the caller rejects NaN
        return (raw * self.scale + self.offset) * self.si_per_unit

    def in_range(self, raw: int) -> bool:
        """Whether a received raw value decodes inside the DBC's [min, max]."""
        if self.values:
            return raw in self.values.values()
        if self.signed and raw & (1 << (self.length - 1)):
            raw -= 1 << self.length
        phys = raw * self.scale + self.offset
        tol = 1e-9 * abs(self.scale)
        if self.minimum is not None and phys < self.minimum - tol:
            return False
        return not (self.maximum is not None and phys > self.maximum + tol)


@dataclass(frozen=True)
class CompiledMessage:
    """A DBC message bound to a logical group of the profile."""

    name: str
    frame_id: int
    is_extended: bool
    length: int
    group: str
    fields: Mapping[str, CompiledSignal]  # logical field -> signal
    sample: CompiledSignal | None
    alive: CompiledSignal | None
    crc: CompiledSignal | None
    crc_byte: int | None
    data_id: int | None
    cycle_time_ms: int | None


def _compile_signal(
    sig: Any, length_bytes: int, si_per_unit: float | None, values: Mapping[int, int]
) -> CompiledSignal:
    unit = sig.unit or ""
    if si_per_unit is None:
        if values:
            si_per_unit = 1.0
        elif unit in UNIT_TO_SI:
            si_per_unit = UNIT_TO_SI[unit]
        else:
            raise ProfileError(
                f"signal {sig.name}: unit {unit!r} is not known; give si_per_unit in the profile"
            )
    big = sig.byte_order == "big_endian"
    if big:
        msb_index = (sig.start // 8) * 8 + (7 - sig.start % 8)
        shift = 8 * length_bytes - (msb_index + sig.length)
    else:
        shift = sig.start
    if shift < 0 or (not big and sig.start + sig.length > 8 * length_bytes):
        raise ProfileError(f"signal {sig.name} does not fit its {length_bytes}-byte message")
    return CompiledSignal(
        name=sig.name,
        start=sig.start,
        length=sig.length,
        big_endian=big,
        signed=bool(sig.is_signed),
        scale=float(sig.scale),
        offset=float(sig.offset),
        minimum=None if sig.minimum is None else float(sig.minimum),
        maximum=None if sig.maximum is None else float(sig.maximum),
        si_per_unit=float(si_per_unit),
        shift=shift,
        values=dict(values),
    )


@dataclass(frozen=True)
class Profile:
    """A DBC plus the map from logical fields to its messages and signals."""

    name: str
    dbc_path: Path
    messages: tuple[CompiledMessage, ...]

    def group(self, name: str) -> tuple[CompiledMessage, ...]:
        return tuple(m for m in self.messages if m.group == name)


def load_profile(spec: str | Path) -> Profile:
    """Load a profile by built-in name (``default``, ``canopen``) or TOML path."""
    path = BUILTIN_PROFILES.get(str(spec), Path(spec))
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ProfileError(
            f"profile {spec!s} not found (built-in: {', '.join(BUILTIN_PROFILES)}, or a TOML path)"
        ) from None
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ProfileError(f"cannot read profile {path}: {exc}") from exc
    dbc_path = (path.parent / doc.get("dbc", "")).resolve()
    try:
        db = cantools.database.load_file(str(dbc_path), strict=True)
    except Exception as exc:  # cantools raises several types; all mean "unusable DBC"
        raise ProfileError(f"cannot load DBC {dbc_path}: {exc}") from exc
    compiled = []
    for msg_name, spec_m in doc.get("messages", {}).items():
        compiled.append(_compile_message(db, msg_name, spec_m, path))
    profile = Profile(
        name=str(doc.get("name", path.stem)), dbc_path=dbc_path, messages=tuple(compiled)
    )
    _validate(profile, path)
    return profile


def _compile_message(
    db: Any, msg_name: str, spec: Mapping[str, Any], path: Path
) -> CompiledMessage:
    try:
        msg = db.get_message_by_name(msg_name)
    except KeyError:
        raise ProfileError(f"{path.name}: message {msg_name!r} is not in the DBC") from None
    group = spec.get("group")
    if group not in GROUP_FIELDS:
        raise ProfileError(
            f"{path.name}: message {msg_name}: group must be one of {list(GROUP_FIELDS)}"
        )
    signals = {s.name: s for s in msg.signals}

    def sig(
        name: str | None, si: float | None = None, values: Mapping[int, int] | None = None
    ) -> CompiledSignal | None:
        if name is None:
            return None
        if name not in signals:
            raise ProfileError(f"{path.name}: signal {name!r} is not in message {msg_name}")
        return _compile_signal(signals[name], msg.length, si, values or {})

    fields: dict[str, CompiledSignal] = {}
    for logical, binding in spec.get("fields", {}).items():
        if logical not in GROUP_FIELDS[group]:
            raise ProfileError(
                f"{path.name}: {msg_name}: unknown field {logical!r} for group {group} "
                f"(known: {sorted(GROUP_FIELDS[group])})"
            )
        if isinstance(binding, str):
            binding = {"signal": binding}
        values = {int(k): int(v) for k, v in binding.get("values", {}).items()}
        compiled = sig(binding["signal"], binding.get("si_per_unit"), values)
        assert compiled is not None
        fields[logical] = compiled
    crc = sig(spec.get("crc"))
    crc_byte = None
    data_id = None
    if crc is not None:
        if crc.length != 8 or crc.big_endian or crc.start % 8:
            raise ProfileError(
                f"{path.name}: {msg_name}: the CRC must be a byte-aligned 8-bit signal"
            )
        crc_byte = crc.start // 8
        attr = msg.dbc.attributes.get("E2E_DataID") if msg.dbc is not None else None
        if attr is None:
            raise ProfileError(
                f"{path.name}: {msg_name} has a CRC but no E2E_DataID attribute in the DBC"
            )
        data_id = int(attr.value)
    cycle = msg.dbc.attributes.get("GenMsgCycleTime") if msg.dbc is not None else None
    return CompiledMessage(
        name=msg_name,
        frame_id=msg.frame_id,
        is_extended=bool(msg.is_extended_frame),
        length=msg.length,
        group=group,
        fields=fields,
        sample=sig(spec.get("sample")),
        alive=sig(spec.get("alive")),
        crc=crc,
        crc_byte=crc_byte,
        data_id=data_id,
        cycle_time_ms=None if cycle is None else int(cycle.value),
    )


def _validate(profile: Profile, path: Path) -> None:
    for group in REQUIRED_GROUPS:
        msgs = profile.group(group)
        if not msgs:
            raise ProfileError(f"{path.name}: no message carries the {group!r} group")
        mapped = {f for m in msgs for f in m.fields}
        missing = [f for f, required in GROUP_FIELDS[group].items() if required and f not in mapped]
        if missing:
            raise ProfileError(f"{path.name}: group {group!r} does not map {missing}")
        if any(m.sample is None for m in msgs):
            raise ProfileError(f"{path.name}: every {group!r} message needs a sample counter")
    ids = [m.frame_id for m in profile.messages]
    if len(set(ids)) != len(ids):
        raise ProfileError(f"{path.name}: two profile messages share a CAN ID")


class Codec:
    """Encode logical groups to frames and decode frames to :class:`DecodedPart`.

    Transmit-side alive counters live here (one per message), so a codec instance belongs to one
    sender. Decoding keeps no state: receive-side supervision is the caller's (``hil.e2e``).
    """

    def __init__(self, profile: Profile) -> None:
        self.profile = profile
        self._by_id = {(m.frame_id, m.is_extended): m for m in profile.messages}
        self._groups = {g: profile.group(g) for g in GROUP_FIELDS}
        self._alive = {m.name: 0 for m in profile.messages}

    def messages(self, group: str) -> tuple[CompiledMessage, ...]:
        return self._groups[group]

    def known_ids(self) -> set[int]:
        return {m.frame_id for m in self.profile.messages}

    def encode(
        self, group: str, values: Mapping[str, float], sample: int | None = None
    ) -> list[Frame]:
        """One frame per message of ``group`` that carries any of ``values``.

        Raises :class:`EncodeError` if a value is NaN, inf or out of its DBC range: nothing of
        the group is returned then, so a partly valid command never goes out.
        """
        frames = []
        for m in self._groups[group]:
            if not any(f in values for f in m.fields):
                continue
            frames.append(self._encode_message(m, values, sample))
        return frames

    def _encode_message(
        self, m: CompiledMessage, values: Mapping[str, float], sample: int | None
    ) -> Frame:
        le = 0
        be = 0
        for logical, sig in m.fields.items():
            if logical in values:
                raw = sig.to_raw(values[logical], m.name)
            elif sig.minimum is not None and sig.minimum > 0:  # keep absent fields in range
                raw = sig.to_raw(sig.minimum * sig.si_per_unit, m.name)
            else:
                continue
            if sig.big_endian:
                be |= raw << sig.shift
            else:
                le |= raw << sig.shift
        if m.sample is not None:
            if sample is None:
                raise EncodeError(f"{m.name}: a sample counter is required")
            raw = sample % SAMPLE_MODULUS
            if m.sample.big_endian:
                be |= raw << m.sample.shift
            else:
                le |= raw << m.sample.shift
        if m.alive is not None:
            raw = self._alive[m.name]
            if m.alive.big_endian:
                be |= raw << m.alive.shift
            else:
                le |= raw << m.alive.shift
            self._alive[m.name] = (raw + 1) % COUNTER_MODULUS
        n = m.length
        if be:
            le |= int.from_bytes(be.to_bytes(n, "big"), "little")
        data = le.to_bytes(n, "little")
        cb = m.crc_byte
        if cb is not None and m.data_id is not None:
            crc = e2e_p01_crc(m.data_id, data[:cb] + data[cb + 1 :])
            data = data[:cb] + bytes((crc,)) + data[cb + 1 :]
        return Frame(m.frame_id, data, m.is_extended)

    def decode(self, arbitration_id: int, data: bytes, is_extended_id: bool = False) -> DecodedPart:
        """Decode one received frame; :class:`DecodeError` with a ``reason`` if it is unusable."""
        m = self._by_id.get((arbitration_id, is_extended_id))
        if m is None:
            raise DecodeError("unknown_id", f"unknown CAN ID 0x{arbitration_id:X}")
        if len(data) != m.length:
            raise DecodeError(
                "wrong_dlc", f"{m.name} (0x{m.frame_id:X}): DLC {len(data)}, expected {m.length}"
            )
        if m.crc_byte is not None and m.data_id is not None:
            expected = e2e_p01_crc(m.data_id, data[: m.crc_byte] + data[m.crc_byte + 1 :])
            if data[m.crc_byte] != expected:
                raise DecodeError(
                    "wrong_crc",
                    f"{m.name}: CRC 0x{data[m.crc_byte]:02X}, expected 0x{expected:02X}",
                )
        le = int.from_bytes(data, "little")
        be = int.from_bytes(data, "big")

        def raw(sig: CompiledSignal) -> int:
            return ((be if sig.big_endian else le) >> sig.shift) & sig.mask

        fields = {}
        for logical, sig in m.fields.items():
            r = raw(sig)
            if not sig.in_range(r):
                raise DecodeError(
                    "out_of_range", f"{m.name}.{sig.name}: raw {r} decodes outside its DBC range"
                )
            fields[logical] = sig.from_raw(r)
        alive = None
        if m.alive is not None:
            alive = raw(m.alive)
            if alive >= COUNTER_MODULUS:
                raise DecodeError("out_of_range", f"{m.name}: alive counter {alive} is not 0..14")
        sample = raw(m.sample) if m.sample is not None else None
        return DecodedPart(m.group, m.name, sample, alive, fields)


def sample_delta(new: int, old: int) -> int:
    """Signed distance between two 16-bit sample counters (-32768..32767)."""
    d = (new - old) % SAMPLE_MODULUS
    return d - SAMPLE_MODULUS if d >= SAMPLE_MODULUS // 2 else d
