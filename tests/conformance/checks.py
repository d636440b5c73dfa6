"""Assertions shared by the test modules: the sender rules of sections 1.1, 2 and 2.1 over a
whole transcript, and small look-ups."""

from __future__ import annotations

from collections import defaultdict
from typing import Any

from .wire import INITIAL, OK, REPEATED, AliveRx, Codec


def sender_rule_violations(
    frames: list[Any], codec: Codec, ids: set[int], *, repeats_allowed: bool = False
) -> list[str]:
    """What in the received frames of ``ids`` breaks sections 1.1 / 2 / 2.1 for a sender: DLC,
    CRC, alive counter 15, a value outside the DBC range, an alive counter that does not go up
    by one per transmission (a byte-identical repeat is allowed with ``repeats_allowed``)."""
    bad: list[str] = []
    rx: dict[int, AliveRx] = defaultdict(AliveRx)
    last_data: dict[int, bytes] = {}
    for f in frames:
        if f.direction != "rx" or f.frame_id not in ids:
            continue
        spec = codec.spec(f.frame_id)
        tag = f"{spec.name} {f.data.hex()}"
        if f.extended:
            bad.append(f"{tag}: 29-bit identifier")
        if len(f.data) != spec.length:
            bad.append(f"{tag}: DLC {len(f.data)}, DBC {spec.length}")
            continue
        d = f.decoded
        assert d is not None
        if not d.crc_ok:
            bad.append(f"{tag}: wrong CRC")
        if not d.in_range:
            bad.append(f"{tag}: a mapped signal outside its DBC range: {d.values}")
        if spec.alive:
            assert d.alive is not None
            if d.alive == 15:
                bad.append(f"{tag}: alive counter 15")
            status = rx[f.frame_id].classify(d.alive)
            if status == REPEATED and repeats_allowed and last_data.get(f.frame_id) == f.data:
                pass
            elif status not in (INITIAL, OK):
                bad.append(f"{tag}: alive counter {d.alive} after {rx[f.frame_id].last}: {status}")
        last_data[f.frame_id] = f.data
    return bad


def rx_frames(frames: list[Any], frame_id: int) -> list[Any]:
    return [f for f in frames if f.direction == "rx" and f.frame_id == frame_id]
