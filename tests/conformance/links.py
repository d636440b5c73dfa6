"""The two foreign nodes of this suite, written from docs/protocol.md:

- :class:`ControllerLink`: a foreign CONTROLLER talking to ``hil plant`` (receives positions and
  telemetry, sends ValveCommand frames it builds itself, good or deliberately bad).
- :class:`PlantLink`: a foreign PLANT talking to ``hil controller`` (sends SensorPosition and, if
  asked, telemetry; collects everything the controller sends).

Both keep a transcript of every frame (monotonic receive/send time, direction, ID, data), so the
tests can check sender rules (CRC, alive counter, ranges) over whole runs.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import can

from .nodes import SLOW, message
from .wire import ACTIVE, AliveTx, Codec, Decoded, Unwrapper


@dataclass
class Frame:
    t: float  # time.time() (python-can stamps are wall clock); the sender's stamp for rx frames
    mono: float  # time.monotonic() on this side
    direction: str  # "rx" or "tx"
    frame_id: int
    data: bytes
    extended: bool = False
    decoded: Decoded | None = None
    k: int | None = None  # the (unwrapped) sample the frame carries or, telemetry, was sent with
    sent_t: float | None = None  # tx frames: time.time() once bus.send() returned (it has left)
    sent_mono: float | None = None  # tx frames: time.monotonic() once bus.send() returned


@dataclass
class Position:
    k: int
    counter: int
    alive: int | None
    y: float
    raw_position: int
    frame: Frame
    telemetry: dict[str, Decoded] = field(default_factory=dict)


class ControllerLink:
    """This suite as the controller: plant frames in, commands out."""

    def __init__(self, bus: can.BusABC, profile: str = "default") -> None:
        self.bus = bus
        self.codec = Codec(profile)
        self.profile = profile
        self.tx = AliveTx()
        self.frames: list[Frame] = []
        self.unwrap = Unwrapper()
        self.positions: list[Position] = []
        self.telemetry: dict[int, dict[str, Decoded]] = {}  # k -> message name -> last decoded
        self.pos_name = "SensorPosition" if profile == "default" else "PositionSensor_TPDO1"
        self.pos_id = self.codec.spec(self.pos_name).frame_id

    # ---- receiving

    def recv_frame(self, timeout: float) -> Frame | None:
        m = self.bus.recv(timeout)
        if m is None:
            return None
        data = bytes(m.data)
        f = Frame(m.timestamp, time.monotonic(), "rx", m.arbitration_id, data, m.is_extended_id)
        if not m.is_extended_id and m.arbitration_id in self.codec.by_id:
            f.decoded = self.codec.decode(m.arbitration_id, data)
        self.frames.append(f)
        return f

    def next_position(self, timeout: float = 2.0 * SLOW) -> Position | None:
        """The next position frame; telemetry received meanwhile is filed under the last k."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            f = self.recv_frame(left)
            if f is None:
                return None
            d = f.decoded
            if d is None:
                continue
            if f.frame_id == self.pos_id:
                assert d.sample is not None
                k = self.unwrap(d.sample)
                f.k = k
                p = Position(k, d.sample, d.alive, d.values["position_m"], d.raw["Position"], f)
                self.positions.append(p)
                return p
            if self.positions:
                k = self.positions[-1].k
                f.k = k
                self.telemetry.setdefault(k, {})[d.name] = d
                self.positions[-1].telemetry[d.name] = d

    def drain(self, timeout: float) -> None:
        """Collect whatever arrives for ``timeout`` seconds (blocking receive, no sleeping)."""
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            if self.recv_frame(left) is None:
                break

    # ---- sending

    def send_raw(self, frame_id: int, data: bytes, *, extended: bool = False) -> Frame:
        t, mono = time.time(), time.monotonic()  # both taken before the frame leaves
        self.bus.send(message(frame_id, data, extended=extended))
        f = Frame(
            t, mono, "tx", frame_id, data, extended, sent_t=time.time(), sent_mono=time.monotonic()
        )
        self.frames.append(f)
        return f

    def command_frame(
        self,
        k: int,
        mode: int = ACTIVE,
        u1: float = 0.0,
        u2: float = 5.0,
        *,
        alive: int | None = None,
        raw: dict[str, int] | None = None,
        crc: int | None = None,
    ) -> bytes:
        """A ValveCommand (default profile); ``alive=None`` takes the next counter value."""
        if alive is None:
            alive = self.tx.take()
        return self.codec.encode(
            "ValveCommand",
            {"u1_v": u1, "u2_v": u2, "mode": mode},
            alive=alive,
            sample=k,
            raw=raw,
            crc=crc,
        )

    def command(
        self, k: int, mode: int = ACTIVE, u1: float = 0.0, u2: float = 5.0, **kw: object
    ) -> bytes:
        data = self.command_frame(k, mode, u1, u2, **kw)  # type: ignore[arg-type]
        self.send_raw(0x110, data)
        return data

    def canopen_command(
        self,
        k: int,
        mode: int,
        u1: float,
        u2: float,
        which: tuple[str, ...] = ("PDV_RPDO1", "PRV_RPDO1"),
        modes: dict[str, int] | None = None,
    ) -> dict[str, bytes]:
        sent = {}
        for name in which:
            value = {"PDV_RPDO1": {"u1_v": u1}, "PRV_RPDO1": {"u2_v": u2}}[name]
            m = (modes or {}).get(name, mode)
            data = self.codec.encode(name, {**value, "mode": m}, sample=k)
            self.send_raw(self.codec.spec(name).frame_id, data)
            sent[name] = data
        return sent


class PlantLink:
    """This suite as the plant: positions out, the controller's frames in."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.codec = Codec("default")
        self.tx = AliveTx()
        self.tel_tx = {name: AliveTx() for name in ("PlantPressures", "PlantStatus")}
        self.frames: list[Frame] = []

    def recv_frame(self, timeout: float) -> Frame | None:
        m = self.bus.recv(timeout)
        if m is None:
            return None
        data = bytes(m.data)
        f = Frame(m.timestamp, time.monotonic(), "rx", m.arbitration_id, data, m.is_extended_id)
        if not m.is_extended_id and m.arbitration_id in self.codec.by_id:
            f.decoded = self.codec.decode(m.arbitration_id, data)
        self.frames.append(f)
        return f

    def position_frame(
        self,
        k: int,
        y: float,
        *,
        alive: int | None = None,
        raw: dict[str, int] | None = None,
        crc: int | None = None,
    ) -> bytes:
        if alive is None:
            alive = self.tx.take()
        return self.codec.encode(
            "SensorPosition",
            {"position_m": y, "sensor_status": 0},
            alive=alive,
            sample=k,
            raw=raw,
            crc=crc,
        )

    def send_raw(self, frame_id: int, data: bytes) -> Frame:
        t, mono = time.time(), time.monotonic()  # both taken before the frame leaves
        self.bus.send(message(frame_id, data))
        f = Frame(t, mono, "tx", frame_id, data, sent_t=time.time(), sent_mono=time.monotonic())
        self.frames.append(f)
        return f

    def send_valve_state(self, state: int) -> None:
        """PlantPressures and PlantStatus with this ValveState (the rest plausible)."""
        p = self.codec.encode(
            "PlantPressures",
            {"p1_pa": 20e5, "p2_pa": 20e5, "ps_pa": 50e5, "valve_state": state},
            alive=self.tel_tx["PlantPressures"].take(),
        )
        self.send_raw(0x300, p)
        s = self.codec.encode(
            "PlantStatus", {"valve_state": state}, alive=self.tel_tx["PlantStatus"].take()
        )
        self.send_raw(0x303, s)

    def collect(
        self,
        timeout: float,
        *,
        until_command: int | None = None,
        with_status: bool = False,
        status_wait: float = 0.05 * SLOW,
    ) -> list[Frame]:
        """Frames received within ``timeout``; with ``until_command`` (a 16-bit counter), stop
        once the ValveCommand carrying it arrived (and, ``with_status``, the ControllerStatus
        carrying it and a ControllerObserver after it, waited for ``status_wait`` at most)."""
        got: list[Frame] = []
        deadline = time.monotonic() + timeout
        command = status = observer = False
        while (left := deadline - time.monotonic()) > 0:
            f = self.recv_frame(left)
            if f is None:
                break
            got.append(f)
            if until_command is None or f.decoded is None:
                continue
            if f.frame_id == 0x110 and f.decoded.sample == until_command and not command:
                command = True
                deadline = min(deadline, time.monotonic() + status_wait)
            elif f.frame_id == 0x400 and f.decoded.sample == until_command:
                status = True
            elif f.frame_id == 0x401 and status:
                observer = True
            if command and (not with_status or (status and observer)):
                break
        return got
