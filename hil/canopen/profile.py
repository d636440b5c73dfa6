"""The CANopen network profile (``dbc/cia408.toml``): nodes, PDOs, heartbeats, timeouts, scaling.

Pure: reads a TOML file into frozen dataclasses, validates it (:class:`ProfileError` with the
file and the entry for anything unusable), and converts between device units and SI values.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.core.errors import ProfileError

DBC_DIR = Path(__file__).resolve().parent.parent.parent / "dbc"
BUILTIN = {"cia408": DBC_DIR / "cia408.toml"}
#: Timing modes: ``sync`` (the master's SYNC paces the network), ``event`` (the sensor's cyclic
#: timer paces it), ``lockstep`` (SYNC mode, each SYNC sent when the loop has answered the last).
TIMINGS = ("sync", "event", "lockstep")
ROLES = ("sensor", "directional_valve", "pressure_valve")
PDO_NOT_VALID = 1 << 31


def mode_key(timing: str) -> str:
    """The key of a per-mode value: lockstep runs the SYNC configuration."""
    return "event" if timing == "event" else "sync"


@dataclass(frozen=True)
class MapEntry:
    """One PDO mapping entry (object index, sub-index, length in bits)."""

    index: int
    sub: int
    bits: int

    @property
    def raw(self) -> int:
        """The UNSIGNED32 written to the mapping object: index << 16 | sub << 8 | bits."""
        return self.index << 16 | self.sub << 8 | self.bits

    @staticmethod
    def parse(text: str) -> MapEntry:
        """``"6004:00/32"`` -> MapEntry(0x6004, 0, 32)."""
        try:
            obj, bits = text.split("/")
            index, sub = obj.split(":")
            return MapEntry(int(index, 16), int(sub, 16), int(bits))
        except ValueError:
            raise ProfileError(
                f"bad mapping entry {text!r}: use 'index:sub/bits', e.g. '6004:00/32'"
            ) from None

    @staticmethod
    def from_raw(raw: int) -> MapEntry:
        return MapEntry(raw >> 16 & 0xFFFF, raw >> 8 & 0xFF, raw & 0xFF)

    def __str__(self) -> str:
        return f"{self.index:04X}:{self.sub:02X}/{self.bits}"


def _per_mode(value: Any, what: str) -> dict[str, int]:
    if isinstance(value, int):
        return {"sync": value, "event": value}
    if isinstance(value, Mapping) and set(value) <= {"sync", "event"} and value:
        out = {k: int(v) for k, v in value.items()}
        return {
            "sync": out.get("sync", out.get("event", 0)),
            "event": out.get("event", out.get("sync", 0)),
        }
    raise ProfileError(f"{what}: give a number or {{ sync = ..., event = ... }}, got {value!r}")


@dataclass(frozen=True)
class PdoSpec:
    """One PDO the master configures."""

    kind: str  # "rpdo" (master -> device) or "tpdo" (device -> master)
    number: int  # 1..512
    cob_id: int
    transmission: dict[str, int]
    event_timer_ms: dict[str, int]
    mapping: tuple[MapEntry, ...]
    message: str | None

    @property
    def comm_index(self) -> int:
        return (0x1400 if self.kind == "rpdo" else 0x1800) + self.number - 1

    @property
    def map_index(self) -> int:
        return (0x1600 if self.kind == "rpdo" else 0x1A00) + self.number - 1

    @property
    def length_bytes(self) -> int:
        return sum(e.bits for e in self.mapping) // 8


@dataclass(frozen=True)
class SdoWrite:
    """An SDO download of the configuration, read back after writing."""

    index: int
    sub: int
    value: dict[str, int]  # per timing-mode key


@dataclass(frozen=True)
class NodeSpec:
    role: str
    node_id: int
    eds: Path
    device_type: int  # the low word of 0x1000 the master requires
    vendor_id: int
    product_code: int
    sdo: tuple[SdoWrite, ...]
    rpdos: tuple[PdoSpec, ...]
    tpdos: tuple[PdoSpec, ...]
    control_mode: int | None = None
    setpoint: tuple[int, int] | None = None
    actual: tuple[int, int] | None = None
    hold_setpoint: SdoWrite | None = None

    @property
    def is_valve(self) -> bool:
        return self.role != "sensor"


@dataclass(frozen=True)
class Heartbeat:
    master_producer_ms: int = 50
    device_producer_ms: int = 50
    device_consumer_timeout_ms: int = 150
    master_consumer_timeout_ms: int = 150


@dataclass(frozen=True)
class Timeouts:
    bootup_s: float = 2.0
    sdo_s: float = 0.5
    first_heartbeat_s: float = 0.5
    first_tpdo_s: float = 0.1
    state_step_s: float = 0.1
    rpdo_deadline_ms: int = 20
    missing_tpdo_cycles: int = 5
    missing_tpdo_wait_us: int = 900
    event_timeout_ms: int = 20
    device_consumer_timeout_ms: int | None = None  # overrides Heartbeat's (lockstep)
    master_consumer_timeout_ms: int | None = None


@dataclass(frozen=True)
class Scaling:
    """Device units <-> SI: 16-bit setpoints and actual values, the position value."""

    setpoint_full_scale: int = 16384
    spool_full_scale_v: float = 10.0
    pressure_full_scale_pa: float = 21.0e6
    position_step_nm: int = 100
    position_zero_m: float = -0.2

    @property
    def position_step_m(self) -> float:
        return self.position_step_nm / 1e9

    def spool_raw(self, u1_v: float) -> int:
        return round(u1_v / self.spool_full_scale_v * self.setpoint_full_scale)

    def spool_v(self, raw: int) -> float:
        return raw * self.spool_full_scale_v / self.setpoint_full_scale

    def pressure_raw(self, ps_pa: float) -> int:
        return round(ps_pa / self.pressure_full_scale_pa * self.setpoint_full_scale)

    def pressure_pa(self, raw: int) -> float:
        return raw * self.pressure_full_scale_pa / self.setpoint_full_scale

    def position_raw(self, y_m: float) -> int:
        return round((y_m - self.position_zero_m) / self.position_step_m)

    def position_m(self, raw: int) -> float:
        return raw * self.position_step_m + self.position_zero_m


@dataclass(frozen=True)
class NetworkProfile:
    name: str
    path: Path
    dbc_path: Path
    bitrate: int
    master_node_id: int
    timing: str
    sync_period_us: int
    sync_cob_id: int
    error_behaviour: int
    heartbeat: Heartbeat
    timeouts: Timeouts
    lockstep_timeouts: Timeouts
    scaling: Scaling
    nodes: dict[str, NodeSpec]
    doc: Mapping[str, Any] = field(repr=False, default_factory=dict)

    @property
    def period_s(self) -> float:
        return self.sync_period_us * 1e-6

    def timeouts_for(self, timing: str) -> Timeouts:
        return self.lockstep_timeouts if timing == "lockstep" else self.timeouts

    def consumer_timeouts_ms(self, timing: str) -> tuple[int, int]:
        """(the devices' timeout on the master's heartbeat, the master's on each device's)."""
        t = self.timeouts_for(timing)
        hb = self.heartbeat
        return (
            t.device_consumer_timeout_ms or hb.device_consumer_timeout_ms,
            t.master_consumer_timeout_ms or hb.master_consumer_timeout_ms,
        )

    @property
    def node_ids(self) -> dict[str, int]:
        return {role: n.node_id for role, n in self.nodes.items()}


def _int(doc: Mapping[str, Any], key: str, default: int, where: str) -> int:
    v = doc.get(key, default)
    if not isinstance(v, int) or isinstance(v, bool):
        raise ProfileError(f"{where}.{key} must be an integer, got {v!r}")
    return v


def _pdo(kind: str, d: Mapping[str, Any], where: str) -> PdoSpec:
    try:
        number = int(d["number"])
        cob_id = int(d["cob_id"])
    except (KeyError, TypeError, ValueError):
        raise ProfileError(f"{where}: a PDO needs an integer number and cob_id") from None
    if not 1 <= number <= 512:
        raise ProfileError(f"{where}: PDO number {number} outside 1..512")
    if not 0x181 <= cob_id <= 0x57F:
        raise ProfileError(f"{where}: COB-ID 0x{cob_id:X} is not a PDO identifier (0x181..0x57F)")
    mapping = tuple(MapEntry.parse(str(e)) for e in d.get("mapping", []))
    if sum(e.bits for e in mapping) > 64 or any(e.bits % 8 for e in mapping):
        raise ProfileError(f"{where}: mapping must be whole bytes and at most 64 bits")
    return PdoSpec(
        kind=kind,
        number=number,
        cob_id=cob_id,
        transmission=_per_mode(d.get("transmission", 255), f"{where}.transmission"),
        event_timer_ms=_per_mode(d.get("event_timer_ms", 0), f"{where}.event_timer_ms"),
        mapping=mapping,
        message=d.get("message"),
    )


def _obj_ref(text: str | None, where: str) -> tuple[int, int] | None:
    if text is None:
        return None
    try:
        index, sub = str(text).split(":")
        return int(index, 16), int(sub, 16)
    except ValueError:
        raise ProfileError(f"{where}: bad object reference {text!r} (use 'index:sub')") from None


def _sdo(d: Mapping[str, Any], where: str) -> SdoWrite:
    try:
        return SdoWrite(int(d["index"]), int(d.get("sub", 0)), _per_mode(d["value"], where))
    except KeyError:
        raise ProfileError(f"{where}: an SDO write needs index and value") from None


def _node(role: str, d: Mapping[str, Any], base: Path, name: str) -> NodeSpec:
    where = f"{name}: nodes.{role}"
    node_id = _int(d, "node_id", 0, where)
    if not 1 <= node_id <= 127:
        raise ProfileError(f"{where}.node_id must be 1..127, got {node_id}")
    eds = (base / str(d.get("eds", ""))).resolve()
    if not eds.is_file():
        raise ProfileError(f"{where}.eds: {eds} does not exist")
    hold = d.get("hold_setpoint")
    return NodeSpec(
        role=role,
        node_id=node_id,
        eds=eds,
        device_type=_int(d, "device_type", 0, where),
        vendor_id=_int(d, "vendor_id", 0, where),
        product_code=_int(d, "product_code", 0, where),
        sdo=tuple(_sdo(s, f"{where}.sdo[{i}]") for i, s in enumerate(d.get("sdo", []))),
        rpdos=tuple(_pdo("rpdo", p, f"{where}.rpdo[{i}]") for i, p in enumerate(d.get("rpdo", []))),
        tpdos=tuple(_pdo("tpdo", p, f"{where}.tpdo[{i}]") for i, p in enumerate(d.get("tpdo", []))),
        control_mode=d.get("control_mode"),
        setpoint=_obj_ref(d.get("setpoint"), where),
        actual=_obj_ref(d.get("actual"), where),
        hold_setpoint=None if hold is None else _sdo(hold, f"{where}.hold_setpoint"),
    )


def _timeouts(d: Mapping[str, Any], base: Timeouts) -> Timeouts:
    known = set(Timeouts.__dataclass_fields__)
    values = {k: v for k, v in d.items() if k in known}
    return Timeouts(**{**base.__dict__, **values})


def load_network_profile(spec: str | Path = "cia408") -> NetworkProfile:
    """Load a network profile by built-in name (``cia408``) or TOML path.

    Raises :class:`ProfileError` naming the file when it is missing or unreadable, a timing
    mode is unknown, a node is missing, node IDs or COB-IDs collide, or a scaling is not
    finite and positive."""
    path = BUILTIN.get(str(spec), Path(spec))
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ProfileError(
            f"network profile {spec!s} not found (built-in: cia408, or a path)"
        ) from None
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ProfileError(f"cannot read network profile {path}: {exc}") from exc
    name = str(doc.get("name", path.stem))
    net = doc.get("network", {})
    timing = str(net.get("timing", "sync"))
    if timing not in TIMINGS:
        raise ProfileError(f"{path.name}: network.timing must be one of {TIMINGS}, got {timing!r}")
    nodes_doc = doc.get("nodes", {})
    missing = [r for r in ROLES if r not in nodes_doc]
    if missing:
        raise ProfileError(f"{path.name}: nodes {missing} are missing (roles: {', '.join(ROLES)})")
    nodes = {role: _node(role, nodes_doc[role], path.parent, path.name) for role in ROLES}
    master = _int(net, "master_node_id", 1, f"{path.name}: network")
    ids = [n.node_id for n in nodes.values()] + [master]
    if len(set(ids)) != len(ids) or not 1 <= master <= 127:
        raise ProfileError(f"{path.name}: node IDs must be distinct and 1..127, got {ids}")
    cobs = [p.cob_id for n in nodes.values() for p in (*n.rpdos, *n.tpdos)]
    if len(set(cobs)) != len(cobs):
        raise ProfileError(f"{path.name}: two PDOs share a COB-ID")
    hb_doc = doc.get("heartbeat", {})
    hb = Heartbeat(**{k: int(v) for k, v in hb_doc.items() if k in Heartbeat.__dataclass_fields__})
    to_doc = dict(doc.get("timeouts", {}))
    lock_doc = to_doc.pop("lockstep", {})
    timeouts = _timeouts(to_doc, Timeouts())
    sc_doc = doc.get("scaling", {})
    scaling = Scaling(**{k: v for k, v in sc_doc.items() if k in Scaling.__dataclass_fields__})
    for k in ("spool_full_scale_v", "pressure_full_scale_pa"):
        v = getattr(scaling, k)
        if not (math.isfinite(v) and v > 0):
            raise ProfileError(f"{path.name}: scaling.{k} must be finite and > 0, got {v!r}")
    if scaling.position_step_nm < 1 or scaling.setpoint_full_scale < 1:
        raise ProfileError(f"{path.name}: scaling steps must be >= 1")
    period = _int(net, "sync_period_us", 1000, f"{path.name}: network")
    if period < 100:
        raise ProfileError(f"{path.name}: network.sync_period_us must be >= 100, got {period}")
    return NetworkProfile(
        name=name,
        path=path,
        dbc_path=(path.parent / str(doc.get("dbc", ""))).resolve(),
        bitrate=_int(net, "bitrate", 1_000_000, f"{path.name}: network"),
        master_node_id=master,
        timing=timing,
        sync_period_us=period,
        sync_cob_id=_int(net, "sync_cob_id", 0x80, f"{path.name}: network"),
        error_behaviour=_int(net, "error_behaviour", 1, f"{path.name}: network"),
        heartbeat=hb,
        timeouts=timeouts,
        lockstep_timeouts=_timeouts(lock_doc, timeouts),
        scaling=scaling,
        nodes=nodes,
        doc=doc,
    )
