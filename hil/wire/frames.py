"""Frozen SI dataclasses of the controller's logical I/O, and their codec wrappers.

``PositionSample`` goes from the sensor to the controller, ``ValveCommand`` back. A logical group
may span several CAN messages (the CANopen-style profile sends u1 and u2 in two RPDOs);
:class:`GroupAssembler` collects the parts that answer one sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

from hil.core.errors import DecodeError
from hil.wire.codec import Codec
from hil.wire.types import DecodedPart, Frame


class Mode(IntEnum):
    """Requested valve state (command frame)."""

    DISABLE = 0
    HOLD = 1
    ACTIVE = 2


class ValveState(IntEnum):
    """Valve device state, in the spirit of CiA 408 (telemetry)."""

    DISABLED = 0
    HOLD = 1
    ACTIVE = 2
    FAULT = 3


@dataclass(frozen=True)
class PositionSample:
    sample: int
    position_m: float
    sensor_status: int = 0


@dataclass(frozen=True)
class ValveCommand:
    sample: int
    u1_v: float
    u2_v: float
    mode: Mode = Mode.ACTIVE


def encode_position(codec: Codec, s: PositionSample) -> list[Frame]:
    return codec.encode(
        "position", {"position_m": s.position_m, "sensor_status": s.sensor_status}, s.sample
    )


def encode_command(codec: Codec, c: ValveCommand) -> list[Frame]:
    return codec.encode("command", {"u1_v": c.u1_v, "u2_v": c.u2_v, "mode": int(c.mode)}, c.sample)


class GroupAssembler:
    """Merge the messages of one logical group that carry the same sample counter.

    ``add`` returns the merged fields once every message of the group has arrived for that
    sample; partial samples older than ``keep`` behind the newest are dropped.
    """

    def __init__(self, codec: Codec, group: str, keep: int = 8) -> None:
        self.names = frozenset(m.name for m in codec.messages(group))
        self.group = group
        self.keep = keep
        self._pending: dict[int, tuple[set[str], dict[str, float]]] = {}

    def add(self, part: DecodedPart) -> dict[str, float] | None:
        if part.sample is None:
            raise DecodeError("no_sample", f"{part.message} carries no sample counter")
        if len(self.names) == 1:
            return part.fields
        sample = part.sample
        names, fields = self._pending.setdefault(part.sample, (set(), {}))
        names.add(part.message)
        fields.update(part.fields)
        if names == self.names:
            del self._pending[part.sample]
            return fields
        if len(self._pending) > self.keep:
            for old in sorted(self._pending, key=lambda s: (sample - s) % 65536, reverse=True)[
                : len(self._pending) - self.keep
            ]:
                del self._pending[old]
        return None


def position_from_fields(sample: int, fields: dict[str, float]) -> PositionSample:
    """Build a PositionSample; NaN (an unknown code) is refused."""
    status = fields.get("sensor_status", 0.0)
    if not math.isfinite(status):
        raise DecodeError("out_of_range", "sensor status code unknown")
    return PositionSample(sample, fields["position_m"], int(status))


def command_from_fields(sample: int, fields: dict[str, float]) -> ValveCommand:
    mode = fields.get("mode", float(Mode.ACTIVE))
    if not math.isfinite(mode) or int(mode) not in (0, 1, 2):
        raise DecodeError("out_of_range", f"command mode {mode!r} unknown")
    return ValveCommand(sample, fields["u1_v"], fields["u2_v"], Mode(int(mode)))
