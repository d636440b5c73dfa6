"""The wire's value types: a frame as bytes, and a received message decoded to SI.

Shared by the codec, the bus layer and the nodes; no dependency beyond the standard library.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

SAMPLE_MODULUS = 1 << 16  # the sample counter is 16 bits on the wire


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


class DecodedValues(NamedTuple):
    """One received message decoded to SI as a list in the message's field order (no dict)."""

    group: str
    message: str
    sample: int | None
    alive: int | None
    values: list[float]
    field_names: tuple[str, ...]


def sample_delta(new: int, old: int) -> int:
    """Signed distance between two 16-bit sample counters (-32768..32767)."""
    d = (new - old) % SAMPLE_MODULUS
    return d - SAMPLE_MODULUS if d >= SAMPLE_MODULUS // 2 else d


@dataclass(frozen=True)
class Quantisation:
    """The wire's resolution of position and commands, as the compiled loop applies it.

    Each row is (enabled, scale, offset, min, max, si_per_unit) of one DBC signal: position_m,
    u1_v, u2_v. A value is quantised as the codec encodes then decodes it,
    ``(round((v/si - offset)/scale) * scale + offset) * si``; a value outside [min, max] is
    passed unchanged (the sensor would report a fault, the codec would refuse the command).
    Built from a device profile by :meth:`hil.analysis.resolution.ProfileResolution.quantisation`.
    """

    table: NDArray[np.float64]

    @staticmethod
    def none() -> Quantisation:
        return Quantisation(np.zeros((3, 6)))
