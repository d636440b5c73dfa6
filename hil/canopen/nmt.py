"""NMT (CiA 301): states, commands, boot-up and heartbeat frames, the heartbeat consumer. Pure.

The ``canopen`` library's ``NmtSlave`` sends no boot-up after a reset received over the bus and
produces its heartbeat from a python-can periodic task (a thread that keeps beating when the
application hangs); this module is the device side as data and step functions instead.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

from hil.wire.types import Frame

NMT_COB_ID = 0x000
HEARTBEAT_BASE = 0x700


class NmtState(IntEnum):
    """NMT states as a heartbeat carries them."""

    INITIALISING = 0x00  # the boot-up message
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


class NmtCommand(IntEnum):
    """NMT command specifiers (byte 0 of a frame on COB-ID 0x000; byte 1 is the node, 0 all)."""

    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


def nmt_frame(command: NmtCommand, node_id: int = 0) -> Frame:
    return Frame(NMT_COB_ID, bytes((int(command), node_id)))


def heartbeat_frame(node_id: int, state: NmtState) -> Frame:
    return Frame(HEARTBEAT_BASE + node_id, bytes((int(state),)))


def bootup_frame(node_id: int) -> Frame:
    return heartbeat_frame(node_id, NmtState.INITIALISING)


def parse_nmt(data: bytes) -> tuple[NmtCommand, int] | None:
    """(command, node) of an NMT frame, None if malformed (wrong length, unknown command)."""
    if len(data) != 2:
        return None
    try:
        return NmtCommand(data[0]), data[1]
    except ValueError:
        return None


def next_state(state: NmtState, command: NmtCommand) -> NmtState:
    """The state an NMT command leads to (resets end in PRE-OPERATIONAL after the boot-up)."""
    if command == NmtCommand.START:
        return NmtState.OPERATIONAL
    if command == NmtCommand.STOP:
        return NmtState.STOPPED
    return NmtState.PRE_OPERATIONAL


@dataclass
class HeartbeatConsumer:
    """Heartbeat consumer (0x1016): one timeout per producer node.

    An entry is armed by the first heartbeat that producer sends after the entry was configured
    (CiA 301); from then on no heartbeat within its time is a heartbeat event, reported once per
    loss. A heartbeat after a loss re-arms it (``resumed``)."""

    timeouts_ns: dict[int, int] = field(default_factory=dict)
    last_ns: dict[int, int] = field(default_factory=dict)
    lost: set[int] = field(default_factory=set)

    def configure(self, entries: list[int]) -> None:
        """From the UNSIGNED32 entries of 0x1016: node << 16 | time in ms (0 or node 0: unused)."""
        self.timeouts_ns = {}
        for raw in entries:
            node, ms = raw >> 16 & 0xFF, raw & 0xFFFF
            if node and ms:
                self.timeouts_ns[node] = ms * 1_000_000
        self.last_ns = {n: t for n, t in self.last_ns.items() if n in self.timeouts_ns}
        self.lost &= set(self.timeouts_ns)

    def disarm(self) -> None:
        self.last_ns.clear()
        self.lost.clear()

    def on_heartbeat(self, node: int, now_ns: int) -> bool:
        """A heartbeat of ``node``; True if it ends a loss."""
        if node not in self.timeouts_ns:
            return False
        self.last_ns[node] = now_ns
        if node in self.lost:
            self.lost.discard(node)
            return True
        return False

    def expired(self, now_ns: int) -> list[int]:
        """Producers whose heartbeat is overdue, each reported once per loss."""
        out = []
        for node, last in self.last_ns.items():
            if node not in self.lost and now_ns - last > self.timeouts_ns[node]:
                self.lost.add(node)
                out.append(node)
        return out

    def next_deadline_ns(self) -> int | None:
        due = [t + self.timeouts_ns[n] + 1 for n, t in self.last_ns.items() if n not in self.lost]
        return min(due) if due else None
