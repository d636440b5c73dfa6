"""One codec between CAN frames and SI values, compiled from a DBC plus a device profile.

The DBC (read with cantools) is the only description of the frames: IDs, lengths, signal
positions, byte orders, scales, offsets, ranges, units and the E2E Data IDs (message attribute
``E2E_DataID``). The profile (a small TOML file next to the DBC) only says which message carries
which *logical* field of the controller's I/O (``position_m``, ``u1_v``, ``u2_v``, ...) and which
signals are the E2E CRC, alive counter and sample counter. A rig with other IDs, scales and byte
orders is served by a new DBC plus profile; no code changes.

Signal layouts are compiled once per :class:`Codec` into flat numpy tables (shift, length, mask,
signedness, byte order, scale, offset, limits, SI factor, value maps, CRC byte and Data ID, alive
and sample counter positions). Two numba kernels, :func:`_encode_kernel` and
:func:`_decode_kernel`, pack and unpack one message through those tables: a frame is at most
eight bytes, so it is held as one signed 64-bit little-endian word (Intel signals) plus its
byte-reversed twin (Motorola signals), and the E2E profile 1 CRC is :mod:`hil.wire.e2e`'s kernel run
over that word. There is no second Python copy of the packing or the CRC: with
``NUMBA_DISABLE_JIT=1`` the same kernels run as plain Python (slowly), and a test checks that both
give the same bytes. Tests also check the bytes against cantools' own encoder.

The kernels compile (or load from numba's cache) when a :class:`Codec` is built: see
:meth:`Codec.warm_up`. Nothing compiles inside a sample loop.

Entry points: :meth:`Codec.encode` (every message of a logical group that carries any of the
given fields), :meth:`Codec.encode_message` (exactly one named message, from a mapping),
:meth:`Codec.message_encoder` (one message from values in its field order: the hot loop's path),
:meth:`Codec.decode` (to a :class:`DecodedPart` with a dict) and :meth:`Codec.decode_values`
(the same with a list in field order).

Pure: no bus, no clock. A frame is a :class:`Frame` (id, data); the I/O layer sends it.
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable, Mapping, Sequence
from operator import index
from typing import Any

import numba
import numpy as np

from hil.core.errors import DecodeError, EncodeError
from hil.wire.e2e import COUNTER_MODULUS, IntLike, crc8_j1850, e2e_p01_crc, e2e_p01_crc_word
from hil.wire.profile import GROUP_FIELDS, CompiledMessage, CompiledSignal, Profile
from hil.wire.types import SAMPLE_MODULUS, DecodedPart, DecodedValues, Frame

# ----------------------------------------------------------------------------- kernel tables
# A Codec flattens its profile into two read-only arrays, so a kernel call unboxes two tables:
#   itab (int64):   message rows (M_COLS each), then signal rows (S_COLS), then value pairs
#                   (V_COLS: logical code, wire word) of enumerated signals;
#   ftab (float64): one row (F_COLS) per signal.
# Rows refer to each other by absolute index, so a kernel indexes the flat arrays directly
# (2-D views cost more than the packing itself): a message row holds the itab index of its first
# field's signal row (its fields follow, S_COLS apart, in the profile's field order) and of its
# alive and sample counter rows (-1: none); a signal row holds the ftab index of its float row
# and the itab index of its first value pair.
M_LENGTH, M_NFIELDS, M_SIG0, M_CRC_BYTE, M_DATA_ID, M_ALIVE, M_SAMPLE = range(7)
M_COLS = 7
S_SHIFT, S_LENGTH, S_SIGNED, S_BIG, S_MASK, S_ABSENT_MIN, S_FLT, S_VMAP0, S_NVMAP = range(9)
S_COLS = 9
V_CODE, V_WORD = range(2)
V_COLS = 2
F_SCALE, F_OFFSET, F_LO, F_HI, F_SI, F_RAW_LO, F_RAW_END, F_ABSENT = range(8)
F_COLS = 8

# Kernel status codes (0 = OK); Python turns them into EncodeError / DecodeError messages.
ENC_OK, ENC_NO_CODE, ENC_NON_FINITE, ENC_OUT_OF_RANGE, ENC_RAW_FIT, ENC_NO_SAMPLE = range(6)
DEC_OK, DEC_WRONG_CRC, DEC_OUT_OF_RANGE, DEC_ALIVE = range(4)

_TWO_63 = 9223372036854775808.0
_TWO_64 = 18446744073709551616.0


def _as_int64(value: int) -> int:
    """A Python int of up to 64 bits as the int64 with the same bit pattern."""
    value &= (1 << 64) - 1
    return value - (1 << 64) if value >= 1 << 63 else value


def _build_tables(messages: Sequence[CompiledMessage]) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """(itab, ftab, itab index of each message's row) of ``messages``."""
    signals: list[CompiledSignal] = []
    msg_rows: list[list[int]] = []
    for m in messages:
        first = len(signals)
        signals.extend(m.fields.values())
        alive = sample = -1
        if m.alive is not None:
            alive = len(signals)
            signals.append(m.alive)
        if m.sample is not None:
            sample = len(signals)
            signals.append(m.sample)
        msg_rows.append(
            [
                m.length,
                len(m.fields),
                first,  # signal numbers for now, itab indices below
                -1 if m.crc_byte is None or m.data_id is None else m.crc_byte,
                0 if m.data_id is None else m.data_id,
                alive,
                sample,
            ]
        )
    sig_base = len(messages) * M_COLS
    pair_base = sig_base + len(signals) * S_COLS

    def sig_index(k: int) -> int:
        return -1 if k < 0 else sig_base + k * S_COLS

    itab: list[int] = []
    for row in msg_rows:
        row[M_SIG0] = sig_index(row[M_SIG0])
        row[M_ALIVE] = sig_index(row[M_ALIVE])
        row[M_SAMPLE] = sig_index(row[M_SAMPLE])
        itab += row
    ftab: list[float] = []
    pairs: list[int] = []
    for k, sig in enumerate(signals):
        lo_raw, hi_raw = sig.raw_limits()
        tol = 1e-9 * abs(sig.scale)
        absent_min = sig.minimum is not None and sig.minimum > 0  # absent fields stay in range
        itab += [
            sig.shift,
            sig.length,
            int(sig.signed),
            int(sig.big_endian),
            _as_int64(sig.mask),
            int(absent_min),
            k * F_COLS,
            pair_base + len(pairs),
            len(sig.values),
        ]
        for code, word in sig.values.items():
            pairs += [code, word]
        ftab += [
            sig.scale,
            sig.offset,
            -math.inf if sig.minimum is None else sig.minimum - tol,
            math.inf if sig.maximum is None else sig.maximum + tol,
            sig.si_per_unit,
            float(lo_raw),
            float(hi_raw + 1),  # a power of two: exact as a float
            sig.minimum * sig.si_per_unit if absent_min and sig.minimum is not None else 0.0,
        ]
    itab_a = np.array(itab + pairs, dtype=np.int64)
    ftab_a = np.array(ftab, dtype=np.float64)
    itab_a.flags.writeable = False
    ftab_a.flags.writeable = False
    return itab_a, ftab_a, [i * M_COLS for i in range(len(messages))]


@numba.njit(cache=True)
def _byte_swap(word: IntLike, n: IntLike) -> int:
    """The n-byte frame in ``word`` read in the other byte order (Intel <-> Motorola)."""
    out = np.int64(0)
    for j in range(n):
        out |= ((word >> (8 * j)) & 0xFF) << (8 * (n - 1 - j))
    return int(out)


@numba.njit(cache=True)
def _to_raw(
    itab: np.ndarray, ftab: np.ndarray, s: IntLike, v: float
) -> tuple[int, np.int64, float]:
    """(status, raw bits, detail) of SI value ``v`` on the signal whose row is itab[s]."""
    nv = itab[s + S_NVMAP]
    if nv > 0:  # an enumerated signal: the value is a logical code, the wire carries its word
        if math.isfinite(v) and v == math.floor(v):
            p = itab[s + S_VMAP0]
            for k in range(p, p + nv * V_COLS, V_COLS):
                if itab[k + V_CODE] == v:
                    return ENC_OK, np.int64(itab[k + V_WORD] & itab[s + S_MASK]), 0.0
        return ENC_NO_CODE, np.int64(0), 0.0
    if not math.isfinite(v):
        return ENC_NON_FINITE, np.int64(0), 0.0
    f = itab[s + S_FLT]
    phys = v / ftab[f + F_SI]
    if phys < ftab[f + F_LO] or phys > ftab[f + F_HI]:
        return ENC_OUT_OF_RANGE, np.int64(0), phys
    raw = np.rint((phys - ftab[f + F_OFFSET]) / ftab[f + F_SCALE])  # half to even, like round()
    if not (raw >= ftab[f + F_RAW_LO] and raw < ftab[f + F_RAW_END]):
        return ENC_RAW_FIT, np.int64(0), raw
    if raw >= _TWO_63:  # an unsigned 64-bit raw: the int64 with the same bits
        raw -= _TWO_64
    return ENC_OK, np.int64(np.int64(raw) & itab[s + S_MASK]), 0.0


@numba.njit(cache=True)
def _encode_kernel(
    itab: np.ndarray,
    ftab: np.ndarray,
    mo: int,
    values: np.ndarray,
    absent: int,
    sample: int,
    alive: int,
) -> tuple[int, int, float]:
    """Encode the message whose row is itab[mo]: ``values`` in its field order, bit i of
    ``absent`` set for a field not given, ``sample`` already modulo 2**16 (-1: none), ``alive``
    0..14.

    Returns (ENC_OK, frame as a little-endian int64, 0.0) with the E2E CRC in place, or
    (error status, field index, detail: the physical value or the raw that did not fit).
    """
    le = np.int64(0)  # Intel signals: bit k of the frame is bit k of le
    be = np.int64(0)  # Motorola signals: the frame read as a big-endian integer
    for i in range(itab[mo + M_NFIELDS]):
        s = itab[mo + M_SIG0] + i * S_COLS
        if (absent >> i) & 1:
            if itab[s + S_ABSENT_MIN] == 0:
                continue  # an absent field goes out as raw 0
            v = ftab[itab[s + S_FLT] + F_ABSENT]
        else:
            v = values[i]
        status, bits, detail = _to_raw(itab, ftab, s, v)
        if status != ENC_OK:
            return int(status), int(i), float(detail)
        if itab[s + S_BIG]:
            be |= bits << itab[s + S_SHIFT]
        else:
            le |= bits << itab[s + S_SHIFT]
    s = itab[mo + M_SAMPLE]
    if s >= 0:
        if sample < 0:
            return ENC_NO_SAMPLE, -1, 0.0
        if itab[s + S_BIG]:
            be |= (sample & itab[s + S_MASK]) << itab[s + S_SHIFT]
        else:
            le |= (sample & itab[s + S_MASK]) << itab[s + S_SHIFT]
    s = itab[mo + M_ALIVE]
    if s >= 0:
        if itab[s + S_BIG]:
            be |= (alive & itab[s + S_MASK]) << itab[s + S_SHIFT]
        else:
            le |= (alive & itab[s + S_MASK]) << itab[s + S_SHIFT]
    n = itab[mo + M_LENGTH]
    if be != 0:
        le |= _byte_swap(be, n)
    cb = itab[mo + M_CRC_BYTE]
    if cb >= 0:
        crc = e2e_p01_crc_word(itab[mo + M_DATA_ID], le, n, cb)
        le = (le & ~(np.int64(0xFF) << (8 * cb))) | (np.int64(crc) << (8 * cb))
    return ENC_OK, int(le), 0.0


@numba.njit(cache=True)
def _decode_kernel(
    itab: np.ndarray, ftab: np.ndarray, mo: int, word: int, out: np.ndarray
) -> tuple[int, int, int, int, int]:
    """Decode the message whose row is itab[mo] from ``word`` (its bytes, little-endian, signed).

    Writes the SI values into ``out`` in field order and returns (DEC_OK, sample, alive, -1, 0)
    (-1 for a counter the message lacks), or (error status, -1, -1, field index or -1, detail:
    the expected CRC, the field's raw or the alive counter).
    """
    le = np.int64(word)
    n = itab[mo + M_LENGTH]
    cb = itab[mo + M_CRC_BYTE]
    if cb >= 0:
        expected = e2e_p01_crc_word(itab[mo + M_DATA_ID], le, n, cb)
        if ((le >> (8 * cb)) & 0xFF) != expected:
            return DEC_WRONG_CRC, -1, -1, -1, int(expected)
    be = _byte_swap(le, n)
    for i in range(itab[mo + M_NFIELDS]):
        s = itab[mo + M_SIG0] + i * S_COLS
        raw = ((be if itab[s + S_BIG] else le) >> itab[s + S_SHIFT]) & itab[s + S_MASK]
        r = raw
        if itab[s + S_SIGNED]:  # sign-extend from the signal's top bit
            r = (raw << (64 - itab[s + S_LENGTH])) >> (64 - itab[s + S_LENGTH])
        nv = itab[s + S_NVMAP]
        ok = False
        if nv > 0:
            p = itab[s + S_VMAP0]
            for k in range(p, p + nv * V_COLS, V_COLS):
                if itab[k + V_WORD] == r:
                    out[i] = float(itab[k + V_CODE])
                    ok = True
                    break
        else:
            f = itab[s + S_FLT]
            # an unsigned 64-bit raw above 2**63: the same bits read unsigned, rounded once
            x = float(np.uint64(r)) if r < 0 and not itab[s + S_SIGNED] else float(r)
            phys = x * ftab[f + F_SCALE] + ftab[f + F_OFFSET]
            if not (phys < ftab[f + F_LO] or phys > ftab[f + F_HI]):
                out[i] = phys * ftab[f + F_SI]
                ok = True
        if not ok:
            return DEC_OUT_OF_RANGE, -1, -1, int(i), int(raw)
    alive = np.int64(-1)
    s = itab[mo + M_ALIVE]
    if s >= 0:
        alive = ((be if itab[s + S_BIG] else le) >> itab[s + S_SHIFT]) & itab[s + S_MASK]
        if alive >= COUNTER_MODULUS or alive < 0:
            return DEC_ALIVE, -1, -1, -1, int(alive)
    sample = np.int64(-1)
    s = itab[mo + M_SAMPLE]
    if s >= 0:
        sample = ((be if itab[s + S_BIG] else le) >> itab[s + S_SHIFT]) & itab[s + S_MASK]
    return DEC_OK, int(sample), int(alive), -1, 0


#: The codec's kernels, for compiled callers that compose them with other work in one call
#: (``hil.nodes.fastpath``): take the tables from :meth:`Codec.kernel_tables` and the message
#: rows from :attr:`MessageEncoder.row` / :attr:`MessageDecoder.row`.
encode_kernel = _encode_kernel
decode_kernel = _decode_kernel


class _Bound:
    """What the Python side of :class:`Codec` needs of one message, resolved once."""

    __slots__ = (
        "bits",
        "byte_mask",
        "crc_byte",
        "field_names",
        "field_set",
        "frame_id",
        "group",
        "has_alive",
        "has_sample",
        "index",
        "is_extended",
        "length",
        "message",
        "name",
        "row",
        "rx",
        "signals",
        "to_dict",
        "tx",
    )

    def __init__(self, index: int, row: int, m: CompiledMessage) -> None:
        self.index = index
        self.row = row  # index of the message's row in the codec's itab
        self.message = m
        self.name = m.name
        self.group = m.group
        self.frame_id = m.frame_id
        self.is_extended = m.is_extended
        self.length = m.length
        self.crc_byte = m.crc_byte
        self.field_names = tuple(m.fields)
        self.field_set = frozenset(m.fields)
        self.signals = tuple(m.fields.values())
        self.bits = tuple(1 << i for i in range(len(m.fields)))
        self.has_sample = m.sample is not None
        self.has_alive = m.alive is not None
        self.byte_mask = (1 << (8 * m.length)) - 1
        self.tx = np.zeros(len(m.fields), dtype=np.float64)  # values going out, field order
        self.rx = np.zeros(len(m.fields), dtype=np.float64)  # values coming in, field order
        self.to_dict = _dict_maker(self.field_names)


def _entry_point(kernel: Any) -> Any:
    """The compiled kernel's own C entry, skipping the dispatcher's per-call type resolution.

    A codec always passes the same argument types (its own tables and buffers, Python ints), so
    the one compiled overload is the only one it needs, and calling it cannot trigger a compile.
    Under ``NUMBA_DISABLE_JIT=1`` (or if numba's internals change) this is the kernel itself.
    """
    overloads = getattr(kernel, "overloads", None)
    if not overloads or len(overloads) != 1:
        return kernel
    (compiled,) = overloads.values()
    return getattr(compiled, "entry_point", kernel)


def _dict_maker(names: tuple[str, ...]) -> Callable[[list[float]], dict[str, float]]:
    """``lambda v: {names[0]: v[0], ...}``: a dict display costs a third of ``dict(zip())``.

    The names are the profile's logical fields, all identifiers of ``GROUP_FIELDS``.
    """
    if not all(n.isidentifier() for n in names):
        return lambda v: dict(zip(names, v, strict=True))
    items = ", ".join(f"{n!r}: v[{i}]" for i, n in enumerate(names))
    maker: Callable[[list[float]], dict[str, float]] = eval(f"lambda v: {{{items}}}")
    return maker


_new_frame = tuple.__new__  # NamedTuple construction without the Python-level __new__
_INT64 = struct.Struct("<q")  # an 8-byte frame <-> the kernels' little-endian signed word


def word_of(data: bytes) -> int:
    """The kernels' little-endian signed word of a frame's bytes (:data:`decode_kernel`'s
    ``word``)."""
    return _word(data, len(data))


def _word(data: bytes, length: int) -> int:
    """The kernels' little-endian signed word of a frame's bytes (``length`` of them)."""
    return _INT64.unpack(data)[0] if length == 8 else int.from_bytes(data, "little", signed=True)


class MessageEncoder:
    """Encode one message from values in its field order: the hot-loop path.

    Obtained from :meth:`Codec.message_encoder`; shares the codec's alive counter of the message.
    """

    __slots__ = ("_bound", "_codec", "field_names", "name", "row")

    def __init__(self, codec: Codec, bound: _Bound) -> None:
        self._codec = codec
        self._bound = bound
        self.name = bound.name
        #: The logical fields, in the order :meth:`encode` takes their values.
        self.field_names: tuple[str, ...] = bound.field_names
        #: The message's row in :meth:`Codec.kernel_tables` (for :data:`encode_kernel`).
        self.row: int = bound.row

    @property
    def alive(self) -> int:
        """The alive counter the next frame of this message carries (0 if it has none)."""
        return self._codec._alive[self._bound.index]

    def sent(self, word: int) -> Frame:
        """The frame of a word :data:`encode_kernel` returned with status 0 for this message and
        :attr:`alive`; moves the alive counter on, as :meth:`encode` does."""
        self.advance_alive()
        return self.frame_of(word)

    def frame_of(self, word: int) -> Frame:
        """The frame of a word :data:`encode_kernel` returned with status 0 (no counter moves:
        pair it with :meth:`advance_alive`)."""
        b = self._bound
        data = (
            _INT64.pack(word)
            if b.length == 8
            else (word & b.byte_mask).to_bytes(b.length, "little")
        )
        return _new_frame(Frame, (b.frame_id, data, b.is_extended))

    def advance_alive(self) -> None:
        """Move this message's alive counter on, as sending one frame of it does."""
        b = self._bound
        if b.has_alive:
            c = self._codec
            c._alive[b.index] = (c._alive[b.index] + 1) % COUNTER_MODULUS

    def encode(self, values: Sequence[float] | np.ndarray, sample: int | None = None) -> Frame:
        """The frame of ``values`` (one per field, in :attr:`field_names` order).

        Raises :class:`EncodeError` like :meth:`Codec.encode` (NaN, inf, out of the DBC range,
        no code, missing sample counter) and for a wrong number of values.
        """
        b = self._bound
        if len(values) != len(b.field_names):
            raise EncodeError(
                f"{b.name}: {len(values)} values for the {len(b.field_names)} fields "
                f"{list(b.field_names)}"
            )
        tx = b.tx
        for i, v in enumerate(values):  # a few scalar stores: cheaper than tx[:] = a sequence
            tx[i] = v
        return self._codec._encode(b, 0, sample, None)


class MessageDecoder:
    """Decode one message into a reused array: the hot-loop path.

    Obtained from :meth:`Codec.message_decoder`. :meth:`decode_into` returns the kernel's
    status and counters and leaves the SI values in :attr:`values` (field order); it raises
    nothing, so a caller with a nonzero status hands the frame to :meth:`Codec.decode` for the
    error and its reason (the rare path).
    """

    __slots__ = (
        "_bound",
        "_codec",
        "field_names",
        "frame_id",
        "is_extended",
        "length",
        "row",
        "values",
    )

    def __init__(self, codec: Codec, bound: _Bound) -> None:
        self._codec = codec
        self._bound = bound
        self.frame_id = bound.frame_id
        self.is_extended = bound.is_extended
        self.length = bound.length
        #: The logical fields, in the order of :attr:`values`.
        self.field_names: tuple[str, ...] = bound.field_names
        #: The SI values of the last frame decoded with status 0 (the codec's own buffer).
        self.values: np.ndarray = bound.rx
        #: The message's row in :meth:`Codec.kernel_tables` (for :data:`decode_kernel`).
        self.row: int = bound.row

    def decode_into(self, data: bytes) -> tuple[int, int, int]:
        """(status, sample, alive) of ``data`` (this message's bytes, of its length): status 0
        is a frame that passed its CRC, ranges and counter checks; -1 for a counter the message
        lacks. The caller checks the length."""
        b = self._bound
        c = self._codec
        word = _word(data, b.length)
        status, sample, alive, _, _ = c._decode_entry(c._itab, c._ftab, b.row, word, b.rx)
        return status, sample, alive


class Codec:
    """Encode logical groups to frames and decode frames to :class:`DecodedPart`.

    Transmit-side alive counters live here (one per message), so a codec instance belongs to one
    sender. Decoding keeps no state: receive-side supervision is the caller's (``hil.wire.e2e``).
    A codec is not thread-safe (it reuses its value buffers).

    The profile is compiled into kernel tables here, and :meth:`warm_up` runs in ``__init__``:
    the numba kernels are compiled (first process) or loaded from numba's on-disk cache before
    the constructor returns, so no frame ever waits for a compiler. ``warm_up_s`` says how long
    that took.
    """

    def __init__(self, profile: Profile) -> None:
        self.profile = profile
        self._itab, self._ftab, rows = _build_tables(profile.messages)
        self._bound = tuple(_Bound(i, rows[i], m) for i, m in enumerate(profile.messages))
        self._by_id = {(b.frame_id, b.is_extended): b for b in self._bound}
        self._by_name = {b.name: b for b in self._bound}
        self._groups = {g: profile.group(g) for g in GROUP_FIELDS}
        self._group_bound = {g: tuple(b for b in self._bound if b.group == g) for g in GROUP_FIELDS}
        self._alive = [0] * len(self._bound)  # next transmit alive counter per message, 0..14
        self.warm_up_s = self.warm_up()

    def warm_up(self) -> float:
        """Run every kernel once with the hot path's argument types; return the seconds it took.

        The first call in a process compiles the kernels or loads them from numba's on-disk
        cache (see :mod:`plant_emulator.jit`); later calls cost microseconds. Changes no state:
        the kernels run on this codec's own buffers, and no alive counter moves.
        """
        t0 = time.perf_counter()
        for b in self._bound:
            _encode_kernel(self._itab, self._ftab, b.row, b.tx, 0, 0, 0)
            _decode_kernel(self._itab, self._ftab, b.row, 0, b.rx)
        crc8_j1850(b"\x00")
        e2e_p01_crc(0, b"\x00")
        self._encode_entry = _entry_point(_encode_kernel)
        self._decode_entry = _entry_point(_decode_kernel)
        return time.perf_counter() - t0

    def kernel_tables(self) -> tuple[np.ndarray, np.ndarray]:
        """(integer table, float table) of the compiled profile: the first two arguments of
        :data:`encode_kernel` and :data:`decode_kernel` (read-only)."""
        return self._itab, self._ftab

    def messages(self, group: str) -> tuple[CompiledMessage, ...]:
        return self._groups[group]

    def known_ids(self) -> set[int]:
        return {m.frame_id for m in self.profile.messages}

    def encode(
        self, group: str, values: Mapping[str, float], sample: int | None = None
    ) -> list[Frame]:
        """One frame per message of ``group`` that carries any of ``values``.

        A field carried by two messages of the group (``valve_state`` in the default profile's
        telemetry) makes both go out; to send exactly one message use :meth:`encode_message` or
        :meth:`message_encoder`. Absent fields go out as their DBC minimum if that is positive,
        else as raw 0. Keys that are no field of the group are ignored.

        Raises :class:`EncodeError` if a value is NaN, inf or out of its DBC range: nothing of
        the group is returned then, so a partly valid command never goes out.
        """
        frames = []
        for b in self._group_bound[group]:
            if b.field_set.isdisjoint(values):
                continue
            frames.append(self._encode_mapping(b, values, sample))
        return frames

    def encode_message(
        self, name: str, values: Mapping[str, float], sample: int | None = None
    ) -> Frame:
        """The frame of message ``name``, and of no other message sharing its fields.

        Fields of the message missing from ``values`` are treated as in :meth:`encode`; keys
        that are no field of this message are ignored. Raises :class:`EncodeError` like
        :meth:`encode`, ``KeyError`` for a message the profile does not have.
        """
        return self._encode_mapping(self._message(name), values, sample)

    def message_encoder(self, name: str) -> MessageEncoder:
        """A fast encoder of message ``name`` taking its values as a sequence or array."""
        return MessageEncoder(self, self._message(name))

    def message_decoder(self, name: str) -> MessageDecoder:
        """A fast decoder of message ``name`` into an array (status codes, no exceptions)."""
        return MessageDecoder(self, self._message(name))

    def _message(self, name: str) -> _Bound:
        try:
            return self._by_name[name]
        except KeyError:
            raise KeyError(
                f"profile {self.profile.name} has no message {name!r} "
                f"(messages: {', '.join(self._by_name)})"
            ) from None

    def _encode_mapping(self, b: _Bound, values: Mapping[str, float], sample: int | None) -> Frame:
        tx = b.tx
        absent = 0
        for i, f in enumerate(b.field_names):
            if f in values:
                tx[i] = values[f]
            else:
                absent |= b.bits[i]
        return self._encode(b, absent, sample, values)

    def _encode(
        self, b: _Bound, absent: int, sample: int | None, given: Mapping[str, float] | None
    ) -> Frame:
        alive = self._alive[b.index]
        status, word, detail = self._encode_entry(
            self._itab,
            self._ftab,
            b.row,
            b.tx,
            absent,
            -1 if sample is None else index(sample) % SAMPLE_MODULUS,  # ints only, as before
            alive,
        )
        if status:
            raise self._encode_error(b, status, word, detail, absent, given)
        if b.has_alive:
            self._alive[b.index] = (alive + 1) % COUNTER_MODULUS
        if b.length == 8:
            data = _INT64.pack(word)
        else:
            data = (word & b.byte_mask).to_bytes(b.length, "little")
        return _new_frame(Frame, (b.frame_id, data, b.is_extended))

    def _encode_error(
        self,
        b: _Bound,
        status: int,
        i: int,
        detail: float,
        absent: int,
        given: Mapping[str, float] | None,
    ) -> EncodeError:
        """The error of a kernel status (rare path: built in Python, from the kernel's detail)."""
        if status == ENC_NO_SAMPLE:
            return EncodeError(f"{b.name}: a sample counter is required")
        sig = b.signals[i]
        where = f"{b.name}.{sig.name}"
        value: Any
        if absent & b.bits[i]:
            value = None if sig.minimum is None else sig.minimum * sig.si_per_unit
        elif given is not None:
            value = given[b.field_names[i]]
        else:
            value = float(b.tx[i])
        if status == ENC_NO_CODE:
            return EncodeError(
                f"{where}: value {value!r} has no code (allowed {sorted(sig.values)})"
            )
        if status == ENC_NON_FINITE:
            return EncodeError(f"{where}: refusing non-finite value {value!r}")
        if status == ENC_OUT_OF_RANGE:
            return EncodeError(
                f"{where}: {detail!r} is outside the DBC range [{sig.minimum}, {sig.maximum}]"
            )
        raw = int(detail) if math.isfinite(detail) else detail
        return EncodeError(f"{where}: raw {raw} does not fit {sig.length} bits")

    def decode(self, arbitration_id: int, data: bytes, is_extended_id: bool = False) -> DecodedPart:
        """Decode one received frame; :class:`DecodeError` with a ``reason`` if it is unusable."""
        b, sample, alive = self._decode(arbitration_id, data, is_extended_id)
        return _new_frame(DecodedPart, (b.group, b.name, sample, alive, b.to_dict(b.rx.tolist())))

    def decode_values(
        self, arbitration_id: int, data: bytes, is_extended_id: bool = False
    ) -> DecodedValues:
        """Like :meth:`decode`, with the values as a list in the message's field order."""
        b, sample, alive = self._decode(arbitration_id, data, is_extended_id)
        return _new_frame(
            DecodedValues, (b.group, b.name, sample, alive, b.rx.tolist(), b.field_names)
        )

    def _decode(
        self, arbitration_id: int, data: bytes, is_extended_id: bool
    ) -> tuple[_Bound, int | None, int | None]:
        b = self._by_id.get((arbitration_id, is_extended_id))
        if b is None:
            raise DecodeError("unknown_id", f"unknown CAN ID 0x{arbitration_id:X}")
        if len(data) != b.length:
            raise DecodeError(
                "wrong_dlc", f"{b.name} (0x{b.frame_id:X}): DLC {len(data)}, expected {b.length}"
            )
        try:
            word = _word(data, b.length)
        except TypeError:  # not a buffer (a list of ints, say)
            word = int.from_bytes(data, "little", signed=True)
        status, sample, alive, i, detail = self._decode_entry(
            self._itab, self._ftab, b.row, word, b.rx
        )
        if status:
            raise self._decode_error(b, status, data, i, detail)
        return b, sample if b.has_sample else None, alive if b.has_alive else None

    @staticmethod
    def _decode_error(b: _Bound, status: int, data: bytes, i: int, detail: int) -> DecodeError:
        if status == DEC_WRONG_CRC:
            assert b.crc_byte is not None
            return DecodeError(
                "wrong_crc", f"{b.name}: CRC 0x{data[b.crc_byte]:02X}, expected 0x{detail:02X}"
            )
        if status == DEC_OUT_OF_RANGE:
            sig = b.signals[i]
            return DecodeError(
                "out_of_range",
                f"{b.name}.{sig.name}: raw {detail & sig.mask} decodes outside its DBC range",
            )
        return DecodeError("out_of_range", f"{b.name}: alive counter {detail} is not 0..14")
