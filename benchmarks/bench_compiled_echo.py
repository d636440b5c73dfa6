"""Benchmark: what a compiled receive-and-answer could win on hil_local (a prototype, measured).

A 1 kHz ping-pong between two fresh processes on one hil_local channel, like the floor
(``hil.rt.floor``): the sender sleeps until each absolute deadline, sends a ping, waits for the
answer; the echo waits in ``select`` and answers at once. Three ways for the echo to receive and
answer, interleaved, ``--repeats`` times:

* ``bus``: ``LocalBus.recv_frame`` and ``LocalBus.send_frame`` (what the nodes and the floor do);
* ``python``: bare socket calls on the bus's own socket from Python (``recvfrom``, one
  ``struct.pack``, ``sendto`` to each peer): the bus's checks and bookkeeping left out;
* ``compiled``: after ``select``, one numba call that reads the datagram (libc ``recv``), stamps
  the answer (libc ``clock_gettime``) and sends it (libc ``sendto``), through ctypes.

The sender always uses bare socket calls, so only the echo's half differs. Reported: the round
trip to the answer's header stamp (as the floor and the loop measure it) and until the sender
had read it, p50/p99 in us, and missed periods. The prototype has none of the bus's semantics
(filters, peer discovery, errors); it bounds what compiling the controller's receive and send
into its one-call answer (``hil.nodes.fastpath``) could take off the round trip.

    python benchmarks/bench_compiled_echo.py --out out/bench_compiled_echo.json
"""

from __future__ import annotations

import argparse
import ctypes
import json
import select
import socket
import subprocess
import sys
import time
import uuid
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit

MSG_DONTWAIT = 0x40  # Linux
STOP_SIZE = 20  # the sender's stop datagram: a header and 4 bytes
VARIANTS = ("python", "compiled", "bus")

_libc = ctypes.CDLL(None, use_errno=True)
_recv = _libc.recv
_recv.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
_recv.restype = ctypes.c_ssize_t
_sendto = _libc.sendto
_sendto.argtypes = [
    ctypes.c_int,
    ctypes.c_void_p,
    ctypes.c_size_t,
    ctypes.c_int,
    ctypes.c_void_p,
    ctypes.c_uint32,
]
_sendto.restype = ctypes.c_ssize_t
_clock_gettime = _libc.clock_gettime
_clock_gettime.argtypes = [ctypes.c_int, ctypes.c_void_p]
_clock_gettime.restype = ctypes.c_int


@njit(cache=False)
def _echo_once(fd: int, buf: Any, addr: Any, addr_len: int, ts: Any) -> int:
    """Read one datagram; a 24-byte hil_local frame is answered (id 0x201, stamped now)."""
    n = _recv(fd, buf.ctypes.data, buf.shape[0], MSG_DONTWAIT)
    if n != 24 or buf[0] != 1:
        return n
    buf[4] = 0x01  # arbitration id 0x201, little-endian u32 at bytes 4..7
    buf[5] = 0x02
    buf[6] = 0
    buf[7] = 0
    _clock_gettime(0, ts.ctypes.data)  # CLOCK_REALTIME, as the bus's time.time() stamp
    buf[8:16].view(np.float64)[0] = ts[0] + ts[1] * 1e-9
    return _sendto(fd, buf.ctypes.data, 24, MSG_DONTWAIT, addr.ctypes.data, addr_len)


def _sockaddr_un(path: str) -> np.ndarray:
    raw = path.encode()
    a = np.zeros(2 + len(raw) + 1, dtype=np.uint8)
    a[0], a[1] = socket.AF_UNIX & 0xFF, socket.AF_UNIX >> 8
    a[2 : 2 + len(raw)] = np.frombuffer(raw, np.uint8)
    return a


def _open(channel: str) -> Any:
    import can

    bus = can.Bus(interface="hil_local", channel=channel)
    give_up = time.monotonic() + 30.0
    while not bus._peers and time.monotonic() < give_up:
        bus._rescan()
        time.sleep(0.01)
    if not bus._peers:
        raise SystemExit("no peer on the channel within 30 s")
    return bus


def echo(variant: str, channel: str) -> None:
    from hil.bus import localbus as lb

    buf, ts = np.zeros(128, dtype=np.uint8), np.zeros(2, dtype=np.int64)
    _echo_once(-1, buf, np.zeros(8, dtype=np.uint8), 8, ts)  # compile before anything else
    bus = _open(channel)
    sock = bus._sock
    rlist = [sock.fileno()]
    addr = _sockaddr_un(bus._peers[0])
    try:
        while variant == "bus":  # as the floor and the nodes receive: the bus waits itself
            got = bus.recv_frame(10.0)
            if got is None or len(got[1]) != 8:
                return
            bus.send_frame(0x201, got[1])
        while select.select(rlist, [], [], 10.0)[0]:
            if variant == "compiled":
                if _echo_once(rlist[0], buf, addr, len(addr), ts) == STOP_SIZE:
                    return
                continue
            try:
                raw, _ = sock.recvfrom(128, MSG_DONTWAIT)
            except BlockingIOError:
                continue
            if len(raw) == STOP_SIZE:
                return
            if len(raw) != lb.HEADER_SIZE + 8:
                continue  # the bus's control datagrams
            datagram = lb.HEADER.pack(1, 0, 8, 0x201, time.time()) + raw[lb.HEADER_SIZE :]
            for peer in bus._peers:
                sock.sendto(datagram, MSG_DONTWAIT, peer)
    finally:
        bus.shutdown()


def send(channel: str, periods: int) -> dict[str, Any]:
    from hil.bus import localbus as lb

    bus = _open(channel)
    sock = bus._sock
    rlist = [sock.fileno()]
    offset_ns = time.time_ns() - time.monotonic_ns()
    stamped = np.full(periods, np.nan)
    read = np.full(periods, np.nan)
    time.sleep(3.0)  # the echo has found this node and compiled
    period_ns = 1_000_000
    start = time.monotonic_ns() + 10 * period_ns
    for k in range(periods):
        deadline = start + k * period_ns
        left = deadline - time.monotonic_ns()
        if left > 0:
            time.sleep(left / 1e9)
        t0 = time.monotonic_ns()
        datagram = lb.HEADER.pack(1, 0, 8, 0x200, time.time()) + k.to_bytes(8, "little")
        for peer in bus._peers:
            sock.sendto(datagram, MSG_DONTWAIT, peer)
        while True:
            wait = (deadline + period_ns - time.monotonic_ns()) / 1e9
            if wait <= 0 or not select.select(rlist, [], [], wait)[0]:
                break
            raw, _ = sock.recvfrom(128, MSG_DONTWAIT)
            if len(raw) != lb.HEADER_SIZE + 8:
                continue
            if int.from_bytes(raw[lb.HEADER_SIZE :], "little") == k:
                stamp_s = lb.HEADER.unpack_from(raw)[4]
                stamped[k] = round(stamp_s * 1e9) - offset_ns - t0
                read[k] = time.monotonic_ns() - t0
                break
    stop = lb.HEADER.pack(1, 0, 4, 0x200, time.time()) + b"stop"
    for peer in bus._peers:
        sock.sendto(stop, MSG_DONTWAIT, peer)
    bus.shutdown()
    ok = np.isfinite(stamped)
    if not ok.any():
        raise SystemExit("no answer at all")
    p50, p99 = np.percentile(stamped[ok] / 1e3, [50, 99])
    return {
        "round_trip_p50_us": round(float(p50), 1),
        "round_trip_p99_us": round(float(p99), 1),
        "read_round_trip_p50_us": round(float(np.percentile(read[ok] / 1e3, 50)), 1),
        "missed": int(periods - ok.sum()),
        "periods": periods,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--duration-s", type=float, default=4.0, help="per case (default 4)")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved rounds (default 3)")
    ap.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    ap.add_argument("--role", choices=("echo",), help=argparse.SUPPRESS)
    ap.add_argument("--variant", choices=VARIANTS, help=argparse.SUPPRESS)
    ap.add_argument("--channel", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.role == "echo":
        echo(args.variant, args.channel)
        return 0
    if not args.duration_s > 0 or args.repeats < 1:
        ap.error("--duration-s > 0 and --repeats >= 1 are required")
    rows = []
    for r in range(args.repeats):
        for variant in VARIANTS:
            channel = f"echo-{variant}-{uuid.uuid4().hex[:8]}"
            child = subprocess.Popen(
                [sys.executable, __file__, "--role", "echo", "--variant", variant,
                 "--channel", channel],
                stdout=subprocess.DEVNULL,
            )  # fmt: skip
            try:
                time.sleep(1.0)
                row = {
                    "repeat": r,
                    "variant": variant,
                    **send(channel, round(args.duration_s * 1e3)),
                }
            finally:
                try:
                    child.wait(15)
                except subprocess.TimeoutExpired:
                    child.kill()
            rows.append(row)
            print(
                f"[{r + 1}/{args.repeats}] {variant:9s} round trip p50 {row['round_trip_p50_us']:6.1f}"
                f" p99 {row['round_trip_p99_us']:6.1f} us (read p50 "
                f"{row['read_round_trip_p50_us']:6.1f}), missed {row['missed']}",
                flush=True,
            )
    if args.out is not None:
        from hil.rt.settings import machine_info

        args.out.parent.mkdir(parents=True, exist_ok=True)
        doc = {"when": datetime.now(UTC).isoformat(timespec="seconds"), "machine": machine_info()}
        args.out.write_text(json.dumps({**doc, "runs": rows}, indent=2) + "\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
