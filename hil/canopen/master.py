"""The CANopen master of the controller: boot, configuration, SYNC, supervision, safe stop.

The master talks to the bus through a :class:`Link` (send a frame; receive a frame with its time;
the clock; wait until a time), so that the same code runs on a python-can bus
(:class:`PortLink`) and, for deterministic runs and tests, in-process against the emulator with
a fake clock (:class:`hil.canopen.loopback.LoopbackLink`). Its SDO client is its own (expedited
transfers and segmented upload) because every wait must pump the same single-threaded loop: no
Notifier thread, nothing on the bus that the loop does not send itself (its SYNC and its
heartbeat included: liveness is proven from the loop).

Boot (:meth:`CanopenMaster.boot`), each step with its timeout from the profile:

1. NMT reset communication (all nodes); wait for every boot-up;
2. check 0x1000 (the low word) and 0x1018:01/02 of every node;
3. configure by SDO in PRE-OPERATIONAL, every value read back: 0x1006 SYNC period, 0x1017
   heartbeat, 0x1016:01 the master's heartbeat, 0x1029:01 error behaviour, the profile's writes
   (0x6042 device mode, 0x6005 position step, ...), 0x6043 control mode, the hold setpoints,
   every PDO (invalidate, transmission type, event timer, count 0, entries, count, re-enable;
   unused PDOs invalidated); then check every PDO layout against the DBC the codec uses;
4. start SYNC (SYNC modes); NMT start (all nodes);
5. confirm every node's heartbeat (OPERATIONAL) and the first TPDO of every configured TPDO;
6. climb both valves 0x08 -> 0x09 -> 0x0B -> 0x0F by RPDO with zero setpoints, each step
   confirmed on the status words of the valves' TPDOs (a valve in a fault state is first reset:
   0x01, then 0x09).

The loop (:mod:`hil.canopen.controller`) then runs cycle by cycle (:meth:`CanopenMaster.cycle`):
SYNC, the TPDOs of that SYNC, supervision (:meth:`CanopenMaster.supervise`: heartbeat age per
node, NMT state, status-word fault and warning bits, EMCY, sensor alarms, missing TPDOs), the
command (:meth:`CanopenMaster.send_command`). :meth:`CanopenMaster.safe_stop`: safe setpoints,
HOLD, DISABLED (each confirmed), stop SYNC, NMT stop.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import canopen
from canopen import objectdictionary as cod

from hil.bus.port import BusPort
from hil.canopen.cia408 import CONTROL_WORDS, R_BIT, WARNING_BIT, ValveState, state_of_status
from hil.canopen.nmt import NmtCommand, NmtState, heartbeat_frame, nmt_frame
from hil.canopen.profile import PDO_NOT_VALID, NetworkProfile, NodeSpec, PdoSpec, mode_key
from hil.canopen.wire import layout_problems, pdo_codec
from hil.core.clock import NS, Clock, MonotonicClock
from hil.core.errors import DecodeError, EncodeError, HilError, PeerTimeout
from hil.nodes.supervision import Counters
from hil.wire.codec import Codec
from hil.wire.types import Frame

SYNC_FRAME_DATA = b""


class BootError(HilError):
    """A boot or state-machine step failed: which node, which step, what was seen."""


class SdoError(HilError):
    def __init__(self, node: int, index: int, sub: int, message: str, code: int | None = None):
        super().__init__(f"node {node} 0x{index:04X}:{sub:02X}: {message}")
        self.node, self.index, self.sub, self.code = node, index, sub, code


class Link(Protocol):
    """The master's bus: frames out, frames in with their time, a clock."""

    def send(self, frame: Frame) -> None: ...

    def recv(self, timeout_s: float) -> tuple[Frame, int] | None: ...

    def now_ns(self) -> int: ...

    def wait_until_ns(self, t_ns: int) -> None: ...


class PortLink:
    """A :class:`hil.bus.port.BusPort` (any python-can bus) and the host's monotonic clock."""

    def __init__(self, port: BusPort, clock: Clock | None = None) -> None:
        self.port = port
        self.clock = clock or MonotonicClock()

    def send(self, frame: Frame) -> None:
        self.port.send(frame)

    def recv(self, timeout_s: float) -> tuple[Frame, int] | None:
        got = self.port.recv_stamped(max(0.0, timeout_s))
        return None if got is None else (got[0], self.clock.now_ns())

    def now_ns(self) -> int:
        return self.clock.now_ns()

    def wait_until_ns(self, t_ns: int) -> None:
        self.clock.sleep_until_ns(t_ns)


@dataclass
class Cycle:
    """What one SYNC period brought: the TPDOs decoded, their receive times."""

    k: int  # SYNC count since the start of SYNC
    sync_ns: int
    position_m: float | None = None
    alarms: int = 0
    sensor_rx_ns: int = 0
    status: dict[str, int] = field(default_factory=dict)  # valve role -> status word
    ps_pa: float | None = None
    complete: bool = False


@dataclass
class Supervision:
    """The master's view of the network's health, kept by :meth:`CanopenMaster.handle`."""

    heartbeat_ns: dict[int, int] = field(default_factory=dict)
    nmt: dict[int, int] = field(default_factory=dict)
    bootups: dict[int, int] = field(default_factory=dict)
    emcy: list[tuple[int, int, int, int]] = field(default_factory=list)  # (t_ns, node, code, reg)
    missing_sensor_in_row: int = 0
    missing_valve_in_row: int = 0
    warnings: int = 0


class CanopenMaster:
    """The controller's CANopen master (see the module docstring)."""

    def __init__(
        self,
        profile: NetworkProfile,
        link: Link,
        timing: str = "sync",
        log: Callable[[str], None] | None = None,
    ) -> None:
        if timing not in ("sync", "event", "lockstep"):
            raise BootError(f"timing must be sync, event or lockstep, got {timing!r}")
        self.profile = profile
        self.link = link
        self.timing = timing
        self.mode = mode_key(timing)
        self.log = log or (lambda _msg: None)
        self.timeouts = profile.timeouts_for(timing)
        self.device_hb_timeout_ms, self.master_hb_timeout_ms = profile.consumer_timeouts_ms(timing)
        self.codec: Codec = pdo_codec(profile)
        self.nodes = profile.nodes
        self.id_role = {n.node_id: role for role, n in self.nodes.items()}
        self.master_id = profile.master_node_id
        self.period_ns = profile.sync_period_us * 1000
        self.counters = Counters()
        self.sup = Supervision()
        self.started = False  # NMT start sent: the master reports OPERATIONAL
        self.sync_running = False
        self.sync_count = 0
        self.sync_start_ns = 0
        self.next_heartbeat_ns: int | None = None
        self.cycle_now: Cycle | None = None
        self._sdo_reply: tuple[int, bytes] | None = None
        self.tpdo_counts: dict[int, int] = {}
        self.last_status: dict[str, int] = {}  # the latest status word of each valve
        self._fresh_status: dict[str, int] = {}  # received since the last supervision
        self.control_word = 0x08
        self._ods = {
            role: canopen.import_od(str(n.eds), n.node_id) for role, n in self.nodes.items()
        }
        self._msg = {
            m.frame_id: m.name for g in ("position", "telemetry") for m in self.codec.messages(g)
        }
        self._enc = {}
        for role in ("directional_valve", "pressure_valve"):
            (rp,) = [p for p in self.nodes[role].rpdos if p.message]
            assert rp.message is not None
            self._enc[role] = self.codec.message_encoder(rp.message)
        self._sensor_cob = next(p.cob_id for p in self.nodes["sensor"].tpdos if p.message)
        self._valve_cobs = {
            next(p.cob_id for p in self.nodes[r].tpdos if p.message): r
            for r in ("directional_valve", "pressure_valve")
        }
        self.p = profile.scaling

    # ------------------------------------------------------------------ frames in
    def handle(self, frame: Frame, t_ns: int) -> None:
        """Every received frame goes through here, whatever the master is waiting for."""
        cob = frame.arbitration_id
        if frame.is_extended_id:
            self.counters.add("ignored_extended")
            return
        sup = self.sup
        if 0x701 <= cob <= 0x77F:
            node = cob - 0x700
            if len(frame.data) != 1:
                self.counters.add("rejected_heartbeat_malformed")
                return
            state = frame.data[0] & 0x7F
            if state == NmtState.INITIALISING:
                sup.bootups[node] = t_ns
                self.counters.add(f"bootup_{node}")
            sup.heartbeat_ns[node] = t_ns
            sup.nmt[node] = state
            return
        if 0x81 <= cob <= 0xFF:
            node = cob - 0x80
            if len(frame.data) != 8:
                self.counters.add("rejected_emcy_malformed")
                return
            code, reg = struct.unpack_from("<HB", frame.data)
            sup.emcy.append((t_ns, node, code, reg))
            self.counters.add(f"emcy_{node}_{code:04X}")
            return
        if 0x581 <= cob <= 0x5FF:
            self._sdo_reply = (cob - 0x580, bytes(frame.data))
            return
        cyc = self.cycle_now
        if cob == self._sensor_cob or cob in self._valve_cobs:
            self.tpdo_counts[cob] = self.tpdo_counts.get(cob, 0) + 1
            try:
                part = self.codec.decode(*frame)
            except DecodeError as exc:
                self.counters.add(f"rejected_{exc.reason}")
                return
            if cyc is None:
                return
            if cob == self._sensor_cob:
                if cyc.position_m is not None:
                    self.counters.add("sensor_tpdo_twice_in_a_cycle")
                cyc.position_m = part.fields["position_m"]
                cyc.alarms = int(part.fields.get("sensor_status", 0))
                cyc.sensor_rx_ns = t_ns
            else:
                word = int(part.fields["valve_state"])
                role = self._valve_cobs[cob]
                cyc.status[role] = word
                self.last_status[role] = word
                self._fresh_status[role] = word
                if "ps_pa" in part.fields:
                    cyc.ps_pa = part.fields["ps_pa"]
            return
        self.counters.add("ignored_frames")

    def pump(self, until_ns: int, done: Callable[[], bool] = lambda: False) -> bool:
        """Receive and handle frames until ``done()`` or ``until_ns``; the master's heartbeat goes
        out meanwhile when due. Returns done()."""
        link = self.link
        while True:
            if done():
                return True
            now = link.now_ns()
            self._heartbeat(now)
            if now >= until_ns:
                return done()
            wait = until_ns - now
            if self.next_heartbeat_ns is not None:
                wait = min(wait, max(0, self.next_heartbeat_ns - now))
            got = link.recv(wait / NS)
            if got is not None:
                self.handle(*got)

    def _heartbeat(self, now: int) -> None:
        nxt = self.next_heartbeat_ns
        if nxt is None or now < nxt:
            return
        state = NmtState.OPERATIONAL if self.started else NmtState.PRE_OPERATIONAL
        self.link.send(heartbeat_frame(self.master_id, state))
        period = self.profile.heartbeat.master_producer_ms * 1_000_000
        self.next_heartbeat_ns = nxt + period if nxt + period > now else now + period

    # ------------------------------------------------------------------ SDO client
    def _sdo(self, node: int, request: bytes, index: int, sub: int) -> bytes:
        self._sdo_reply = None
        self.link.send(Frame(0x600 + node, request))
        deadline = self.link.now_ns() + round(self.timeouts.sdo_s * NS)

        def answered() -> bool:
            r = self._sdo_reply
            return (
                r is not None
                and r[0] == node
                and int.from_bytes(r[1][1:3], "little") == index
                and r[1][3] == sub
            )

        if not self.pump(deadline, answered):
            raise SdoError(node, index, sub, f"no SDO response within {self.timeouts.sdo_s:g} s")
        assert self._sdo_reply is not None
        data = self._sdo_reply[1]
        if data[0] == 0x80:
            code = struct.unpack_from("<L", data, 4)[0]
            raise SdoError(node, index, sub, f"aborted 0x{code:08X}", code)
        return data

    def sdo_write(self, node: int, index: int, sub: int, value: int, size: int) -> None:
        """Expedited download of ``size`` bytes."""
        raw = value.to_bytes(size, "little", signed=value < 0)
        req = struct.pack("<BHB", 0x23 | (4 - size) << 2, index, sub) + raw.ljust(4, b"\0")
        reply = self._sdo(node, req, index, sub)
        if reply[0] != 0x60:
            raise SdoError(node, index, sub, f"unexpected download response 0x{reply[0]:02X}")
        self.counters.add("sdo_writes")

    def sdo_read(self, node: int, index: int, sub: int) -> int | bytes:
        """Upload: an int for an expedited reply, the bytes of a segmented one."""
        reply = self._sdo(node, struct.pack("<BHB", 0x40, index, sub) + bytes(4), index, sub)
        cmd = reply[0]
        self.counters.add("sdo_reads")
        if cmd & 0xE0 != 0x40:
            raise SdoError(node, index, sub, f"unexpected upload response 0x{cmd:02X}")
        if cmd & 0x02:  # expedited
            n = 4 - (cmd >> 2 & 3) if cmd & 0x01 else 4
            return int.from_bytes(reply[4 : 4 + n], "little")
        size = struct.unpack_from("<L", reply, 4)[0] if cmd & 0x01 else None
        out = bytearray()
        toggle = 0
        while True:
            seg = self._segment(node, index, sub, 0x60 | toggle)
            if seg[0] & 0x10 != toggle:
                raise SdoError(node, index, sub, "toggle bit not alternated")
            n = 7 - (seg[0] >> 1 & 7)
            out += seg[1 : 1 + n]
            if seg[0] & 0x01:
                break
            toggle ^= 0x10
        if size is not None and len(out) != size:
            raise SdoError(
                node, index, sub, f"segmented upload of {len(out)} bytes, {size} announced"
            )
        return bytes(out)

    def _segment(self, node: int, index: int, sub: int, cmd: int) -> bytes:
        self._sdo_reply = None
        self.link.send(Frame(0x600 + node, bytes((cmd,)) + bytes(7)))
        deadline = self.link.now_ns() + round(self.timeouts.sdo_s * NS)
        if not self.pump(
            deadline, lambda: self._sdo_reply is not None and self._sdo_reply[0] == node
        ):
            raise SdoError(node, index, sub, "no segment within the SDO timeout")
        assert self._sdo_reply is not None
        data = self._sdo_reply[1]
        if data[0] == 0x80:
            raise SdoError(
                node, index, sub, f"aborted 0x{struct.unpack_from('<L', data, 4)[0]:08X}"
            )
        return data

    def write_checked(self, node: int, index: int, sub: int, value: int) -> None:
        """Write, then read back: the configuration the device holds is the one intended."""
        size = self._size(node, index, sub)
        self.sdo_write(node, index, sub, value, size)
        back = self.sdo_read(node, index, sub)
        mask = (1 << 8 * size) - 1
        if not isinstance(back, int) or back != value & mask:
            raise BootError(
                f"node {node} 0x{index:04X}:{sub:02X}: wrote {value}, read back {back!r}"
            )

    def _size(self, node: int, index: int, sub: int) -> int:
        od = self._ods[self.id_role[node]]
        try:
            obj = od[index]
            var = obj if isinstance(obj, cod.ODVariable) else obj[sub]
        except KeyError:
            raise BootError(f"node {node}: 0x{index:04X}:{sub:02X} is not in its EDS") from None
        return len(var) // 8

    # ------------------------------------------------------------------ boot
    def boot(self) -> None:
        """Steps 1-5 of the module docstring (the climb is :meth:`climb`)."""
        t = self.timeouts
        link = self.link
        self.next_heartbeat_ns = link.now_ns()
        while (got := link.recv(0.0)) is not None:  # what was received before: not an answer
            self.handle(*got)
        self.sup = Supervision()
        # 1. reset communication, every boot-up
        self.log("reset communication (all nodes)")
        link.send(nmt_frame(NmtCommand.RESET_COMMUNICATION, 0))
        ids = [n.node_id for n in self.nodes.values()]
        if not self.pump(
            link.now_ns() + round(t.bootup_s * NS), lambda: all(i in self.sup.bootups for i in ids)
        ):
            missing = [i for i in ids if i not in self.sup.bootups]
            raise BootError(f"no boot-up from node(s) {missing} within {t.bootup_s:g} s")
        # 2. identity
        for role, n in self.nodes.items():
            self._check_identity(role, n)
        # 3. configuration
        self.sup.heartbeat_ns = {}  # from here on: the heartbeats the configuration starts
        bootups = {i: self.counters.get(f"bootup_{i}") for i in ids}
        for n in self.nodes.values():
            self._configure(n)
        rebooted = [i for i in ids if self.counters.get(f"bootup_{i}") != bootups[i]]
        if rebooted:
            raise BootError(f"node(s) {rebooted} sent a boot-up during the configuration (a reset)")
        problems = layout_problems(self.profile)
        if problems:
            raise BootError("PDO layouts disagree with the DBC/EDS: " + "; ".join(problems))
        # heartbeats of every device (their producer time was just written)
        deadline = link.now_ns() + round(t.first_heartbeat_s * NS)
        if not self.pump(deadline, lambda: all(i in self.sup.heartbeat_ns for i in ids)):
            missing = [i for i in ids if i not in self.sup.heartbeat_ns]
            raise BootError(f"no heartbeat from node(s) {missing} within {t.first_heartbeat_s:g} s")
        # 4. SYNC, NMT start
        if self.timing != "event":
            self.sync_running = True
            self.sync_start_ns = link.now_ns()
            self.sync_count = 0
        self.log("NMT start (all nodes)")
        link.send(nmt_frame(NmtCommand.START, 0))
        self.started = True
        # 5. every node OPERATIONAL by its heartbeat, the first TPDO of every configured TPDO
        self.tpdo_counts = {}
        cobs = [p.cob_id for n in self.nodes.values() for p in n.tpdos]
        first = link.now_ns()
        deadline = first + round(max(t.first_tpdo_s, t.first_heartbeat_s) * NS)
        while True:
            self.cycle(send_sync=self.timing != "event", wait_all=False)
            tpdos_in = all(self.tpdo_counts.get(c, 0) > 0 for c in cobs)
            operational = all(self.sup.nmt.get(i) == NmtState.OPERATIONAL for i in ids)
            if tpdos_in and operational:
                break
            if link.now_ns() > deadline:
                raise BootError(
                    f"after NMT start: TPDOs seen {self.tpdo_counts} of {[hex(c) for c in cobs]}, "
                    f"NMT states {self.sup.nmt}"
                )
        self.log(f"network OPERATIONAL: heartbeats and first TPDOs of nodes {ids}")

    def _check_identity(self, role: str, n: NodeSpec) -> None:
        dtype = self.sdo_read(n.node_id, 0x1000, 0)
        vendor = self.sdo_read(n.node_id, 0x1018, 1)
        product = self.sdo_read(n.node_id, 0x1018, 2)
        if not isinstance(dtype, int) or dtype & 0xFFFF != n.device_type:
            raise BootError(
                f"{role} (node {n.node_id}): device type {dtype!r}, expected low word 0x{n.device_type:04X}"
            )
        if vendor != n.vendor_id or product != n.product_code:
            raise BootError(
                f"{role} (node {n.node_id}): identity {vendor!r}/{product!r}, expected "
                f"0x{n.vendor_id:08X}/0x{n.product_code:08X}"
            )

    def _configure(self, n: NodeSpec) -> None:
        node = n.node_id
        m = self.mode
        t = self.timeouts
        self.write_checked(node, 0x1006, 0, self.profile.sync_period_us)
        self.write_checked(node, 0x1017, 0, self.profile.heartbeat.device_producer_ms)
        self.write_checked(node, 0x1016, 1, self.master_id << 16 | self.device_hb_timeout_ms)
        self.write_checked(node, 0x1029, 1, self.profile.error_behaviour)
        for w in n.sdo:
            self.write_checked(node, w.index, w.sub, w.value[m])
        if n.control_mode is not None:
            self.write_checked(node, 0x6043, 0, n.control_mode)
        if n.hold_setpoint is not None:
            h = n.hold_setpoint
            self.write_checked(node, h.index, h.sub, h.value[m])
        od = self._ods[n.role]
        for kind, specs in (("rpdo", n.rpdos), ("tpdo", n.tpdos)):
            base = 0x1400 if kind == "rpdo" else 0x1800
            wanted = {p.number: p for p in specs}
            for number in range(1, 513):
                if base + number - 1 not in od:
                    continue
                if number in wanted:
                    self._configure_pdo(node, wanted[number], kind, t.rpdo_deadline_ms)
                else:  # not used: invalid
                    ci = base + number - 1
                    cob = self.sdo_read(node, ci, 1)
                    assert isinstance(cob, int)
                    if not cob & PDO_NOT_VALID:
                        self.write_checked(node, ci, 1, cob | PDO_NOT_VALID)

    def _configure_pdo(self, node: int, p: PdoSpec, kind: str, deadline_ms: int) -> None:
        """The order of CiA 301: invalidate, parameters, count 0, entries, count, re-enable."""
        ci, mi = p.comm_index, p.map_index
        self.write_checked(node, ci, 1, p.cob_id | PDO_NOT_VALID)
        self.write_checked(node, ci, 2, p.transmission[self.mode])
        if kind == "tpdo":
            self.write_checked(node, ci, 5, p.event_timer_ms[self.mode])
        else:  # an RPDO's event timer is its deadline
            self.write_checked(node, ci, 5, deadline_ms)
        self.write_checked(node, mi, 0, 0)
        for i, e in enumerate(p.mapping, start=1):
            self.write_checked(node, mi, i, e.raw)
        self.write_checked(node, mi, 0, len(p.mapping))
        self.write_checked(node, ci, 1, p.cob_id)

    # ------------------------------------------------------------------ the cycle
    def cycle(self, send_sync: bool = True, wait_all: bool | None = None) -> Cycle:
        """One period: the SYNC (at its deadline; lockstep: now), then the TPDOs it triggers until
        all are in (``wait_all``; default: in lockstep only), the sensor's is in (the loop computes
        at once: the valves' TPDOs are handled when they come, before the next SYNC), or the
        wait ends."""
        if wait_all is None:
            wait_all = self.timing == "lockstep"
        link = self.link
        k = self.sync_count
        if send_sync and self.sync_running:
            if self.timing == "sync":
                due = self.sync_start_ns + k * self.period_ns
                now = link.now_ns()
                if now > due + self.period_ns:
                    missed = (now - due) // self.period_ns
                    self.counters.add("sync_overruns")
                    self.counters.add("sync_skipped", int(missed))
                    self.sync_start_ns += missed * self.period_ns  # keep the grid, skip the past
                    due += missed * self.period_ns
                self.pump(due)
            cyc = Cycle(k, link.now_ns())
            self.cycle_now = cyc
            link.send(Frame(self.profile.sync_cob_id, SYNC_FRAME_DATA))
            self.sync_count += 1
        else:
            cyc = Cycle(k, link.now_ns())
            self.cycle_now = cyc
        wait_ns = (
            self.timeouts.event_timeout_ms * 1_000_000
            if self.timing == "event"
            else self.timeouts.missing_tpdo_wait_us * 1000
        )
        valves = ("directional_valve", "pressure_valve")

        def complete() -> bool:
            have_sensor = cyc.position_m is not None
            if self.timing == "event" or not (wait_all or self.timing == "lockstep"):
                return have_sensor  # event mode: the valves' TPDOs come on change and timer
            return have_sensor and all(v in cyc.status for v in valves)

        self.pump(cyc.sync_ns + wait_ns, complete)
        cyc.complete = complete()
        return cyc

    def send_command(self, control_word: int, u1_v: float, u2_v: float) -> None:
        """The valves' RPDOs: the control word and the setpoints (u1 through the spool scaling,
        u2 through the PRV characteristic), encoded by the codec."""
        self.control_word = control_word
        for role, u in (("directional_valve", u1_v), ("pressure_valve", u2_v)):
            enc = self._enc[role]
            values = [
                u if name in ("u1_v", "u2_v") else float(control_word) for name in enc.field_names
            ]
            try:
                frame = enc.encode(values)
            except EncodeError:
                self.counters.add(f"command_out_of_range_{role}")
                values = [
                    0.0 if name in ("u1_v", "u2_v") else float(control_word)
                    for name in enc.field_names
                ]
                frame = enc.encode(values)
            self.link.send(frame)

    # ------------------------------------------------------------------ the climb
    def climb(self, target: ValveState = ValveState.ACTIVE) -> Cycle:
        """Enable both valves by RPDO with zero setpoints, one state per step, each confirmed on
        the status words; returns the cycle in which both report ``target``."""
        step_ns = round(self.timeouts.state_step_s * NS)
        order = [ValveState.INIT, ValveState.DISABLED, ValveState.HOLD, ValveState.ACTIVE]
        cyc = self.cycle(wait_all=True)
        states = self._valve_states(cyc)
        if any(s is None or s.is_fault for s in states.values()):
            # a fault state: 0x01 (FAULT_HOLD -> FAULT_DISABLED), then the bit-3 edge 0x09
            for cw, ok in (
                (0x01, {ValveState.FAULT_DISABLED, ValveState.INIT, ValveState.DISABLED}),
                (0x09, {ValveState.DISABLED}),
            ):
                cyc = self._step(cw, ok, step_ns)
        for state in order[: order.index(target) + 1]:
            cyc = self._step(CONTROL_WORDS[state], {state}, step_ns)
            self.log(f"valves {state.name} (0x{CONTROL_WORDS[state]:02X}) confirmed on 0x6041")
        return cyc

    def _valve_states(self, cyc: Cycle) -> dict[str, ValveState | None]:
        """The valves' states this cycle (event mode: their latest status words)."""
        words = self.last_status if self.timing == "event" else cyc.status
        return {
            r: state_of_status(words[r]) if r in words else None
            for r in ("directional_valve", "pressure_valve")
        }

    def _step(self, cw: int, accept: set[ValveState], step_ns: int, u2_v: float = 0.0) -> Cycle:
        start = self.link.now_ns()
        while True:
            self.send_command(cw, 0.0, u2_v)
            cyc = self.cycle(wait_all=True)
            states = self._valve_states(cyc)
            if all(s in accept for s in states.values()):
                return cyc
            if self.link.now_ns() - start > step_ns:
                raise BootError(
                    f"control word 0x{cw:02X}: the valves report { ({r: (s.name if s else None) for r, s in states.items()}) }, "
                    f"expected {[a.name for a in accept]} within {step_ns / NS:g} s"
                )

    # ------------------------------------------------------------------ supervision
    def supervise(self, cyc: Cycle, running: bool = True) -> list[str]:
        """Faults seen by this cycle (empty: healthy). Counts warnings and misses."""
        faults = []
        now = self.link.now_ns()
        sup = self.sup
        limit = self.master_hb_timeout_ms * 1_000_000
        for role, n in self.nodes.items():
            last = sup.heartbeat_ns.get(n.node_id)
            if last is None or now - last > limit:
                faults.append(f"heartbeat of {role} (node {n.node_id}) lost")
            elif sup.nmt.get(n.node_id) != NmtState.OPERATIONAL:
                faults.append(
                    f"{role} (node {n.node_id}) left OPERATIONAL (NMT 0x{sup.nmt.get(n.node_id, 0):02X})"
                )
        for _t, node, code, _reg in sup.emcy:
            if code != 0:
                faults.append(f"EMCY 0x{code:04X} from node {node}")
        sup.emcy.clear()
        if cyc.position_m is None:
            sup.missing_sensor_in_row += 1
            self.counters.add("missing_sensor_tpdo")
            if sup.missing_sensor_in_row >= self.timeouts.missing_tpdo_cycles:
                faults.append(f"no sensor TPDO for {sup.missing_sensor_in_row} cycles")
        else:
            sup.missing_sensor_in_row = 0
        if cyc.alarms:
            faults.append(f"sensor alarm 0x{cyc.alarms:04X} (0x6503)")
        fresh, self._fresh_status = self._fresh_status, {}
        if self.timing != "event":  # SYNC modes: one TPDO per valve and cycle
            missing = [r for r in ("directional_valve", "pressure_valve") if r not in fresh]
            if missing:
                sup.missing_valve_in_row += 1
                self.counters.add("missing_valve_tpdo")
                if sup.missing_valve_in_row >= self.timeouts.missing_tpdo_cycles:
                    faults.append(f"no TPDO from {missing} for {sup.missing_valve_in_row} cycles")
            else:
                sup.missing_valve_in_row = 0
        for role, word in fresh.items():
            state = state_of_status(word)
            if word & WARNING_BIT:
                sup.warnings += 1
                self.counters.add(f"warning_{role}")
            if not word & R_BIT:
                faults.append(
                    f"{role} in {state.name if state else hex(word)} (status word 0x{word:04X})"
                )
            elif running and state != ValveState.ACTIVE:
                faults.append(f"{role} left ACTIVE: {state.name if state else hex(word)}")
        return faults

    # ------------------------------------------------------------------ safe stop
    def safe_stop(self, reason: str) -> list[str]:
        """Safe setpoints, HOLD, DISABLED (each confirmed on the status words, a fault state
        being as safe), stop SYNC, NMT stop. Returns what could not be confirmed."""
        self.log(f"safe stop: {reason}")
        problems = []
        step_ns = round(self.timeouts.state_step_s * NS)
        u2_min = 0.0
        steps = (
            (
                0x0F,
                {
                    ValveState.ACTIVE,
                    ValveState.HOLD,
                    ValveState.FAULT_HOLD,
                    ValveState.FAULT_DISABLED,
                    ValveState.DISABLED,
                    ValveState.INIT,
                },
            ),
            (
                0x0B,
                {
                    ValveState.HOLD,
                    ValveState.FAULT_HOLD,
                    ValveState.FAULT_DISABLED,
                    ValveState.DISABLED,
                    ValveState.INIT,
                },
            ),
            (0x09, {ValveState.DISABLED, ValveState.FAULT_DISABLED, ValveState.INIT}),
        )
        if self.sync_running or self.timing == "event":
            for cw, ok in steps:
                try:
                    self._step(cw, ok, step_ns, u2_min)
                except (BootError, PeerTimeout) as exc:
                    problems.append(str(exc))
                    break
        self.sync_running = False
        self.link.send(nmt_frame(NmtCommand.STOP, 0))
        self.started = False
        return problems

    def report(self) -> dict[str, Any]:
        return {
            "counters": dict(self.counters.counts),
            "syncs": self.sync_count,
            "heartbeat_age_ms": {
                str(n): (self.link.now_ns() - t) / 1e6 for n, t in self.sup.heartbeat_ns.items()
            },
            "nmt": {str(n): s for n, s in self.sup.nmt.items()},
            "tpdo_counts": {f"0x{c:X}": v for c, v in self.tpdo_counts.items()},
        }
