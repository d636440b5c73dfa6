"""Counted events by name, and a rate-limited log of them: every rejection has a reason and a
count, never a crash, and a flood of rejections never floods the log."""

from __future__ import annotations

import contextlib
import logging
import time
from dataclasses import dataclass, field
from typing import TextIO


@dataclass
class Counters:
    """Counted events, by name; every rejection has a reason and a count, never a crash."""

    counts: dict[str, int] = field(default_factory=dict)

    def add(self, name: str, n: int = 1) -> None:
        self.counts[name] = self.counts.get(name, 0) + n

    def get(self, name: str) -> int:
        return self.counts.get(name, 0)


class RateLimitedLog:
    """One clear line per kind of event: the first occurrence in full, then at most one summary
    line per ``interval_s`` with the count since. Never raises.

    Lines go to ``stream`` if one is given, else to the ``hil.nodes`` logger at WARNING (so the
    rate limit holds whatever ``--log-level`` lets through)."""

    def __init__(self, prefix: str, stream: TextIO | None = None, interval_s: float = 1.0) -> None:
        self.prefix = prefix
        self.stream = stream
        self.logger = logging.getLogger("hil.nodes")
        self.interval_s = interval_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def event(self, kind: str, detail: str) -> None:
        now = time.monotonic()
        last = self._last.get(kind)
        if last is not None and now - last < self.interval_s:
            self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
            return
        more = self._suppressed.pop(kind, 0)
        suffix = f" (+{more} more since the last report)" if more else ""
        self._last[kind] = now
        line = f"{self.prefix}: {kind}: {detail}{suffix}"
        if self.stream is None:
            self.logger.warning("%s", line)  # logging never raises into the caller
            return
        with contextlib.suppress(OSError, ValueError):  # a closed stream must not stop a loop
            print(line, file=self.stream, flush=True)
