"""AUTOSAR E2E profile 1 protection: CRC-8 SAE J1850 and the 4-bit alive counter.

Profile 1 computes CRC-8 (polynomial 0x1D) over the Data ID (low byte, then high byte: the
"DATAID_BOTH" mode) followed by the payload without its CRC byte. AUTOSAR chains
``Crc_CalculateCRC8`` calls with start value 0xFF and finishes with ``^ 0xFF``; since every call
inverts on entry and exit, the effective CRC has initial value 0x00 and no final XOR. The counter
runs 0..14 (15 is not used) in the low nibble of the byte after the CRC.
"""

from __future__ import annotations

from collections.abc import Iterable
from enum import IntEnum


def _table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_J1850 = _table(0x1D)

COUNTER_MODULUS = 15  # profile 1 counters: 0..14


def crc8_j1850(data: Iterable[int], init: int = 0xFF, xorout: int = 0xFF) -> int:
    """CRC-8 SAE J1850 (poly 0x1D, no reflection). Defaults: the standard's 0xFF/0xFF."""
    crc = init
    for byte in data:
        crc = _J1850[crc ^ byte]
    return crc ^ xorout


def e2e_p01_crc(data_id: int, payload: Iterable[int]) -> int:
    """Profile 1 CRC over Data ID (low, high) and the payload (its CRC byte left out)."""
    crc = _J1850[data_id & 0xFF]
    crc = _J1850[crc ^ ((data_id >> 8) & 0xFF)]
    for byte in payload:
        crc = _J1850[crc ^ byte]
    return crc


class E2EStatus(IntEnum):
    """Receiver classification of one frame (AUTOSAR E2E P01 check states)."""

    OK = 0
    OK_SOME_LOST = 1  # counter jumped by more than 1 but within the allowed delta
    REPEATED = 2  # same counter as the last accepted frame
    WRONG_SEQUENCE = 3  # counter jumped by more than the allowed delta
    WRONG_CRC = 4
    NO_NEW_DATA = 5  # nothing arrived in time (set by the supervisor, not by a frame)
    INITIAL = 6  # first frame after start or resynchronisation
