"""Optional real-time settings of a loop process, each with graceful fallback and a report.

Every setting is asked for separately; a refusal (no privilege, no such CPU, not Linux) is
recorded with its reason and the loop runs anyway. The report goes into timing.json, so a result
always says under which conditions it was measured.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import os
import platform
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from plant_emulator.errors import ParameterError

MCL_CURRENT = 1
MCL_FUTURE = 2
PR_SET_TIMERSLACK = 29


@dataclass(frozen=True)
class RealtimeOptions:
    """What to ask the OS for. All off by default: a plain process."""

    fifo_priority: int = 0  # SCHED_FIFO priority 1..99; 0: leave the scheduler alone
    cpus: tuple[int, ...] = ()  # CPU affinity; empty: leave it alone
    lock_memory: bool = False  # mlockall(MCL_CURRENT | MCL_FUTURE): no page faults in the loop
    gc_mode: str = "freeze"  # "freeze": gc.freeze() + disable in the loop; "disable"; "default"
    # Linux timer slack (prctl PR_SET_TIMERSLACK): a blocking receive's timeout may fire this
    # late (50 us by default for normal processes); 0: leave it
    timer_slack_ns: int = 1000

    def __post_init__(self) -> None:
        if not 0 <= self.fifo_priority <= 99:
            raise ParameterError(f"SCHED_FIFO priority must be 0..99, got {self.fifo_priority}")
        if self.timer_slack_ns < 0:
            raise ParameterError(f"timer slack must be >= 0 ns, got {self.timer_slack_ns}")
        if self.gc_mode not in ("freeze", "disable", "default"):
            raise ParameterError(
                f"gc mode must be freeze, disable or default, got {self.gc_mode!r}"
            )

    def as_args(self) -> list[str]:
        args = ["--rt-priority", str(self.fifo_priority), "--gc", self.gc_mode]
        args += ["--timer-slack-us", f"{self.timer_slack_ns / 1000:g}"]
        if self.cpus:
            args += ["--cpus", ",".join(map(str, self.cpus))]
        if self.lock_memory:
            args.append("--mlock")
        return args


@dataclass
class RealtimeReport:
    granted: dict[str, Any] = field(default_factory=dict)
    refused: dict[str, str] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"granted": self.granted, "refused": self.refused}

    def describe(self) -> str:
        parts = [f"{k}={v}" for k, v in self.granted.items()]
        parts += [f"{k} refused ({v})" for k, v in self.refused.items()]
        return ", ".join(parts) or "none requested"


def apply_realtime(opts: RealtimeOptions) -> RealtimeReport:
    """Ask for each requested setting; never raise for a refusal."""
    rep = RealtimeReport()
    if opts.cpus:
        try:
            os.sched_setaffinity(0, set(opts.cpus))
            rep.granted["cpu_affinity"] = sorted(os.sched_getaffinity(0))
        except (OSError, AttributeError, ValueError) as exc:
            rep.refused["cpu_affinity"] = str(exc)
    if opts.fifo_priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(opts.fifo_priority))
            rep.granted["sched_fifo"] = opts.fifo_priority
        except (OSError, AttributeError) as exc:
            rep.refused["sched_fifo"] = f"{exc} (needs root or CAP_SYS_NICE / rtprio limit)"
    if opts.lock_memory:
        libc_name = ctypes.util.find_library("c")
        try:
            libc = ctypes.CDLL(libc_name, use_errno=True)
            if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
                err = ctypes.get_errno()
                raise OSError(err, os.strerror(err))
            rep.granted["mlockall"] = True
        except (OSError, AttributeError, TypeError) as exc:
            rep.refused["mlockall"] = f"{exc} (needs CAP_IPC_LOCK or a memlock limit)"
    if opts.timer_slack_ns:
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
            if libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(opts.timer_slack_ns), 0, 0, 0) != 0:
                err = ctypes.get_errno()
                raise OSError(err, os.strerror(err))
            rep.granted["timer_slack_ns"] = opts.timer_slack_ns
        except (OSError, AttributeError, TypeError) as exc:
            rep.refused["timer_slack_ns"] = str(exc)
    if opts.gc_mode == "freeze":
        gc.collect()
        gc.freeze()
        gc.disable()
        rep.granted["gc"] = "frozen and disabled in the loop"
    elif opts.gc_mode == "disable":
        gc.disable()
        rep.granted["gc"] = "disabled in the loop"
    return rep


def release_realtime(opts: RealtimeOptions) -> None:
    """Undo what affects the rest of the process (the garbage collector)."""
    if opts.gc_mode in ("freeze", "disable"):
        gc.enable()
        if opts.gc_mode == "freeze":
            gc.unfreeze()


def machine_info() -> dict[str, Any]:
    """The host a timing figure was measured on."""
    cpu = ""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    preempt = ""
    with contextlib.suppress(OSError):
        preempt = Path("/sys/kernel/realtime").read_text().strip()
    return {
        "hostname": platform.node(),
        "kernel": platform.release(),
        "kernel_version": platform.version(),
        "preempt_rt": preempt == "1",
        "cpu": cpu,
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "load_avg": os.getloadavg() if hasattr(os, "getloadavg") else None,
    }


def parse_cpus(spec: str | None) -> tuple[int, ...]:
    if not spec:
        return ()
    try:
        return tuple(int(c) for c in spec.split(",") if c.strip())
    except ValueError:
        raise ParameterError(f"--cpus needs comma-separated CPU numbers, got {spec!r}") from None


def add_rt_options(p: Any, pin: tuple[str, ...] = ("--cpus",)) -> Any:
    """The real-time options; ``pin`` names the CPU-affinity option(s) (one per process)."""
    g = p.add_argument_group("real-time settings (each falls back with a message if refused)")
    g.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        help="SCHED_FIFO priority 1..99 for the loop (default 0: normal scheduling)",
    )
    for option in pin:
        who = option.removeprefix("--").removesuffix("-cpus").replace("cpus", "the loop")
        g.add_argument(option, default=None, help=f"pin {who} to these CPUs, e.g. 1 or 2,3")
    g.add_argument("--mlock", action="store_true", help="mlockall: no page faults in the loop")
    g.add_argument(
        "--timer-slack-us",
        type=float,
        default=1.0,
        help="Linux timer slack of the loop: how late a blocking receive's timeout may fire "
        "(default 1 us; the kernel's default for a normal process is 50 us; 0: leave it)",
    )
    g.add_argument(
        "--gc",
        choices=("freeze", "disable", "default"),
        default="freeze",
        help="garbage collector in the loop (default freeze: gc.freeze() + disable)",
    )
    return g


def add_wait_options(g: Any) -> None:
    """How a node's loop waits for its next frame (``hil plant``, ``hil controller``, ``hil run``)."""
    g.add_argument(
        "--wait",
        choices=("block", "hybrid", "spin"),
        default="block",
        help="how the loop waits: 'block' in the kernel with a timeout (default), 'hybrid': "
        "block, but poll the bus for --spin-us around the moment a frame is due (keeps a "
        "virtual CPU awake), 'spin': poll all the time",
    )
    g.add_argument(
        "--spin-us",
        type=float,
        default=100.0,
        help="hybrid wait: the polling window around a due frame, in us (default 100)",
    )


def options_from_args(args: Any) -> RealtimeOptions:
    return RealtimeOptions(
        fifo_priority=args.rt_priority,
        cpus=parse_cpus(getattr(args, "cpus", None)),
        lock_memory=args.mlock,
        gc_mode=args.gc,
        timer_slack_ns=round(getattr(args, "timer_slack_us", 1.0) * 1000),
    )
