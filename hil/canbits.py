"""Exact length on the wire of classical CAN frames, bit stuffing included.

Stuffing covers SOF through the CRC sequence: after five equal bits the transmitter inserts one
of the opposite value (which itself starts the next run). The rest of the frame is fixed form:
CRC delimiter, ACK slot and delimiter, 7 EOF bits, and the 3-bit intermission (IFS) counted here
as part of the frame, since no other frame can use those bit times.
"""

from __future__ import annotations

FIXED_TAIL_BITS = 1 + 2 + 7 + 3  # CRC delimiter, ACK slot + delimiter, EOF, intermission


def _crc15(bits: list[int]) -> int:
    crc = 0
    for b in bits:
        nxt = b ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return crc


def _bits(value: int, width: int) -> list[int]:
    return [(value >> (width - 1 - i)) & 1 for i in range(width)]


def unstuffed_bits(arbitration_id: int, data: bytes, extended: bool = False) -> list[int]:
    """SOF .. CRC sequence of a data frame, before stuffing."""
    dlc = len(data)
    if dlc > 8:
        raise ValueError("classical CAN carries at most 8 data bytes")
    if extended:
        head = [
            0,
            *_bits(arbitration_id >> 18, 11),
            1,
            1,
            *_bits(arbitration_id & 0x3FFFF, 18),
            0,
            0,
            0,
        ]
    else:
        head = [0, *_bits(arbitration_id, 11), 0, 0, 0]
    bits = head + _bits(dlc, 4)
    for byte in data:
        bits += _bits(byte, 8)
    return bits + _bits(_crc15(bits), 15)


def stuff_count(bits: list[int]) -> int:
    """Number of stuff bits the transmitter inserts into ``bits``."""
    count = 0
    run_value = -1
    run = 0
    for b in bits:
        if b == run_value:
            run += 1
        else:
            run_value, run = b, 1
        if run == 5:
            count += 1
            run_value, run = 1 - b, 1  # the stuff bit starts a new run
    return count


def frame_bits(arbitration_id: int, data: bytes, extended: bool = False) -> int:
    """Exact bit times the frame occupies on the bus, stuffing and intermission included."""
    bits = unstuffed_bits(arbitration_id, data, extended)
    return len(bits) + stuff_count(bits) + FIXED_TAIL_BITS


def worst_case_bits(dlc: int, extended: bool = False) -> int:
    """Upper bound with worst-case stuffing (135 bits for 8 data bytes, 11-bit ID)."""
    stuffed_region = (54 if extended else 34) + 8 * dlc
    return stuffed_region + (stuffed_region - 1) // 4 + FIXED_TAIL_BITS
