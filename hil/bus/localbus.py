"""``hil_local``: a fast host-local python-can bus over AF_UNIX datagram sockets.

Every bus instance binds its own datagram socket in a per-channel directory::

    /tmp/hil-can-<uid>/<channel>/<pid>-<random>      (directories mode 0700; HIL_LOCAL_DIR)

and a frame sent by one node is one datagram to every other socket in that directory, so the
channel behaves like a CAN bus: everybody else hears every frame, a node does not hear its own
frames unless ``receive_own_messages=True``, and two channels never hear each other. AF_UNIX
sockets live in the local file system: the bus is **not reachable from other hosts by
construction** (unlike ``udp_multicast``, which any host on the LAN can join), and the 0700
directory keeps other local users out. Use it by configuration::

    can.Bus(interface="hil_local", channel="run-42")      # or CAN_INTERFACE=hil_local

Channel names: plain ones (``A-Z a-z 0-9 . _ -``, at most 48, starting with a letter or digit)
are the directory name; any other (long, slashes, spaces) is hashed, so every name fits the
108-byte ``sun_path``. Empty names and control characters are refused.

Semantics:

* Sends never block on a slow or dead peer: ``MSG_DONTWAIT``; a peer whose queue is full loses
  that frame (``stats()["dropped_full"]``). A positive ``send(msg, timeout)`` waits up to
  ``timeout`` seconds for room instead (python-can's meaning of the send timeout; the wait is
  in the kernel, on a socket connected to that peer), then drops and raises
  :class:`can.CanOperationError`; ``timeout=None`` (the default) never waits, on purpose, where
  python-can's ``BusABC`` says it blocks: a loop must not stall on another node.
* The receive queue of an AF_UNIX datagram socket holds ``net.unix.max_dgram_qlen`` + 1
  datagrams (11 with Linux's default of 10), whatever their size: a receiver that stops reading
  for longer than 11 frames loses the newest ones (counted at the senders). udp_multicast holds
  ~256 small frames here (its receive buffer), and loses them silently.
* A peer that died (its socket file is stale: ``ECONNREFUSED``) is dropped and its file removed;
  one that shut down (``ENOENT``) is dropped. Channel directories whose every node died are
  removed by the next bus that starts (:func:`sweep_stale_channels`).
* Peers: the directory is listed at start (after binding); the newcomer then writes a new
  random token into the channel's 8-byte shared file ``.joins`` and sends an empty "join"
  datagram to everybody. Once a frame is out, ``send`` compares the token with the one it saw
  last (a memory read) and, when it changed, lists the directory again and sends the same frame
  to the newcomers, so a node that joins late hears every frame sent after it joined; any
  unknown sender seen by ``recv`` is added too, and every 64th send looks at the directory's
  mtime at most every ``rescan_interval_s`` (a safety net). The check comes after the send, not
  before it, because the token's page, read after a sleep, costs ~4 us that the frame would wait.
* ``recv`` waits in ``select`` (microsecond timeout resolution, unlike ``poll`` and socket
  timeouts, which round up to whole milliseconds) and never spins; ``recv(0)`` only reads.
  Receive filters are matched on the datagram's header before a ``can.Message`` is built
  (``_apply_filters``), with ``BusABC``'s semantics; ``recv`` skips BusABC's generic wrapper.
* ``fileno()`` is the socket (``can.Notifier`` can wait on it); ``state`` is always ACTIVE;
  ``bitrate`` is accepted and reported as nominal (the bus is not rate limited). One bus object
  is meant for one thread, like most python-can buses (``can.ThreadSafeBus`` wraps it).

Wire format of one datagram: the header ``<BBBxId`` (16 bytes: version 1, flags, DLC, pad,
arbitration id, the sender's ``time.time()`` as float seconds) then the data bytes. Flags: 0x01
extended id, 0x02 remote, 0x04 error frame, 0x08 FD, 0x10 bit-rate switch, 0x20 error state
indicator, 0x80 control (join, no frame). A malformed datagram (other version, wrong length, bad
DLC or id, unknown flag) is counted (``stats()["dropped_malformed"]``) and dropped, never raised.

Time stamps: ``Message.timestamp`` is the sender's ``time.time()`` from the header (epoch
seconds, like every python-can interface; one clock on one host). The kernel does stamp AF_UNIX
datagrams here (``SO_TIMESTAMPNS`` works, checked with a socket pair), but it takes the stamp
while *queueing* the datagram, inside the sender's ``sendto``: measured 4-13 us (p50 6) after
the sender's stamp, and unchanged when the receiver reads 50 ms later. So it is the same instant
(when the frame went on the bus), and it costs ~2-3 us more per received frame (ancillary data
parsing); ``kernel_timestamps=True`` asks for it anyway. ``timestamp_source`` says which.

Costs (``python -m hil.bus.localbus``, 8-byte frames, one peer, hot loop, on the 2-vCPU VM where a
bare ``sendto`` costs ~3.5-5 us; ranges over 6 runs): ``send`` 5.4-8.1 us per frame (bare
sendto 3.4-5.3), ``recv`` of a waiting frame 5.4-8.7 us (bare recvfrom 2.3-3.5; with kernel
stamps +1.5-3.5 us). In a real
1 kHz ping-pong each process sleeps between frames and its caches go cold: then the same Python
costs 5-10x more (measured in the echo of a ping-pong: ``struct.unpack_from`` 5.6 us vs 0.5 hot,
building the ``can.Message`` 9 us vs 1.1), which is why the floor round trip over this bus is
~30-45 us above bare AF_UNIX sockets (p50 89-92 us against 44-62 us to the answer's receive
stamp, 131-132 against 74-103 until the sender had read it, benchmarks/bench_bus.py on
2026-12-15; udp_multicast 182-183 / 273-281 us) although the hot overhead is a few microseconds
per frame. So ``recv_frame`` and ``send_frame`` (the nodes' and the floor's frame API) keep the
path from wake-up to frame, and from frame to ``sendto``, as short as Python allows: one
function each, no ``Message``, the bookkeeping after the frame is out (since 2026-12-21: p50
49-71 us against 40-55 us for bare AF_UNIX, three bench_bus.py runs; ~10 us off the median in
an interleaved A/B against the code before). The two
ends of a ping-pong run one after the other on one vCPU (pinning them to two CPUs is slower
here: cross-CPU wake-ups cost more), so every microsecond of either side is on the path.
"""

from __future__ import annotations

import contextlib
import hashlib
import mmap
import os
import re
import secrets
import select
import socket
import stat
import struct
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
from can import BusABC, CanProtocol, Message
from can.typechecking import AutoDetectedConfig

VERSION = 1
HEADER = struct.Struct("<BBBxId")  # version, flags, dlc, pad, arbitration id, sender time.time()
HEADER_SIZE = HEADER.size
MAX_DATAGRAM = HEADER_SIZE + 64

F_EXTENDED = 0x01
F_REMOTE = 0x02
F_ERROR = 0x04
F_FD = 0x08
F_BRS = 0x10
F_ESI = 0x20
F_CONTROL = 0x80
_KNOWN_FLAGS = F_EXTENDED | F_REMOTE | F_ERROR | F_FD | F_BRS | F_ESI | F_CONTROL

CTRL_JOIN = 1
JOINS_FILE = ".joins"


def _flag_table() -> tuple[tuple[bool, bool, bool, bool, bool, bool, int] | None, ...]:
    """Per flags byte: (extended, remote, error, fd, brs, esi, largest id), None if not a frame."""
    table: list[tuple[bool, bool, bool, bool, bool, bool, int] | None] = []
    for fl in range(256):
        remote, fd = bool(fl & F_REMOTE), bool(fl & F_FD)
        if (
            fl & ~_KNOWN_FLAGS
            or fl & F_CONTROL
            or (remote and fd)
            or (fl & (F_BRS | F_ESI) and not fd)
        ):
            table.append(None)
            continue
        ext = bool(fl & F_EXTENDED)
        table.append(
            (
                ext,
                remote,
                bool(fl & F_ERROR),
                fd,
                bool(fl & F_BRS),
                bool(fl & F_ESI),
                0x1FFFFFFF if ext else 0x7FF,
            )
        )
    return tuple(table)


_FLAGS = _flag_table()

# recv_frame's common case, keyed by a datagram's first 4 bytes (version, flags, dlc, pad): a
# classic data frame's (datagram size, largest id, extended); the id and stamp follow at byte 4
_CLASSIC: dict[bytes, tuple[int, int, bool]] = {
    bytes((VERSION, fl, dlc, 0)): (HEADER_SIZE + dlc, 0x1FFFFFFF if fl else 0x7FF, bool(fl))
    for fl in (0, F_EXTENDED)
    for dlc in range(9)
}
_ARB_TS = struct.Struct("<Id")
_select = select.select
_NONE: list[int] = []

FD_LENGTHS = frozenset((*range(9), 12, 16, 20, 24, 32, 48, 64))
DEFAULT_CHANNEL = "default"
SUN_PATH_MAX = 107  # bytes of sun_path without the terminating NUL (Linux: 108)

# SO_TIMESTAMPNS: Python 3.11's socket module lacks the constant; 35 on Linux (asm-generic, x86,
# arm). Other platforms: no kernel stamp, the sender's stamp is used.
SO_TIMESTAMPNS: int | None = getattr(
    socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux") else None
)
_TIMESPEC = struct.Struct("@ll")

# a plain int: the socket module's MsgFlag members are enum objects, and arithmetic on one
# costs ~1.3 us in Python 3.11
MSG_DONTWAIT = int(socket.MSG_DONTWAIT)

_SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,47}")
_SOCKET_NAME = re.compile(r"\d+-[0-9a-f]{8}")


def base_dir() -> Path:
    """The directory of all channels of this user: ``HIL_LOCAL_DIR`` or /tmp/hil-can-<uid>."""
    env = os.environ.get("HIL_LOCAL_DIR")
    return Path(env) if env else Path("/tmp") / f"hil-can-{os.getuid()}"


def channel_dirname(channel: str) -> str:
    """The directory name of a channel: the name itself if short and plain, else a hash.

    Plain names start with a letter or digit and use ``A-Z a-z 0-9 . _ -``, at most 48 of them.
    Others get ``<prefix>~<sha256>``; ``~`` is not a plain character, so the two kinds of names
    can never collide.
    """
    if _SAFE_NAME.fullmatch(channel):
        return channel
    digest = hashlib.sha256(channel.encode("utf-8", "surrogatepass")).hexdigest()[:24]
    prefix = re.sub(r"[^A-Za-z0-9._-]", "_", channel)[:16]
    return f"{prefix}~{digest}"


def _channel_name(channel: Any) -> str:
    if channel is None:
        return DEFAULT_CHANNEL
    if isinstance(channel, bool) or not isinstance(channel, str | int):
        raise can.CanInitializationError(
            f"hil_local channel must be a string (or an int), got {type(channel).__name__}; "
            "pass channel='<name>', e.g. channel='run-42'"
        )
    name = str(channel)
    if not name.strip() or any(ord(c) < 32 or ord(c) == 127 for c in name):
        raise can.CanInitializationError(
            f"hil_local channel name {name!r} is unusable (empty or control characters); "
            "use letters, digits, '.', '_' and '-', e.g. channel='run-42'"
        )
    return name


def _ensure_private_dir(path: Path, what: str) -> None:
    """Create ``path`` with mode 0700 or check that the existing one is ours and private."""
    try:
        with contextlib.suppress(FileExistsError):  # a file or symlink: refused below
            path.mkdir(mode=0o700, parents=False)
        st = path.lstat()
    except FileNotFoundError as exc:
        raise can.CanInitializationError(
            f"cannot create the hil_local {what} {path}: its parent does not exist; "
            "set HIL_LOCAL_DIR or socket_dir= to an existing writable directory"
        ) from exc
    except OSError as exc:
        raise can.CanInitializationError(
            f"cannot create the hil_local {what} {path}: {exc}; "
            "set HIL_LOCAL_DIR or socket_dir= to a writable directory of yours"
        ) from exc
    if not stat.S_ISDIR(st.st_mode):
        raise can.CanInitializationError(
            f"hil_local {what} {path} exists but is not a directory (a symlink or file?); "
            "remove it or set HIL_LOCAL_DIR / socket_dir= elsewhere"
        )
    if st.st_uid != os.getuid():
        raise can.CanInitializationError(
            f"hil_local {what} {path} belongs to uid {st.st_uid}, not to you ({os.getuid()}); "
            "someone else created it: remove it or set HIL_LOCAL_DIR / socket_dir= elsewhere"
        )
    if st.st_mode & 0o077:
        try:
            path.chmod(0o700)
        except OSError as exc:
            raise can.CanInitializationError(
                f"hil_local {what} {path} is accessible to others (mode "
                f"{stat.S_IMODE(st.st_mode):o}) and cannot be made private: {exc}"
            ) from exc


def kernel_timestamps_work() -> bool:
    """True where the kernel stamps AF_UNIX datagrams (SO_TIMESTAMPNS); probed on a socket pair."""
    if SO_TIMESTAMPNS is None or not hasattr(socket, "CMSG_SPACE"):
        return False
    try:
        a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    except OSError:
        return False
    with a, b:
        try:
            b.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            before = time.time()
            a.send(b"probe")
            _, anc, _, _ = b.recvmsg(16, socket.CMSG_SPACE(_TIMESPEC.size), MSG_DONTWAIT)
        except OSError:
            return False
        for level, kind, data in anc:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= 16:
                sec, nsec = _TIMESPEC.unpack_from(data)
                return abs(sec + nsec * 1e-9 - before) < 5.0
    return False


def max_dgram_qlen() -> int | None:
    """Linux's limit of queued datagrams per AF_UNIX socket (the queue holds one more)."""
    try:
        return int(Path("/proc/sys/net/unix/max_dgram_qlen").read_text())
    except (OSError, ValueError):
        return None


def _is_stale(path: str) -> bool:
    """True if nobody listens on the socket file ``path`` (its process died)."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as probe:
        try:
            probe.connect(path)
        except ConnectionRefusedError:
            return True
        except OSError:
            return False
    return False


def sweep_stale_channels(root: Path, keep: Path | None = None, min_age_s: float = 10.0) -> int:
    """Remove channel directories whose every node died without shutting down; how many.

    Killed runs leave their socket files behind. Directories changed in the last ``min_age_s``
    are left alone (a node may be joining); at most 64 directories are looked at per call.
    """
    removed = 0
    now = time.time()
    try:
        entries = list(os.scandir(root))[:64]
    except OSError:
        return 0
    for entry in entries:
        try:
            if not entry.is_dir(follow_symlinks=False) or Path(entry.path) == keep:
                continue
            if now - entry.stat(follow_symlinks=False).st_mtime < min_age_s:
                continue
            names = os.listdir(entry.path)
            sockets = [n for n in names if _SOCKET_NAME.fullmatch(n)]
            if not all(_is_stale(os.path.join(entry.path, n)) for n in sockets):
                continue
            for n in names:
                if n == JOINS_FILE or n in sockets:
                    os.unlink(os.path.join(entry.path, n))
            os.rmdir(entry.path)
            removed += 1
        except OSError:
            continue  # someone else is using or removing it
    return removed


class LocalBus(BusABC):
    """A CAN channel shared by the processes of one host through AF_UNIX datagram sockets.

    :param channel: the channel name; nodes on the same name hear each other, nobody else.
    :param receive_own_messages: also deliver this node's own frames to itself (``is_rx=False``).
    :param bitrate: nominal bit rate, reported only (the bus is virtual and not rate limited).
    :param fd: accept and send CAN FD frames (up to 64 bytes); classic CAN otherwise.
    :param socket_dir: directory of the channel directories (default :func:`base_dir`).
    :param rescan_interval_s: how often ``send`` also looks at the directory's mtime (a safety
        net behind the join token).
    :param kernel_timestamps: stamp received frames with the kernel's SO_TIMESTAMPNS instead of
        the sender's ``time.time()`` (see the module docstring: same instant, more CPU).
    :param can_filters: python-can receive filters; applied to the header of each datagram
        before a ``can.Message`` is built (``_apply_filters``), same semantics as ``BusABC``.
    """

    def __init__(
        self,
        channel: Any = DEFAULT_CHANNEL,
        receive_own_messages: bool = False,
        bitrate: int | None = None,
        fd: bool = False,
        socket_dir: str | os.PathLike[str] | None = None,
        rescan_interval_s: float = 0.1,
        kernel_timestamps: bool = False,
        can_filters: can.typechecking.CanFilters | None = None,
        **kwargs: Any,
    ) -> None:
        name = _channel_name(channel)
        self.channel = name
        self.receive_own_messages = bool(receive_own_messages)
        self.bitrate = int(bitrate) if bitrate else None
        self._can_protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20
        self._fd = bool(fd)
        self.rescan_interval_s = float(rescan_interval_s)
        root = Path(socket_dir) if socket_dir is not None else base_dir()
        self.directory = root / channel_dirname(name)
        self._sock: socket.socket | None = None
        self.path = ""
        # counters (stats())
        self.frames_sent = 0
        self.frames_received = 0
        self.dropped_full = 0  # deliveries lost: a peer's queue was full
        self.dropped_malformed = 0  # datagrams received that were not a valid frame
        self.dropped_fd = 0  # FD frames received on a classic bus
        self.peers_lost = 0  # peers dropped: socket gone (shut down) or stale (died)
        self.stale_removed = 0  # stale socket files of dead processes removed
        self.send_errors = 0  # other per-peer send failures (peer dropped)

        if len(os.fsencode(self.directory)) + 18 > SUN_PATH_MAX:
            raise can.CanInitializationError(
                f"hil_local socket paths under {self.directory} would exceed the {SUN_PATH_MAX}-byte "
                "AF_UNIX limit; set HIL_LOCAL_DIR or socket_dir= to a shorter directory"
            )
        _ensure_private_dir(root, "socket directory")
        self._bind()
        sweep_stale_channels(root, keep=self.directory)
        assert self._sock is not None
        sock = self._sock
        self.timestamp_source: str = "sender time.time()"
        self._anc_size: int = 0
        if kernel_timestamps and kernel_timestamps_work() and SO_TIMESTAMPNS is not None:
            try:
                sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
                self._anc_size = socket.CMSG_SPACE(_TIMESPEC.size)
                self.timestamp_source = "kernel SO_TIMESTAMPNS"
            except OSError:
                pass
        self._fileno: int = sock.fileno()
        self._rlist: list[int] = [self._fileno]
        self._sendto: Callable[..., int] = sock.sendto
        self._recvfrom: Callable[..., tuple[bytes, Any]] = sock.recvfrom
        self._recvmsg: Callable[..., tuple[bytes, list[Any], int, Any]] = sock.recvmsg
        self._fast_filters: tuple[tuple[int, int, int], ...] | None = None
        self._peers: list[str] = []
        self._peer_set: set[str] = set()
        self._waiters: dict[str, socket.socket] = {}  # connected sockets to wait for room
        self._dir_str: str = str(self.directory)
        self._dir_mtime_ns: int = -1
        self._next_scan: float = 0.0
        self._joins: mmap.mmap | bytes = b""  # b"": no token (b""[:8] never changes)
        self._joins_seen: bytes = b""
        self._closed: bool = False
        # recv_frame's common case applies: sender stamps (no ancillary data), not shut down
        self._lean_rx: bool = not self._anc_size
        self.channel_info = f"hil_local channel {name!r} ({self.directory})" + (
            f", nominal {self.bitrate} bit/s" if self.bitrate else ""
        )
        try:
            joins = self._open_joins()
            if joins is not None:
                joins[:8] = secrets.token_bytes(8)  # tell the others: list the directory
                self._joins = joins
            self._rescan()
            join = HEADER.pack(VERSION, F_CONTROL, 0, CTRL_JOIN, time.time())
            self._announce(join)
        except BaseException:
            self._close_socket()
            raise
        super().__init__(channel=name, can_filters=can_filters, **kwargs)

    # ------------------------------------------------------------------ setup and teardown
    def _bind(self) -> None:
        for attempt in range(5):
            _ensure_private_dir(self.directory, "channel directory")
            path = self.directory / f"{os.getpid()}-{secrets.token_hex(4)}"
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            try:
                sock.bind(str(path))
            except FileNotFoundError:
                sock.close()  # the directory was removed by a node shutting down: again
                if attempt == 4:
                    raise can.CanInitializationError(
                        f"hil_local channel directory {self.directory} keeps disappearing"
                    ) from None
                continue
            except OSError as exc:
                sock.close()
                raise can.CanInitializationError(
                    f"cannot bind the hil_local socket {path}: {exc}; "
                    "set HIL_LOCAL_DIR or socket_dir= to a writable directory of yours"
                ) from exc
            self._sock = sock
            self.path = str(path)
            return

    def _open_joins(self) -> mmap.mmap | None:
        """The channel's join token, shared memory of 8 bytes (``.joins``); None if unusable.

        A node writes a new random token once it is bound; after each send the sender compares
        the token with the one it saw at its last listing (~0.15 us hot, ~4 us after a sleep)
        and lists the directory when it changed (:meth:`_after_send`), so a node that joins late
        hears every frame sent after it joined.
        """
        path = self.directory / JOINS_FILE
        flags = os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
        try:
            fd = os.open(path, flags, 0o600)
        except OSError:
            return None
        try:
            if os.fstat(fd).st_size < 8:
                os.ftruncate(fd, 8)
            return mmap.mmap(fd, 8)
        except (OSError, ValueError):
            return None
        finally:
            os.close(fd)

    def _close_socket(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
            self._sock = None
        with contextlib.suppress(OSError):
            os.unlink(self.path)
        for w in self._waiters.values():
            w.close()
        self._waiters.clear()
        if isinstance(self._joins, mmap.mmap):
            with contextlib.suppress(OSError, ValueError):
                self._joins.close()
        self._joins = b""
        # the last node of the channel removes it (best effort: a node joining meanwhile makes
        # rmdir fail, or re-creates the directory and its join token)
        with contextlib.suppress(OSError):
            if not any(_SOCKET_NAME.fullmatch(n) for n in os.listdir(self.directory)):
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(self.directory / JOINS_FILE)
                os.rmdir(self.directory)

    def shutdown(self) -> None:
        """Close and unlink this node's socket; remove the channel directory if it is empty."""
        if self._closed:
            return
        self._closed = True
        self._lean_rx = False
        super().shutdown()
        self._close_socket()

    def fileno(self) -> int:
        """The socket's file descriptor (readable when a datagram waits), for ``can.Notifier``."""
        return self._fileno if not self._closed else -1

    # ------------------------------------------------------------------ peers
    def _rescan(self) -> None:
        """List the channel directory: add new peers, forget those whose file is gone."""
        self._joins_seen = self._joins[:8]
        try:
            self._dir_mtime_ns = os.stat(self.directory).st_mtime_ns
            names = os.listdir(self.directory)
        except OSError:
            return
        base = self._dir_str
        found = {
            f"{base}/{n}" for n in names if _SOCKET_NAME.fullmatch(n) and f"{base}/{n}" != self.path
        }
        if found != self._peer_set:
            for gone in self._peer_set - found:
                self._forget(gone)
            self._peer_set = found
            self._peers = sorted(found)

    def _add_peer(self, addr: str) -> None:
        head, _, tail = addr.rpartition("/")
        if head != self._dir_str or not _SOCKET_NAME.fullmatch(tail) or addr == self.path:
            return  # not a node of this channel (e.g. a test writing raw datagrams)
        self._peer_set.add(addr)
        self._peers = sorted(self._peer_set)

    def _forget(self, addr: str) -> None:
        w = self._waiters.pop(addr, None)
        if w is not None:
            w.close()

    def _drop_peer(self, addr: str, stale: bool) -> None:
        self._peer_set.discard(addr)
        self._peers = sorted(self._peer_set)
        self._forget(addr)
        self.peers_lost += 1
        if stale:
            try:
                if stat.S_ISSOCK(os.lstat(addr).st_mode):
                    os.unlink(addr)
                    self.stale_removed += 1
            except OSError:
                pass

    @property
    def peers(self) -> list[str]:
        """Socket paths of the other nodes this node currently sends to."""
        return list(self._peers)

    # ------------------------------------------------------------------ send
    def send(self, msg: Message, timeout: float | None = None) -> None:
        """Deliver ``msg`` to every other node of the channel; never waits unless ``timeout > 0``.

        :raises can.CanOperationError: the bus is shut down, the frame is invalid, or (only with
            a positive ``timeout``) some peer's queue stayed full for ``timeout`` seconds.
        """
        if self._closed:
            raise can.CanOperationError("hil_local bus is shut down")
        if msg.is_remote_frame or msg.is_fd or msg.is_error_frame:
            datagram = self._pack_special(msg)
        else:  # the common classic data frame: few attribute reads, one struct.pack
            arb = msg.arbitration_id
            data = msg.data
            if msg.is_extended_id:
                if not 0 <= arb <= 0x1FFFFFFF:
                    raise can.CanOperationError(f"29-bit arbitration id 0x{arb:X} out of range")
                flags = F_EXTENDED
            else:
                if not 0 <= arb <= 0x7FF:
                    raise can.CanOperationError(f"11-bit arbitration id 0x{arb:X} out of range")
                flags = 0
            if len(data) > 8:
                raise can.CanOperationError(f"classic CAN frame with {len(data)} bytes (max 8)")
            datagram = HEADER.pack(VERSION, flags, len(data), arb, time.time()) + data
        self._send_datagram(datagram, timeout)

    def _send_datagram(self, datagram: bytes, timeout: float | None) -> None:
        """One frame's datagram to every peer (and to this bus if it receives its own), never blocking
        here; peers whose buffer is full are retried by :meth:`_full` within ``timeout``."""
        sendto = self._sendto
        full: list[str] | None = None
        for peer in self._peers:
            try:
                sendto(datagram, MSG_DONTWAIT, peer)
            except BlockingIOError:
                full = [*full, peer] if full else [peer]
            except OSError as exc:
                self._peer_failed(peer, exc)
        if self.receive_own_messages:
            try:
                sendto(datagram, MSG_DONTWAIT, self.path)
            except BlockingIOError:
                full = [*full, self.path] if full else [self.path]
        self.frames_sent += 1
        self._after_send(datagram)
        if full:
            self._full(datagram, full, timeout)

    def _after_send(self, datagram: bytes) -> None:
        """Once a frame is out: has a node joined? Then list the directory and send the frame
        to the newcomers too, so a node that joined before this frame hears it.

        After the send, not before it: read after a sleep, the join token's page costs ~4 us
        (against ~0.15 us hot), and before the send it delayed every frame by that much."""
        if self._joins[:8] != self._joins_seen:
            pass  # a node joined
        elif self.frames_sent & 63 or time.monotonic() < self._next_scan:
            return
        else:  # safety net behind the token: the directory's mtime, every 64th frame at most
            self._next_scan = time.monotonic() + self.rescan_interval_s
            try:
                if os.stat(self.directory).st_mtime_ns == self._dir_mtime_ns:
                    return
            except OSError:
                return
        before = frozenset(self._peer_set)
        self._rescan()
        for peer in self._peers:
            if peer not in before:
                try:
                    self._sendto(datagram, MSG_DONTWAIT, peer)
                except BlockingIOError:
                    self.dropped_full += 1
                except OSError as exc:
                    self._peer_failed(peer, exc)

    def _pack_special(self, msg: Message) -> bytes:
        """The datagram of a remote, error or CAN FD frame (checked)."""
        arb = msg.arbitration_id
        ext = bool(msg.is_extended_id)
        remote = bool(msg.is_remote_frame)
        fd = bool(msg.is_fd)
        data = b"" if remote else msg.data
        n = msg.dlc if remote else len(data)
        if not 0 <= arb <= (0x1FFFFFFF if ext else 0x7FF):
            raise can.CanOperationError(
                f"arbitration id 0x{arb:X} out of range for a {'29' if ext else '11'}-bit id"
            )
        if fd:
            if not self._fd:
                raise can.CanOperationError("CAN FD frame on a classic hil_local bus (fd=False)")
            if n not in FD_LENGTHS or remote:
                raise can.CanOperationError(f"invalid CAN FD frame (length {n}, remote {remote})")
        elif not 0 <= n <= 8:
            raise can.CanOperationError(f"classic CAN frame with {n} bytes (max 8)")
        flags = (
            ext
            | remote << 1
            | bool(msg.is_error_frame) << 2
            | fd << 3
            | (fd and bool(msg.bitrate_switch)) << 4
            | (fd and bool(msg.error_state_indicator)) << 5
        )
        return HEADER.pack(VERSION, flags, n, arb, time.time()) + data

    def _peer_failed(self, peer: str, exc: OSError) -> None:
        if isinstance(exc, ConnectionRefusedError):
            self._drop_peer(peer, stale=True)  # the file is there, nobody listens: it died
        elif isinstance(exc, FileNotFoundError):
            self._drop_peer(peer, stale=False)  # shut down and unlinked
        else:
            self.send_errors += 1
            self._drop_peer(peer, stale=False)

    def _full(self, datagram: bytes, full: list[str], timeout: float | None) -> None:
        """Peers whose queue was full: wait for room if ``timeout > 0``, else drop and count."""
        waited = timeout is not None and timeout > 0
        if waited:
            assert timeout is not None
            full = self._wait_and_resend(datagram, full, time.monotonic() + timeout)
        if full:
            self.dropped_full += len(full)
            if waited:
                raise can.CanOperationError(
                    f"hil_local: {len(full)} peer(s) kept a full queue for {timeout} s; "
                    "frame dropped for them"
                )

    def _announce(self, datagram: bytes) -> None:
        """A control datagram to every peer (the join); failures only update the peer list."""
        for peer in self._peers:
            try:
                self._sendto(datagram, MSG_DONTWAIT, peer)
            except BlockingIOError:
                pass  # it is busy, so it is alive: it learns about us from our frames
            except OSError as exc:
                self._peer_failed(peer, exc)

    def _wait_and_resend(self, datagram: bytes, full: list[str], deadline: float) -> list[str]:
        """Wait (in the kernel) for room in each full peer's queue, then send again."""
        left: list[str] = []
        for peer in full:
            while True:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    left.append(peer)
                    break
                w = self._waiters.get(peer)
                if w is None:
                    w = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                    try:
                        w.connect(peer)  # poll() on a connected socket sees the peer's queue
                    except OSError:
                        w.close()
                        break  # gone meanwhile; the next send finds out
                    self._waiters[peer] = w
                select.select([], [w], [], remaining)
                try:
                    self._sendto(datagram, MSG_DONTWAIT, peer)
                    break
                except BlockingIOError:
                    continue
                except OSError as exc:
                    self._peer_failed(peer, exc)
                    break
        return left

    # ------------------------------------------------------------------ receive
    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        """Keep the filters as (id, mask, kind) tuples, matched on the datagram's header.

        kind: 0 any id kind, 1 11-bit ids only, 2 29-bit ids only. Same rule as
        ``BusABC._matches_filters``: ``(can_id ^ id) & can_mask == 0``.
        """
        if not filters:
            self._fast_filters = None
            return
        compiled = []
        for f in filters:
            kind = 0 if "extended" not in f else (2 if f["extended"] else 1)
            compiled.append((int(f["can_id"]), int(f["can_mask"]), kind))
        self._fast_filters = tuple(compiled)

    def recv(self, timeout: float | None = None) -> Message | None:
        """A frame, or None after ``timeout`` seconds (None: wait for ever; 0: do not wait).

        Same contract as ``BusABC.recv``; the filters are applied below (``_apply_filters``),
        so the generic wrapper with its clock reads and filter loop is skipped. The common case
        (a classic data frame, no filters, sender stamps) is handled here in one function: in a
        loop that sleeps between frames every extra call is a cold cache miss or more.
        """
        if self._anc_size or self._fast_filters is not None or self._closed:
            return self._recv_internal(timeout)[0]
        start = 0.0
        if timeout is None:
            select.select(self._rlist, [], [])
        elif timeout > 0:
            start = time.monotonic()
            if not select.select(self._rlist, [], [], timeout)[0]:
                return None
        raw: bytes | None
        try:
            raw, addr = self._recvfrom(MAX_DATAGRAM + 1, MSG_DONTWAIT)
        except BlockingIOError:
            if timeout is not None and timeout <= 0:
                return None
            raw = None  # woken for nothing (another thread read it): the general path waits on
        except OSError as exc:
            raise can.CanOperationError(f"hil_local receive failed: {exc}") from exc
        if raw is not None and len(raw) >= HEADER_SIZE:
            version, fl, dlc, arb, ts = HEADER.unpack_from(raw)
            if (
                version == VERSION
                and fl <= F_EXTENDED
                and len(raw) - HEADER_SIZE == dlc <= 8
                and arb <= (0x1FFFFFFF if fl else 0x7FF)
            ):
                if addr not in self._peer_set and addr and isinstance(addr, str):
                    self._add_peer(addr)
                self.frames_received += 1
                return Message(
                    ts,
                    arb,
                    fl == F_EXTENDED,
                    False,
                    False,
                    self.channel,
                    dlc,
                    bytearray(raw[HEADER_SIZE:]),
                    False,
                    addr != self.path,
                    False,
                    False,
                )
        if raw is not None:  # anything else: the general decoder (counts, joins, remote/FD)
            if addr not in self._peer_set and addr and isinstance(addr, str):
                self._add_peer(addr)
            msg = self._decode(raw, None, addr)
            if msg is not None:
                self.frames_received += 1
                return msg
        if timeout is None:
            return self._recv_internal(None)[0]
        left = timeout - (time.monotonic() - start) if timeout > 0 else 0.0
        return self._recv_internal(max(left, 0.0))[0]

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        """One frame: wait in ``select`` (if ``timeout`` is not 0) then a non-blocking read.

        Waiting first saves a failed read (and its exception) in the common case of a loop
        that waits for a frame that has not come yet; ``timeout=0`` only reads.
        """
        while True:
            got = self._next_datagram(timeout)
            if got is None:
                return None, True
            raw, anc, addr, timeout = got
            msg = self._decode(raw, anc, addr)
            if msg is not None:
                self.frames_received += 1
                return msg, True

    def _next_datagram(self, timeout: float | None) -> tuple[bytes, Any, Any, float | None] | None:
        """The next datagram (raw, ancillary data, sender, the timeout left), or None."""
        if self._closed:
            raise can.CanOperationError("hil_local bus is shut down")
        rlist = self._rlist
        wait = timeout
        deadline = time.monotonic() + timeout if timeout is not None and timeout > 0 else None
        while True:
            if wait is None:
                select.select(rlist, [], [])
            elif wait > 0 and not select.select(rlist, [], [], wait)[0]:
                return None
            try:
                if self._anc_size:
                    raw, anc, _, addr = self._recvmsg(
                        MAX_DATAGRAM + 1, self._anc_size, MSG_DONTWAIT
                    )
                else:
                    raw, addr = self._recvfrom(MAX_DATAGRAM + 1, MSG_DONTWAIT)
                    anc = None
            except BlockingIOError:
                if wait is not None and wait <= 0:
                    return None
            except OSError as exc:
                raise can.CanOperationError(f"hil_local receive failed: {exc}") from exc
            else:
                if addr not in self._peer_set and addr and isinstance(addr, str):
                    self._add_peer(addr)
                if deadline is not None:
                    wait = max(deadline - time.monotonic(), 0.0)
                return raw, anc, addr, wait
            if deadline is not None:
                wait = max(deadline - time.monotonic(), 0.0)

    # ------------------------------------------------------------------ frame API (no Message)
    def send_frame(self, arbitration_id: int, data: bytes, is_extended_id: bool = False) -> None:
        """Send a classic data frame without a python-can ``Message`` (the I/O layer's hot
        path: building a Message costs microseconds on a cold cache). Same semantics and
        errors as :meth:`send`."""
        if self._closed:
            raise can.CanOperationError("hil_local bus is shut down")
        if is_extended_id:
            if not 0 <= arbitration_id <= 0x1FFFFFFF:
                raise can.CanOperationError(
                    f"29-bit arbitration id 0x{arbitration_id:X} out of range"
                )
            flags = F_EXTENDED
        else:
            if not 0 <= arbitration_id <= 0x7FF:
                raise can.CanOperationError(
                    f"11-bit arbitration id 0x{arbitration_id:X} out of range"
                )
            flags = 0
        if len(data) > 8:
            raise can.CanOperationError(f"classic CAN frame with {len(data)} bytes (max 8)")
        datagram = HEADER.pack(VERSION, flags, len(data), arbitration_id, time.time()) + data
        self._send_datagram(datagram, None)

    def recv_frame(self, timeout: float | None) -> tuple[int, bytes, bool, float] | Message | None:
        """The next frame without building a ``Message`` for the common case: a classic data
        frame comes as (arbitration_id, data, is_extended_id, timestamp); a remote, error or FD
        frame as a ``Message``; None on timeout. Filters apply as in :meth:`recv`.

        The common case (a wait or a poll, then a classic data frame from a known peer) runs as
        few Python steps after the wake-up as it can. After a 0.8 ms sleep on the 2-vCPU
        reference VM (one variant per process, 3000 calls, 2026-12-21) returning a frame that
        was already waiting took p50 35.7-36.8 us through the general path below, 32.1-32.2
        through this one, 24-25 with bare ``select`` + ``recvfrom`` calls."""
        if self._lean_rx and timeout is not None and timeout >= 0:
            start = time.monotonic()  # before the wait: off the path from wake-up to frame
            if timeout and not _select(self._rlist, _NONE, _NONE, timeout)[0]:
                return None
            try:
                raw, addr = self._recvfrom(MAX_DATAGRAM + 1, MSG_DONTWAIT)
            except BlockingIOError:
                if not timeout:
                    return None  # a poll of an empty queue
                raw = b""  # woken for nothing: the general path waits on
            except OSError as exc:
                raise can.CanOperationError(f"hil_local receive failed: {exc}") from exc
            kind = _CLASSIC.get(raw[:4])  # (datagram size, largest id, extended) or None
            if kind is not None and len(raw) == kind[0] and addr in self._peer_set:
                arb, ts = _ARB_TS.unpack_from(raw, 4)
                if arb <= kind[1]:
                    filters = self._fast_filters
                    if filters is None:
                        self.frames_received += 1
                        return arb, raw[HEADER_SIZE:], kind[2], ts
                    ext = kind[2]
                    for can_id, mask, fkind in filters:
                        if (can_id ^ arb) & mask == 0 and (not fkind or fkind == 1 + ext):
                            self.frames_received += 1
                            return arb, raw[HEADER_SIZE:], ext, ts
                    raw = b""  # filtered out
            if raw:  # anything else (a new peer, the rare kinds, the malformed): in full
                if addr not in self._peer_set and addr and isinstance(addr, str):
                    self._add_peer(addr)
                frame = self._frame_of(raw, None, addr)
                if frame is not None:
                    return frame
            timeout = max(timeout - (time.monotonic() - start), 0.0)
        while True:
            dgram = self._next_datagram(timeout)
            if dgram is None:
                return None
            raw, anc, addr, timeout = dgram
            frame = self._frame_of(raw, anc, addr)
            if frame is not None:
                return frame

    def _frame_of(
        self, raw: bytes, anc: list[Any] | None, addr: Any
    ) -> tuple[int, bytes, bool, float] | Message | None:
        """What :meth:`recv_frame` returns for one datagram; None: nothing for the caller (a
        control datagram, a malformed one (counted), one the filters reject)."""
        size = len(raw)
        if HEADER_SIZE <= size <= HEADER_SIZE + 8 and not anc:
            version, fl, dlc, arb, ts = HEADER.unpack_from(raw)
            if (
                version == VERSION
                and fl <= F_EXTENDED
                and size - HEADER_SIZE == dlc
                and arb <= (0x1FFFFFFF if fl else 0x7FF)
            ):
                ext = fl == F_EXTENDED
                filters = self._fast_filters
                if filters is not None:
                    for can_id, mask, kind in filters:
                        if (can_id ^ arb) & mask == 0 and (not kind or kind == 1 + ext):
                            break
                    else:
                        return None
                self.frames_received += 1
                return arb, raw[HEADER_SIZE:], ext, ts
        msg = self._decode(raw, anc, addr)  # the rare kinds, the kernel stamps, the malformed
        if msg is None:
            return None
        self.frames_received += 1
        if not (msg.is_remote_frame or msg.is_error_frame or msg.is_fd):
            return msg.arbitration_id, bytes(msg.data), msg.is_extended_id, msg.timestamp
        return msg

    def _decode(self, raw: bytes, anc: list[Any] | None, addr: Any) -> Message | None:
        """The message in a datagram; None (counted) for a control, malformed or filtered one."""
        size = len(raw)
        if not HEADER_SIZE <= size <= MAX_DATAGRAM:
            self.dropped_malformed += 1
            return None
        version, fl, dlc, arb, ts = HEADER.unpack_from(raw)
        n = size - HEADER_SIZE
        if version != VERSION:
            self.dropped_malformed += 1
            return None
        if fl <= F_EXTENDED:  # the common classic data frame
            if n != dlc or dlc > 8 or arb > (0x1FFFFFFF if fl else 0x7FF):
                self.dropped_malformed += 1
                return None
            ext = fl == F_EXTENDED
            remote = error = fd = brs = esi = False
        else:
            info = _FLAGS[fl]
            if info is None:
                if fl != F_CONTROL or n or dlc:
                    self.dropped_malformed += 1
                return None  # a join: its sender was added as a peer by the caller
            ext, remote, error, fd, brs, esi, id_max = info
            if arb > id_max or (
                (n or dlc > 8)
                if remote
                else (n != dlc or (dlc > 8 and (not fd or n not in FD_LENGTHS)))
            ):
                self.dropped_malformed += 1
                return None
            if fd and not self._fd:
                self.dropped_fd += 1
                return None
        filters = self._fast_filters
        if filters is not None:
            for can_id, mask, kind in filters:
                if (can_id ^ arb) & mask == 0 and (not kind or kind == 1 + ext):
                    break
            else:
                return None
        if anc:
            try:
                sec, nsec = _TIMESPEC.unpack_from(anc[0][2])
                ts = sec + nsec * 1e-9
            except (struct.error, IndexError):
                pass  # keep the sender's stamp
        # positional: Message(timestamp, arbitration_id, is_extended_id, is_remote_frame,
        # is_error_frame, channel, dlc, data, is_fd, is_rx, bitrate_switch, error_state_indicator)
        return Message(
            ts,
            arb,
            ext,
            remote,
            error,
            self.channel,
            dlc,
            bytearray(raw[HEADER_SIZE:]),
            fd,
            addr != self.path,
            brs,
            esi,
        )

    # ------------------------------------------------------------------ introspection
    def stats(self) -> dict[str, Any]:
        """Counters and conditions of this node."""
        return {
            "channel": self.channel,
            "path": self.path,
            "peers": len(self._peers),
            "frames_sent": self.frames_sent,
            "frames_received": self.frames_received,
            "dropped_full": self.dropped_full,
            "dropped_malformed": self.dropped_malformed,
            "dropped_fd": self.dropped_fd,
            "peers_lost": self.peers_lost,
            "stale_removed": self.stale_removed,
            "send_errors": self.send_errors,
            "timestamp_source": self.timestamp_source,
            "max_dgram_qlen": max_dgram_qlen(),
        }

    @staticmethod
    def _detect_available_configs() -> list[AutoDetectedConfig]:
        """Channels with plain names that have nodes now, plus one unused channel."""
        configs: list[AutoDetectedConfig] = []
        root = base_dir()
        with contextlib.suppress(OSError):
            for entry in os.scandir(root):
                if entry.is_dir(follow_symlinks=False) and _SAFE_NAME.fullmatch(entry.name):
                    configs.append({"interface": "hil_local", "channel": entry.name})
        configs.append({"interface": "hil_local", "channel": f"hil-{secrets.token_hex(4)}"})
        return configs


def _bench(frames: int = 20000, repeats: int = 7) -> dict[str, float]:
    """Per-frame cost (us, best of ``repeats``) of send and recv, hot, in one process.

    ``python -m hil.bus.localbus``. Frames of 8 bytes, one peer; the raw figures are the bare
    syscalls on the same sockets, so the difference is this module's Python.
    """
    channel = f"bench-{os.getpid()}-{secrets.token_hex(3)}"
    tx = LocalBus(channel)
    rx = LocalBus(channel)
    rx_ts = LocalBus(f"{channel}-ts", kernel_timestamps=True)
    tx_ts = LocalBus(f"{channel}-ts")
    msg = Message(arbitration_id=0x123, data=bytes(range(8)), is_extended_id=False)
    datagram = HEADER.pack(VERSION, 0, 8, 0x123, time.time()) + bytes(8)
    assert rx._sock is not None
    raw_recvfrom = rx._sock.recvfrom
    raw_sendto = tx._sendto
    batch = 10  # the receive queue holds 11

    def timed(setup: Callable[[], object], measured: Callable[[], object]) -> float:
        best = float("inf")
        for _ in range(repeats):
            total = 0
            for _ in range(frames // batch):
                for _ in range(batch):
                    setup()
                t0 = time.perf_counter_ns()
                for _ in range(batch):
                    measured()
                total += time.perf_counter_ns() - t0
            best = min(best, total / (frames // batch * batch) / 1e3)
        return best

    def send_then_drain() -> float:
        best = float("inf")
        for _ in range(repeats):
            total = 0
            for _ in range(frames // batch):
                t0 = time.perf_counter_ns()
                for _ in range(batch):
                    tx.send(msg)
                total += time.perf_counter_ns() - t0
                for _ in range(batch):
                    rx.recv(0)
            best = min(best, total / (frames // batch * batch) / 1e3)
        return best

    def raw_send_then_drain() -> float:
        best = float("inf")
        for _ in range(repeats):
            total = 0
            for _ in range(frames // batch):
                t0 = time.perf_counter_ns()
                for _ in range(batch):
                    raw_sendto(datagram, MSG_DONTWAIT, rx.path)
                total += time.perf_counter_ns() - t0
                for _ in range(batch):
                    raw_recvfrom(128, MSG_DONTWAIT)
            best = min(best, total / (frames // batch * batch) / 1e3)
        return best

    try:
        out = {
            "send_us": send_then_drain(),
            "raw_sendto_us": raw_send_then_drain(),
            "recv_us": timed(lambda: tx.send(msg), lambda: rx.recv(0)),
            "recv_kernel_ts_us": timed(lambda: tx_ts.send(msg), lambda: rx_ts.recv(0)),
            "raw_recvfrom_us": timed(lambda: tx.send(msg), lambda: raw_recvfrom(128, MSG_DONTWAIT)),
        }
    finally:
        for bus in (tx, rx, rx_ts, tx_ts):
            bus.shutdown()
    return out


if __name__ == "__main__":
    for name, value in _bench().items():
        print(f"{name:<20}{value:6.2f} us/frame")
