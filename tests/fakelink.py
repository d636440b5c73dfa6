"""A deterministic stand-in for a bus between the emulator and a controller, on a fake clock.

The plant's ``send`` hands a position frame to a real :class:`ControllerNode`; its answer
becomes receivable ``delay_ns(k)`` later. The plant's ``recv(timeout)`` jumps the fake clock to
the next arrival or to the timeout. No thread, no sleep: simulated time only.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable

from controller import ControllerConfig, make_controller
from controller.trajectory import Sine
from hil.core.clock import FakeClock
from hil.nodes.controller import ControllerNode
from hil.wire.codec import Codec
from hil.wire.profile import load_profile
from hil.wire.types import Frame


class FakeLink:
    def __init__(
        self,
        clock: FakeClock,
        period_s: float,
        delay_ns: Callable[[int], int],
        controller: str = "ofdc",
    ) -> None:
        self.clock = clock
        self.delay_ns = delay_ns
        ctrl = make_controller(controller, ControllerConfig(), Sine(), period_s)
        self.node = ControllerNode(ctrl, Codec(load_profile("default")), period_s)
        self._codec = Codec(load_profile("default"))  # reads the sample counter of a frame
        self._queue: list[tuple[int, int, Frame]] = []
        self._seq = 0
        self.sent_positions = 0

    def send(self, frame: Frame) -> None:
        if frame.arbitration_id != 0x100:
            return  # telemetry: nobody listens here
        self.sent_positions += 1
        now = self.clock.now_ns()
        commands = self.node.on_frame(frame, now)
        # the delay of the answer to sample k, k from the frame (the node's own bookkeeping of
        # the answer may wait until after_send: ControllerNode.on_frame)
        sample = self._codec.decode(*frame).sample
        d = self.delay_ns(0 if sample is None else sample)
        self.node.after_send(now + d)
        for c in commands:
            self._seq += 1
            heapq.heappush(self._queue, (now + d, self._seq, c))

    def recv(self, timeout_s: float) -> tuple[Frame, int] | None:
        """The next answer within the timeout and its arrival time (the fake clock jumps)."""
        now = self.clock.now_ns()
        limit = now + int(timeout_s * 1e9)
        if self._queue and self._queue[0][0] <= limit:
            due, _, frame = heapq.heappop(self._queue)
            self.clock.t_ns = max(now, due)
            return frame, due
        self.clock.t_ns = max(now, limit)
        return None
