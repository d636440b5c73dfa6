"""The controller node: wakes on each position frame, answers it with a command frame.

:class:`ControllerNode` is the participant (no I/O): position frames in, command and status
frames out. It knows nothing about what is on the other side of the bus: the emulator or a rig
look the same, described by the DBC and profile. :func:`run_controller` is its runner.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from controller.controllers import Controller
from hil.codec import AliveSupervisor, Codec, Frame, sample_delta
from hil.e2e import E2EStatus
from hil.errors import DecodeError, EncodeError
from hil.frames import GroupAssembler, Mode, ValveCommand, encode_command, position_from_fields
from hil.plant_node import Counters
from plant_emulator.errors import InvalidInput

CONTROLLER_STATE = {"INIT": 0, "ACTIVE": 1, "FAULT": 2, "HOLD": 3}


class ControllerNode:
    """One controller on the bus: sample k in, the command answering k out."""

    def __init__(
        self,
        controller: Controller,
        codec: Codec,
        period_s: float,
        samples: int | None = None,
        status_every: int = 10,
    ) -> None:
        self.controller = controller
        self.codec = codec
        self.period_s = period_s
        self.samples = samples
        self.status_every = max(0, status_every)
        self.counters = Counters()
        self.supervisor = AliveSupervisor()
        self._assembler = GroupAssembler(codec, "position")
        self._position_names = {m.name for m in codec.messages("position")}
        self.last_sample: int | None = None
        self.k = -1  # unwrapped index of the last answered sample
        self._last_frames: list[Frame] = []
        self.state = "INIT"
        # one tuple per answered sample, turned into arrays by arrays(): cheap in the loop
        self._log: list[tuple[float, ...]] = []
        self._tx: dict[int, int] = {}
        self._post: tuple[int, int, int, int, float, float, float, float] | None = None
        self.answered = 0

    @property
    def done(self) -> bool:
        return self.samples is not None and self.k >= self.samples - 1

    def on_frame(self, frame: Frame, t_rx_ns: int) -> list[Frame]:
        """A received frame -> the command frames to send now (maybe none).

        Send them, then call :meth:`after_send` for the bookkeeping and the status frames."""
        if self._post is not None:  # the caller did not call after_send: do it now
            self.after_send()
        try:
            part = self.codec.decode(*frame)
        except DecodeError as exc:
            self.counters.add(f"rejected_{exc.reason}")
            return []
        if part.message not in self._position_names:
            return []  # telemetry of the rig: not an input of the controller
        status = self.supervisor.check(part.message, part.alive)
        self.counters.add(f"e2e_{status.name.lower()}")
        if status == E2EStatus.REPEATED:
            return []
        fields = self._assembler.add(part)
        if fields is None or part.sample is None:
            return []
        try:
            pos = position_from_fields(part.sample, fields)
        except DecodeError as exc:
            self.counters.add(f"rejected_{exc.reason}")
            return []
        if pos.sensor_status != 0:
            self.counters.add("rejected_sensor_fault")
            return []
        if self.last_sample is not None:
            d = sample_delta(pos.sample, self.last_sample)
            if d == 0:  # the emulator repeated a sample we answered: answer it again
                self.counters.add("repeated_samples")
                return list(self._last_frames)
            if d < 0:
                self.counters.add("stale_samples")
                return []
            if d > 1:
                self.counters.add("skipped_samples", d - 1)
                self.controller.coast(pos.position_m, d - 1)
            k = self.k + d
        else:
            k = pos.sample
        return self._answer(k, pos.sample, pos.position_m, t_rx_ns)

    def _answer(self, k: int, sample: int, y: float, t_rx_ns: int) -> list[Frame]:
        start = time.perf_counter_ns()
        t = k * self.period_s
        try:
            u1, u2 = self.controller.step(t, y)
            frames = encode_command(self.codec, ValveCommand(sample, u1, u2, Mode.ACTIVE))
            self.state = "ACTIVE"
        except (InvalidInput, EncodeError) as exc:
            self.counters.add(f"unusable_{type(exc).__name__}")
            u1, u2 = 0.0, self.controller.model.u2_min_v
            frames = encode_command(self.codec, ValveCommand(sample, u1, u2, Mode.HOLD))
            self.state = "HOLD"
        compute = time.perf_counter_ns() - start
        self.last_sample, self.k = sample, k
        self._last_frames = frames
        self.answered += 1
        # bookkeeping waits until the command is on its way (after_send)
        self._post = (k, sample, t_rx_ns, compute, y, t, u1, u2)
        return frames

    def after_send(self, t_tx_ns: int = 0) -> list[Frame]:
        """Record the sample just answered and return its status frames (decimated).

        Called once the command frames are sent, so none of this delays the answer.
        """
        post, self._post = self._post, None
        if post is None:
            return []
        k, sample, t_rx_ns, compute, y, t, u1, u2 = post
        self._tx[k] = t_tx_ns
        z = self.controller.estimates()
        self._log.append(
            (
                k,
                t_rx_ns,
                compute,
                y,
                self.controller.trajectory.reference(t)[0],
                u1,
                u2,
                z.get("x1_m", math.nan),
                z.get("x2_mps", math.nan),
                z.get("x3_mps2", math.nan),
                z.get("x4_mps3", math.nan),
                z.get("d1_mps2", math.nan),
            )
        )
        return self._status(k, sample)

    def _status(self, k: int, sample: int) -> list[Frame]:
        if self.status_every == 0 or k % self.status_every:
            return []
        est = self.controller.estimates()
        values = {
            "controller_state": CONTROLLER_STATE[self.state],
            "tracking_error_m": self.controller.error_m,
            "velocity_estimate_mps": est.get("x2_mps", 0.0),
            "x3_estimate_mps2": est.get("x3_mps2", 0.0),
            "x4_estimate_mps3": est.get("x4_mps3", 0.0),
            "d1_estimate_mps2": est.get("d1_mps2", 0.0),
        }
        frames = []
        for m in self.codec.messages("status"):
            part = {key: v for key, v in values.items() if key in m.fields}
            try:
                frames += self.codec.encode("status", part, sample)
            except EncodeError:
                self.counters.add("status_out_of_range")
        return frames

    def result(self) -> dict[str, Any]:
        return {
            "answered": self.answered,
            "last_k": self.k,
            "counters": dict(self.counters.counts),
            "state": self.state,
        }

    def arrays(self) -> dict[str, np.ndarray]:
        self.after_send()
        names = (
            "k",
            "rx_ns",
            "controller_compute_ns",
            "y_meas_m",
            "yd_m",
            "u1_v",
            "u2_v",
            "x1_hat_m",
            "x2_hat_mps",
            "x3_hat_mps2",
            "x4_hat_mps3",
            "d1_hat_mps2",
        )
        table = np.array(self._log, dtype=float).reshape(-1, len(names))
        order = np.argsort(table[:, 0], kind="stable")
        table = table[order]
        out = {name: table[:, i] for i, name in enumerate(names)}
        for name in ("k", "rx_ns", "controller_compute_ns"):
            out[name] = table[:, names.index(name)].astype(np.int64)
        out["tx_ns"] = np.array([self._tx.get(int(k), 0) for k in out["k"]], dtype=np.int64)
        return out


Sender = Callable[[Frame], None]
Receiver = Callable[[float], "Frame | None"]


@dataclass
class ControllerRunSettings:
    idle_timeout_s: float = 10.0  # stop when no position frame came for this long (after start)
    startup_timeout_s: float = 30.0  # ... or before the first one


def run_controller(
    node: ControllerNode,
    send: Sender,
    recv: Receiver,
    settings: ControllerRunSettings,
    stop: Callable[[], bool] = lambda: False,
    now_ns: Callable[[], int] = time.monotonic_ns,
) -> str:
    """Serve position frames until done, idle, or told to stop. Returns why it stopped."""
    last_rx = now_ns()
    while not stop():
        f = recv(0.05)
        t = now_ns()
        if f is None:
            limit = settings.idle_timeout_s if node.answered else settings.startup_timeout_s
            if (t - last_rx) / 1e9 > limit:
                return "idle"
            continue
        commands = node.on_frame(f, t)
        if commands:
            last_rx = t
            for c in commands:
                send(c)
            for s in node.after_send(now_ns()):
                send(s)
            if node.done:
                return "done"
    return "stopped"
