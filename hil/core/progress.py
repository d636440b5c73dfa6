"""Progress output of long jobs on stderr: a bar on a terminal, a few plain lines on a pipe."""

from __future__ import annotations

import logging
import sys


def log(msg: str) -> None:
    """One line of progress: an INFO message of the ``hil`` logger (stderr, see ``--log-level``)."""
    logging.getLogger("hil").info(msg)


class ProgressBar:
    """Progress of one long job on stderr: a bar redrawn in place on a terminal; on a pipe or a
    log file plain lines (a few milestones), never carriage-return frames."""

    def __init__(self, prefix: str, tty: bool | None = None, milestones: int = 4) -> None:
        self.prefix = prefix
        self.tty = sys.stderr.isatty() if tty is None else tty
        self._next = 1.0 / milestones
        self._step = 1.0 / milestones

    def update(self, frac: float) -> None:
        if self.tty:
            filled = int(frac * 20)
            print(
                f"\r{self.prefix} [{'#' * filled:<20}] {frac * 100:5.1f} %",
                end="",
                file=sys.stderr,
                flush=True,
            )
        elif frac >= self._next - 1e-9 and frac < 1.0:
            log(f"{self.prefix} {frac * 100:3.0f} %")
            while self._next <= frac + 1e-9:
                self._next += self._step

    def done(self, what: str) -> None:
        if self.tty:
            print(f"\r{self.prefix} {what}" + " " * 12, file=sys.stderr, flush=True)
        else:
            log(f"{self.prefix} {what}")
