"""The master's 1 kHz data path on the project's compiled codec (:mod:`hil.wire.codec`).

The network profile's ``[messages.*]`` are a codec profile in the format of ``dbc/default.toml``
over ``dbc/cia408_pdo.dbc``, except that stock CANopen PDOs carry no sample counter, which
:func:`hil.wire.codec.load_profile` requires of position and command messages. :func:`pdo_codec`
builds the same :class:`hil.wire.codec.Codec` from the same pieces without that one check.

Adapter note (a hook for ``hil/wire/profile.py``): it compiles the messages with the codec's own
``_compile_message``; a public ``load_profile(path, require_sample_counter=False)`` would make it
a plain call.
"""

from __future__ import annotations

from typing import Any

import cantools
import numpy as np

from hil.canopen.profile import MapEntry, NetworkProfile
from hil.core.errors import ProfileError
from hil.wire.codec import Codec
from hil.wire.profile import Profile, _compile_message
from hil.wire.types import Quantisation


def pdo_codec(profile: NetworkProfile) -> Codec:
    """The codec of the profile's PDO messages (position, command, telemetry groups)."""
    path = profile.path
    try:
        db = cantools.database.load_file(str(profile.dbc_path), strict=True)
    except Exception as exc:  # cantools raises several types; all mean "unusable DBC"
        raise ProfileError(f"cannot load DBC {profile.dbc_path}: {exc}") from exc
    messages = tuple(
        _compile_message(db, name, spec, path)
        for name, spec in profile.doc.get("messages", {}).items()
    )
    for group in ("position", "command"):
        if not any(m.group == group for m in messages):
            raise ProfileError(f"{path.name}: no message carries the {group!r} group")
    ids = [m.frame_id for m in messages]
    if len(set(ids)) != len(ids):
        raise ProfileError(f"{path.name}: two profile messages share a CAN ID")
    return Codec(Profile(name=profile.name, dbc_path=profile.dbc_path, messages=messages))


def quantisation(codec: Codec) -> Quantisation:
    """The wire's resolution of position, u1 and u2 as ``hil sim`` models it (like
    ``hil sim --quantise``, for this network)."""
    table = np.zeros((3, 6))
    for row, (group, name) in enumerate(
        (("position", "position_m"), ("command", "u1_v"), ("command", "u2_v"))
    ):
        sig = next(m.fields[name] for m in codec.messages(group) if name in m.fields)
        lo = -np.inf if sig.minimum is None else sig.minimum
        hi = np.inf if sig.maximum is None else sig.maximum
        table[row] = (1.0, sig.scale, sig.offset, lo, hi, sig.si_per_unit)
    return Quantisation(table)


def message_problems(
    msg: object, mapping: tuple[MapEntry, ...], od: object, kind: str
) -> list[str]:
    """Where a DBC message's layout disagrees with a PDO mapping over an object dictionary
    (``kind``: ``rpdo`` or ``tpdo``): signal order, start bits, lengths, signedness, byte order,
    the message length, and that every mapped object exists and may be mapped that way."""
    import canopen.objectdictionary as cod

    name = getattr(msg, "name", "?")
    problems = []
    length = sum(e.bits for e in mapping) // 8
    if getattr(msg, "length", None) != length:
        problems.append(
            f"{name}: DLC {getattr(msg, 'length', None)}, the mapping is {length} bytes"
        )
    signals = sorted(getattr(msg, "signals", []), key=lambda s: s.start)
    if len(signals) != len(mapping):
        problems.append(f"{name}: {len(signals)} signals, {len(mapping)} mapped objects")
    offset = 0
    for e, sig in zip(mapping, signals, strict=False):
        try:
            obj = od[e.index]  # type: ignore[index]
            var = obj if isinstance(obj, cod.ODVariable) else obj[e.sub]
        except KeyError:
            problems.append(f"{name}: {e} is not in the object dictionary")
            offset += e.bits
            continue
        if not var.pdo_mappable:
            problems.append(f"{name}: {e} is not PDO-mappable")
        if (kind == "rpdo" and not var.writable) or (kind == "tpdo" and not var.readable):
            problems.append(f"{name}: {e} cannot be mapped into a {kind.upper()}")
        if len(var) != e.bits:
            problems.append(f"{name}: {e} maps {e.bits} bits of a {len(var)}-bit object")
        if sig.start != offset or sig.length != e.bits:
            problems.append(
                f"{name}.{sig.name}: bits {sig.start}+{sig.length}, mapping {offset}+{e.bits}"
            )
        if sig.byte_order != "little_endian":
            problems.append(f"{name}.{sig.name}: CANopen data is little-endian")
        if bool(sig.is_signed) != (var.data_type in cod.SIGNED_TYPES):
            problems.append(f"{name}.{sig.name}: signedness differs from {e}'s data type")
        offset += e.bits
    return problems


def layout_problems(profile: NetworkProfile) -> list[str]:
    """Every disagreement between the profile's PDOs, their DBC messages and the EDS files."""
    import canopen

    db: Any = cantools.database.load_file(str(profile.dbc_path), strict=True)
    problems: list[str] = []
    for node in profile.nodes.values():
        od = canopen.import_od(str(node.eds), node.node_id)
        for pdo in (*node.rpdos, *node.tpdos):
            if pdo.message is None:
                continue
            try:
                msg = db.get_message_by_name(pdo.message)
            except KeyError:
                problems.append(
                    f"{node.role}: {pdo.kind}{pdo.number}: {pdo.message} not in the DBC"
                )
                continue
            if msg.frame_id != pdo.cob_id:
                problems.append(
                    f"{pdo.message}: ID 0x{msg.frame_id:X}, the PDO's COB-ID 0x{pdo.cob_id:X}"
                )
            problems += message_problems(msg, pdo.mapping, od, pdo.kind)
    return problems
