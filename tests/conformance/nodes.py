"""The project's processes as black boxes, and the bus between them and this suite.

- :class:`Proc`: ``hil plant ...`` / ``hil controller ...`` started with subprocess; stdout lines
  are collected with their CLOCK_MONOTONIC arrival time (section 6: READY / T0 lines); stopped
  with SIGTERM (then SIGKILL if it does not exit) by its own pid only.
- :func:`open_bus`: python-can's ``hil_local`` interface (through python-can's interface registry;
  the project registers it as a plugin) on a channel of its own, or SocketCAN ``vcan0``.
- :func:`vcan0_missing`: why vcan0 cannot be used here (None when it can).
"""

from __future__ import annotations

import atexit
import itertools
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import can

from .wire import REPO

INTERFACES = ("hil_local", "socketcan")


def hil_command() -> list[str]:
    exe = REPO / ".venv" / "bin" / "hil"
    if exe.exists():
        return [str(exe)]
    return [sys.executable, "-m", "hil"]  # the same console script


def vcan0_missing() -> str | None:
    if not hasattr(socket, "AF_CAN"):
        return "this Python/kernel has no AF_CAN"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)  # type: ignore[attr-defined]
        s.close()
    except OSError as exc:
        return f"cannot open a raw CAN socket: {exc}"
    if not Path("/sys/class/net/vcan0").exists():
        return "no vcan0 interface (/sys/class/net/vcan0)"
    return None


def software_emulated() -> bool:
    """True under QEMU's TCG software emulation (the CI VM of scripts/vcan_vm.py when the host
    has no usable KVM): Python runs ~12-15x slower there and process starts ~50x slower, so the
    wall-clock scenarios run at a lower rate (section 3 counts in samples, so the rules are the
    same) and waits are longer."""
    try:
        return "QEMU TCG" in Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        return False


EMULATED = software_emulated()
SLOW = 20.0 if EMULATED else 1.0  # how much longer to wait for anything

_channels = itertools.count()


@dataclass
class BusSpec:
    interface: str
    channel: str

    def args(self) -> list[str]:
        return ["-i", self.interface, "-c", self.channel]


def new_bus_spec(interface: str, name: str) -> BusSpec:
    if interface == "socketcan":
        return BusSpec("socketcan", "vcan0")
    return BusSpec("hil_local", f"conformance-{name}-{os.getpid()}-{next(_channels)}")


def open_bus(spec: BusSpec) -> can.BusABC:
    return can.Bus(interface=spec.interface, channel=spec.channel)


def message(frame_id: int, data: bytes, *, extended: bool = False) -> can.Message:
    return can.Message(arbitration_id=frame_id, data=data, is_extended_id=extended, dlc=len(data))


_live: list[Proc] = []


@atexit.register
def _no_process_left_behind() -> None:
    for proc in _live:
        if proc.p.poll() is None:
            proc.p.kill()


class Proc:
    """One project process. ``lines`` holds (monotonic_ns, line) of its stdout."""

    def __init__(self, args: list[str], workdir: Path, name: str) -> None:
        workdir.mkdir(parents=True, exist_ok=True)
        self.name = name
        self.args = args
        self.stderr_path = workdir / f"{name}.stderr.txt"
        self._stderr = self.stderr_path.open("w")
        self.lines: list[tuple[int, str]] = []
        self._cond = threading.Condition()
        self.p = subprocess.Popen(
            [*hil_command(), *args],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            stdin=subprocess.DEVNULL,
            text=True,
            bufsize=1,
            start_new_session=True,  # a signal for it does not reach the test process
        )
        _live.append(self)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            with self._cond:
                self.lines.append((time.monotonic_ns(), line.rstrip("\n")))
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def wait_line(self, prefix: str, timeout: float = 60.0 * SLOW) -> tuple[int, str]:
        """The first stdout line starting with ``prefix`` (blocks until it comes)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for t, line in self.lines:
                    if line.startswith(prefix):
                        return t, line
                left = deadline - time.monotonic()
                if left <= 0 or (self.p.poll() is not None and not self._reader.is_alive()):
                    raise AssertionError(
                        f"{self.name}: no line {prefix!r} (rc={self.p.poll()}); "
                        f"stdout {self.lines[-5:]}, stderr {self.stderr()[-2000:]}"
                    )
                self._cond.wait(min(left, 0.5))

    def stderr(self) -> str:
        if not self._stderr.closed:
            self._stderr.flush()
        return self.stderr_path.read_text(errors="replace")

    def wait(self, timeout: float) -> int | None:
        try:
            return self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            return None

    def terminate(self, timeout: float = 15.0) -> int:
        """SIGTERM, wait; SIGKILL if it is still there. Returns the exit code."""
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)
        self._reader.join(2)
        self._stderr.close()
        return self.p.returncode

    def stdout_text(self) -> str:
        with self._cond:
            return "\n".join(line for _, line in self.lines)
