"""Expedited SDO frames written from CiA 301 for the pure device tests (no library, no bus)."""

from __future__ import annotations

import struct

from hil.wire.types import Frame


def download(node: int, index: int, sub: int, value: int, size: int) -> Frame:
    """An expedited download request of ``size`` bytes (1, 2 or 4)."""
    cmd = 0x23 | (4 - size) << 2
    return Frame(
        0x600 + node,
        struct.pack("<BHB", cmd, index, sub)
        + value.to_bytes(4, "little", signed=value < 0)[:size].ljust(4, b"\0"),
    )


def upload(node: int, index: int, sub: int) -> Frame:
    return Frame(0x600 + node, struct.pack("<BHB", 0x40, index, sub) + bytes(4))


def response(frames: list[Frame], node: int) -> tuple[str, int]:
    """('ok', value) for an upload or download response, ('abort', code) for an abort."""
    (f,) = [f for f in frames if f.arbitration_id == 0x580 + node]
    cmd = f.data[0]
    if cmd == 0x80:
        return "abort", struct.unpack_from("<L", f.data, 4)[0]
    if cmd == 0x60:
        return "ok", 0
    size = 4 - (cmd >> 2 & 3) if cmd & 0x01 else 4
    return "ok", int.from_bytes(f.data[4 : 4 + size], "little")
