"""AUTOSAR E2E profile 1 protection: CRC-8 SAE J1850 and the 4-bit alive counter.

Profile 1 computes CRC-8 (polynomial 0x1D) over the Data ID (low byte, then high byte: the
"DATAID_BOTH" mode) followed by the payload without its CRC byte. AUTOSAR chains
``Crc_CalculateCRC8`` calls with start value 0xFF and finishes with ``^ 0xFF``; since every call
inverts on entry and exit, the effective CRC has initial value 0x00 and no final XOR. The counter
runs 0..14 (15 is not used) in the low nibble of the byte after the CRC.

One implementation: :func:`crc8_word` (numba-compiled) runs the table over up to eight bytes held
in a little-endian 64-bit word, which is how the codec's kernels hold a CAN frame. The public
:func:`crc8_j1850` and :func:`e2e_p01_crc` feed it any byte string eight bytes at a time, and the
codec calls :func:`e2e_p01_crc_word` from inside its own kernels. With ``NUMBA_DISABLE_JIT=1``
the same source runs as plain Python.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from enum import IntEnum
from typing import Any

import numba
import numpy as np

from plant_emulator import jit as _jit  # noqa: F401  (numba's cache directory, before any @njit)


def _table(poly: int) -> np.ndarray:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return np.array(table, dtype=np.int64)


#: CRC-8 SAE J1850 lookup table (poly 0x1D), int64 so kernels never mix integer widths.
_J1850 = _table(0x1D)
_J1850.flags.writeable = False  # numba freezes it into the compiled code: keep Python in step

COUNTER_MODULUS = 15  # profile 1 counters: 0..14

#: An integer argument of a kernel: a Python int, or a numpy one when kernels call each other
#: (compiled, both are int64; under NUMBA_DISABLE_JIT=1 the numpy scalars keep int64 wrapping).
IntLike = int | np.integer[Any]


@numba.njit(cache=True)
def crc8_word(crc: IntLike, word: IntLike, n: IntLike, skip: IntLike) -> int:
    """Advance a CRC-8 J1850 register over bytes 0..n-1 of ``word`` (byte i = bits 8i..8i+7).

    Byte ``skip`` is left out (-1: none), so a frame's own CRC byte can stay in the word. No
    initial value or final XOR is applied here: ``crc`` is the register as it stands.
    """
    for i in range(n):
        if i != skip:
            crc = _J1850[(crc ^ (word >> (8 * i))) & 0xFF]
    return int(crc)


@numba.njit(cache=True)
def e2e_p01_crc_word(data_id: IntLike, word: IntLike, n: IntLike, skip: IntLike) -> int:
    """Profile 1 CRC of an up-to-8-byte frame held in a little-endian word, CRC byte ``skip``."""
    crc = crc8_word(0, data_id & 0xFFFF, 2, -1)  # Data ID low byte, then high byte
    return crc8_word(crc, word, n, skip)


def _words(data: Iterable[int]) -> Iterator[tuple[int, int]]:
    """(little-endian signed 64-bit word, byte count) per eight bytes of ``data``."""
    raw = bytes(data)
    for i in range(0, len(raw), 8):
        chunk = raw[i : i + 8]
        yield int.from_bytes(chunk, "little", signed=True), len(chunk)


def crc8_j1850(data: Iterable[int], init: int = 0xFF, xorout: int = 0xFF) -> int:
    """CRC-8 SAE J1850 (poly 0x1D, no reflection). Defaults: the standard's 0xFF/0xFF."""
    crc = init
    for word, n in _words(data):
        crc = crc8_word(crc, word, n, -1)
    return crc ^ xorout


def e2e_p01_crc(data_id: int, payload: Iterable[int]) -> int:
    """Profile 1 CRC over Data ID (low, high) and the payload (its CRC byte left out)."""
    crc = e2e_p01_crc_word(data_id, 0, 0, -1)
    for word, n in _words(payload):
        crc = crc8_word(crc, word, n, -1)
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
