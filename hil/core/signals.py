"""Stopping a node politely: SIGTERM and SIGINT set a flag that its loop looks at between frames."""

from __future__ import annotations

import signal
import threading


class StopFlag:
    """SIGTERM/SIGINT set a flag; the loops look at it between frames."""

    def __init__(self) -> None:
        self.stop = False
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, self._set)
            signal.signal(signal.SIGINT, self._set)

    def _set(self, *_: object) -> None:
        self.stop = True

    def __call__(self) -> bool:
        """True once told to stop: the flag as a ``stop()`` callable for the runners."""
        return self.stop
