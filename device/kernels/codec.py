"""The register codec, written once: engineering values <-> Modbus register words and bytes.

Every formula of the device's registers lives here, as numba-compatible Python
(:mod:`brakebench.jit`): the rounding of a value to its raw count (half to even, after the
offset and the scale), the range of each type, the IEEE packing of float32 and float64, the
two's complement of the signed types, the word order (low word first reverses the words of a
32- or 64-bit value), the byte order (swapped: the two bytes of every word exchanged), the
scale and offset of a decoded value, bits (coils: 0 or 1), and, for the cycle, the clamp of a
current command and the unwrapping of the encoder counts and the plant time.

A type is a code (:data:`INT16` .. :data:`BOOL`); a value's bits are two 32-bit halves
``(hi, lo)`` (``hi`` is used by float64 alone), its words most significant first before
:func:`order` puts them in register order. The per-signal codec (:mod:`..codec`), the span
codec (:mod:`..spancodec`), the device's FC23 codec (:mod:`..framecodec`) and the emulator's
reply lane call these functions, compiled, or interpreted where numba is absent or
``BRAKEBENCH_JIT=0``.

Table layout of the span functions: ``rows`` (int64, one row per signal) ``(index of the value,
byte offset in the span, type code, low word first[, bytes swapped])``; ``scales`` (float64)
per row, ``offsets`` where a function takes them.
"""

from __future__ import annotations

import math

import numpy as np
from brakebench.device.signals import ByteOrder, DType, WordOrder

from brakebench.jit import kernel

INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64, BOOL = 0, 1, 2, 3, 4, 5, 6
#: type code of each DType
CODES = {DType.INT16: INT16, DType.UINT16: UINT16, DType.INT32: INT32, DType.UINT32: UINT32,
         DType.FLOAT32: FLOAT32, DType.FLOAT64: FLOAT64, DType.BOOL: BOOL}
#: Largest finite float32 and float64; larger magnitudes do not encode.
FLOAT32_MAX = 3.4028234663852886e38
FLOAT64_MAX = 1.7976931348623157e308


@kernel
def n_words(code):
    """Registers (bits, for BOOL) a value of type ``code`` occupies."""
    if code == FLOAT64:
        return 4
    if code == INT32 or code == UINT32 or code == FLOAT32:
        return 2
    return 1


@kernel
def clamp(c, m):
    """min(max(c, 0.0), m) with Python's semantics (-0.0 stays -0.0), a value that is not
    finite left as it is (a command is refused, never clamped to its limit)."""
    if not math.isfinite(c):
        return c
    x = 0.0 if 0.0 > c else c
    return m if m < x else x


@kernel
def count_step(acc, prev, raw):
    """The multi-turn count ``acc`` after the int32 reading ``raw`` that followed ``prev``
    (wrap-safe: |true step| < 2**31)."""
    return acc + (((raw - prev + 0x80000000) & 0xFFFFFFFF) - 0x80000000)


@kernel
def time_step(acc, prev, raw):
    """The unwrapped time ``acc`` after the uint32 reading ``raw`` that followed ``prev``."""
    return acc + ((raw - prev) & 0xFFFFFFFF)


@kernel
def angle(sign, counts, scale, offset):
    """A brake-shaft angle [rad] of unwrapped ``counts``: sign·counts·scale + offset."""
    return sign * counts * scale + offset


@kernel
def raw_value(v, code, scale, offset):
    """Engineering value -> (it encodes, its raw value): (v - offset) / scale, rounded half to
    even for the integer types; a bit is 0 or 1 as it is. Not finite or out of the type's
    range: (False, ...)."""
    if code == BOOL:
        return v == 0.0 or v == 1.0, v
    x = (v - offset) / scale
    if code == FLOAT32:
        return -FLOAT32_MAX <= x <= FLOAT32_MAX, x
    if code == FLOAT64:
        return -FLOAT64_MAX <= x <= FLOAT64_MAX, x
    x = np.rint(x)
    if code == INT16:
        return -32768.0 <= x <= 32767.0, x
    if code == UINT16:
        return 0.0 <= x <= 65535.0, x
    if code == INT32:
        return -2147483648.0 <= x <= 2147483647.0, x
    return 0.0 <= x <= 4294967295.0, x


@kernel
def raw_bits(x, code):
    """A raw value that encodes (:func:`raw_value`) -> its bits (hi, lo), unsigned."""
    if code == FLOAT32:
        return np.int64(0), np.int64(np.float32(x).view(np.uint32))
    if code == FLOAT64:
        u = np.float64(x).view(np.uint64)
        return np.int64(u >> np.uint64(32)), np.int64(u & np.uint64(0xFFFFFFFF))
    k = np.int64(x)
    if code == INT16:
        return np.int64(0), k & 0xFFFF
    if code == INT32:
        return np.int64(0), k & 0xFFFFFFFF
    return np.int64(0), k


@kernel
def bits_raw(hi, lo, code):
    """Bits (hi, lo) of type ``code`` -> the raw value (a float)."""
    if code == FLOAT32:
        return float(np.uint32(lo).view(np.float32))
    if code == FLOAT64:
        return float(np.uint64((np.uint64(hi) << np.uint64(32)) | np.uint64(lo)).view(
            np.float64))
    if code == INT16:
        return float(lo - 65536 if lo >= 32768 else lo)
    if code == INT32:
        return float(lo - 4294967296 if lo >= 2147483648 else lo)
    if code == BOOL:
        return 1.0 if lo != 0 else 0.0
    return float(lo)


@kernel
def scaled(raw, scale, offset):
    """A raw value in engineering units: raw·scale + offset (raw itself at scale 1 and no
    offset, raw·scale without an offset)."""
    if offset == 0.0:
        return raw if scale == 1.0 else raw * scale
    return raw * scale + offset


@kernel
def swap(w):
    """A word with its two bytes exchanged."""
    return ((w & 0xFF) << 8) | (w >> 8)


@kernel
def order(w0, w1, w2, w3, n, low_first, swapped):
    """The ``n`` words of a value most significant first <-> in register order (an
    involution): low word first reverses them, swapped exchanges the bytes of each."""
    if low_first:
        if n == 2:
            w0, w1 = w1, w0
        elif n == 4:
            w0, w1, w2, w3 = w3, w2, w1, w0
    if swapped:
        w0, w1, w2, w3 = swap(w0), swap(w1), swap(w2), swap(w3)
    return w0, w1, w2, w3


@kernel
def raw_words(x, code, low_first, swapped):
    """A raw value (any float for the float types: NaN is the quiet NaN) -> its words in
    register order (the first :func:`n_words`, the rest 0)."""
    hi, lo = raw_bits(x, code)
    n = n_words(code)
    if n == 4:
        w0, w1, w2, w3 = hi >> 16, hi & 0xFFFF, lo >> 16, lo & 0xFFFF
    elif n == 2:
        w0, w1, w2, w3 = lo >> 16, lo & 0xFFFF, np.int64(0), np.int64(0)
    else:
        w0, w1, w2, w3 = lo, np.int64(0), np.int64(0), np.int64(0)
    return order(w0, w1, w2, w3, n, low_first, swapped)


@kernel
def encode_words(v, code, scale, offset, low_first, swapped):
    """Engineering value -> (it encodes, w0, w1, w2, w3): its words in register order (the
    first :func:`n_words`, the rest 0)."""
    ok, x = raw_value(v, code, scale, offset)
    if not ok:
        return False, np.int64(0), np.int64(0), np.int64(0), np.int64(0)
    w0, w1, w2, w3 = raw_words(x, code, low_first, swapped)
    return True, w0, w1, w2, w3


@kernel
def decode_words(w0, w1, w2, w3, code, scale, offset, low_first, swapped):
    """The words of a value in register order (the first :func:`n_words` used) -> its
    engineering value (a float)."""
    n = n_words(code)
    w0, w1, w2, w3 = order(np.int64(w0), np.int64(w1), np.int64(w2), np.int64(w3), n,
                           low_first, swapped)
    if n == 4:
        hi, lo = (w0 << 16) | w1, (w2 << 16) | w3
    elif n == 2:
        hi, lo = np.int64(0), (w0 << 16) | w1
    else:
        hi, lo = np.int64(0), w0
    return scaled(bits_raw(hi, lo, code), scale, offset)


@kernel
def word_at(buf, at):
    """The big-endian register word at byte ``at`` of ``buf``."""
    return (np.int64(buf[at]) << 8) | np.int64(buf[at + 1])


@kernel
def read_value(buf, at, code, scale, offset, low_first, swapped):
    """The engineering value of type ``code`` whose words start at byte ``at`` of ``buf``."""
    n = n_words(code)
    w1 = word_at(buf, at + 2) if n > 1 else np.int64(0)
    w2 = word_at(buf, at + 4) if n > 2 else np.int64(0)
    w3 = word_at(buf, at + 6) if n > 2 else np.int64(0)
    return decode_words(word_at(buf, at), w1, w2, w3, code, scale, offset, low_first, swapped)


@kernel
def write_value(buf, at, v, code, scale, offset, low_first, swapped):
    """The words of ``v`` into ``buf`` from byte ``at``; False (nothing written) where it does
    not encode."""
    ok, w0, w1, w2, w3 = encode_words(v, code, scale, offset, low_first, swapped)
    if not ok:
        return False
    n = n_words(code)
    buf[at], buf[at + 1] = w0 >> 8, w0 & 0xFF
    if n > 1:
        buf[at + 2], buf[at + 3] = w1 >> 8, w1 & 0xFF
    if n > 2:
        buf[at + 4], buf[at + 5] = w2 >> 8, w2 & 0xFF
        buf[at + 6], buf[at + 7] = w3 >> 8, w3 & 0xFF
    return True


@kernel
def encode_span(vals, rows, scales, offsets, buf):
    """The span's bytes of the values ``vals`` (``vals[rows[j, 0]]`` for row j) into ``buf``,
    gaps zero. Returns 0, or 1 + the first row whose value does not encode (nothing
    written)."""
    n = rows.shape[0]
    for j in range(n):  # every value first: nothing written unless all encode
        ok, _ = raw_value(vals[rows[j, 0]], rows[j, 2], scales[j], offsets[j])
        if not ok:
            return j + 1
    buf[:] = 0
    for j in range(n):
        write_value(buf, rows[j, 1], vals[rows[j, 0]], rows[j, 2], scales[j], offsets[j],
                    rows[j, 3] != 0, rows[j, 4] != 0)
    return 0


@kernel
def decode_span(buf, offset, rows, scales, offsets, out, iout):
    """The span's values from its bytes (from byte ``offset`` of ``buf``), row j to
    ``out[rows[j, 0]]``, or as an integer to ``iout[rows[j, 0]]`` where ``rows[j, 5]``."""
    for j in range(rows.shape[0]):
        v = read_value(buf, offset + rows[j, 1], rows[j, 2], scales[j], offsets[j],
                       rows[j, 3] != 0, rows[j, 4] != 0)
        if rows[j, 5] != 0:
            iout[rows[j, 0]] = np.int64(v)
        else:
            out[rows[j, 0]] = v


# ---- the native maps' tables (no offset, big-endian bytes): the emulator's reply lane ----


@kernel
def get_raw(pdu, at, code, low_first):
    """The raw value of type ``code`` at byte ``at`` of ``pdu`` (no scale)."""
    return read_value(pdu, at, code, 1.0, 0.0, low_first, False)


@kernel
def value_at(pdu, at, code, low_first, scale):
    """The value of type ``code`` at byte ``at`` of ``pdu``, times ``scale``."""
    return read_value(pdu, at, code, scale, 0.0, low_first, False)


@kernel
def encode_into(vals, rows, scales, buf):
    """:func:`encode_span` on tables of :func:`layout` (no offsets, big-endian bytes). Returns
    0, or 1 (nothing written) for a value its signal does not take."""
    n = rows.shape[0]
    for j in range(n):
        ok, _ = raw_value(vals[rows[j, 0]], rows[j, 2], scales[j], 0.0)
        if not ok:
            return 1
    buf[:] = 0
    for j in range(n):
        write_value(buf, rows[j, 1], vals[rows[j, 0]], rows[j, 2], scales[j], 0.0,
                    rows[j, 3] != 0, False)
    return 0


# ---- the cycle's FC23 (device.framecodec) -------------------------------------------------


@kernel
def encode_command(bits, heartbeat, c0, c1, c2, c3, cmax, rows, scales, vals, buf):
    """The command word ``bits``, the heartbeat (its low 16 bits) and the four currents [A]
    clamped to ``[0, cmax[i]]`` (:func:`clamp`), in ``CMD_CANON`` order into ``vals``, then
    :func:`encode_into` ``buf``. Returns :func:`encode_into`'s code."""
    vals[0] = bits
    vals[1] = heartbeat & 0xFFFF
    vals[2] = clamp(c0, cmax[0])
    vals[3] = clamp(c1, cmax[1])
    vals[4] = clamp(c2, cmax[2])
    vals[5] = clamp(c3, cmax[3])
    return encode_into(vals, rows, scales, buf)


@kernel
def _value(pdu, offset, rows, scales, k):
    return value_at(pdu, offset + rows[k, 1], rows[k, 2], rows[k, 3] != 0, scales[k])


@kernel
def decode_frame(pdu, offset, rows, scales, st, sign, scale, off, fs):
    """The ``IN_CANON`` values of the input span from byte ``offset`` of ``pdu`` (tables of
    :func:`read_layout`), the encoder counts and the plant time unwrapped in ``st``
    (:data:`N_UNWRAP`: have a previous frame, the four previous counts, the four unwrapped
    counts, the previous raw plant time, the unwrapped plant time [µs]), then ``θB =
    sign·counts·scale + off`` and ``F = force·fs``. Returns the SensorFrame's fields."""
    status = np.int64(_value(pdu, offset, rows, scales, 0))
    faults = np.int64(_value(pdu, offset, rows, scales, 1))
    echo = np.int64(_value(pdu, offset, rows, scales, 2))
    counter = np.int64(_value(pdu, offset, rows, scales, 3))
    time_raw = np.int64(_value(pdu, offset, rows, scales, 4))
    first = st[0] == 0
    for i in range(4):
        raw = np.int64(_value(pdu, offset, rows, scales, 5 + i))
        st[5 + i] = raw if first else count_step(st[5 + i], st[1 + i], raw)
        st[1 + i] = raw
    st[10] = time_raw if first else time_step(st[10], st[9], time_raw)
    st[9] = time_raw
    st[0] = 1
    fx = _value(pdu, offset, rows, scales, 9)
    fy = _value(pdu, offset, rows, scales, 10)
    return ((angle(sign[0], st[5], scale, off[0]), angle(sign[1], st[6], scale, off[1]),
             angle(sign[2], st[7], scale, off[2]), angle(sign[3], st[8], scale, off[3])),
            (fx * fs[0], fy * fs[1]), status, faults, counter, float(st[10]) * 1e-6, echo,
            (_value(pdu, offset, rows, scales, 11), _value(pdu, offset, rows, scales, 12),
             _value(pdu, offset, rows, scales, 13), _value(pdu, offset, rows, scales, 14)))


N_UNWRAP = 11  #: ``st`` of :func:`decode_frame`


# ---- tables (plain Python: built once per map) --------------------------------------------


def where(codec, s) -> tuple[int, int, int]:
    """Signal ``s`` of ``codec``'s span (a SpanCodec): (byte offset in the span, type code,
    low word first)."""
    return (2 * (s.address - codec.span.address), CODES[s.dtype],
            int(s.words > 1 and s.word_order is WordOrder.LOW_FIRST))


def layout(codec, names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray, int]:
    """The tables of :func:`encode_into` for ``codec`` (a span that holds exactly the signals
    ``names``): per signal, (index in ``names``, byte offset in the span, type code, low word
    first) and its scale; and the span's bytes."""
    rows = [(names.index(s.name), *where(codec, s)) for s in codec.signals]
    return (np.array(rows, dtype=np.int64),
            np.array([float(s.scale) for s in codec.signals], dtype=np.float64),
            2 * codec.span.count)


def read_layout(codec, names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """The decoder's tables for the values ``names`` of ``codec``'s span (its other signals
    are not read): per name, (its index, byte offset in the span, type code, low word first)
    and its scale."""
    sig = [codec.signals[codec.index(n)] for n in names]
    return (np.array([(k, *where(codec, s)) for k, s in enumerate(sig)], dtype=np.int64),
            np.array([float(s.scale) for s in sig], dtype=np.float64))


def span_tables(base: int, signals, as_int=()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The tables of :func:`encode_span` / :func:`decode_span` for ``signals`` of a span that
    starts at address ``base``, value j being signal j (decoded as an integer where
    ``as_int[j]``)."""
    ints = tuple(as_int) or (False,) * len(signals)
    rows = [(j, 2 * (s.address - base), CODES[s.dtype],
             int(s.words > 1 and s.word_order is WordOrder.LOW_FIRST),
             int(s.byte_order is ByteOrder.SWAPPED), int(ints[j]))
            for j, s in enumerate(signals)]
    return (np.array(rows, dtype=np.int64).reshape(len(rows), 6),
            np.array([float(s.scale) for s in signals], dtype=np.float64),
            np.array([float(s.offset) for s in signals], dtype=np.float64))


def warm_up() -> None:
    """Every entry point on example arguments of the types the device and the emulator pass."""
    encode_words(1.0, UINT16, 1.0, 0.0, False, False)
    decode_words(1, 2, 3, 4, FLOAT64, 1.0, 0.0, True, True)
    rows = np.array([[0, 0, UINT16, 0, 0, 1], [1, 2, INT32, 1, 0, 1], [2, 6, FLOAT32, 0, 0, 0]],
                    dtype=np.int64)
    sc, of = np.ones(3), np.zeros(3)
    buf = np.zeros(10, dtype=np.uint8)
    encode_span(np.array([1.0, -2.0, 0.5]), rows, sc, of, buf)
    out, iout = np.zeros(3), np.zeros(3, dtype=np.int64)
    decode_span(buf, 0, rows, sc, of, out, iout)
    decode_span(bytes(buf), 0, rows, sc, of, out, iout)
    decode_span(bytearray(buf), 0, rows, sc, of, out, iout)
    r4 = np.ascontiguousarray(rows[:, :4])
    encode_into(np.zeros(3), r4, sc, buf)
    get_raw(buf, 0, UINT16, False)
    value_at(buf, 0, UINT16, False, 1.0)
    cmd = np.array([[0, 0, UINT16, 0], [1, 2, UINT16, 0], [2, 4, UINT16, 0], [3, 6, UINT16, 0],
                    [4, 8, UINT16, 0], [5, 10, UINT16, 0]], dtype=np.int64)
    encode_command(0, 0, 0.0, 0.0, 0.0, 0.0, np.ones(4), cmd, np.ones(6), np.zeros(6),
                   np.zeros(12, dtype=np.uint8))
    inp = np.array([[k, 2 * k, UINT16, 0] for k in range(15)], dtype=np.int64)
    decode_frame(np.zeros(40, dtype=np.uint8), 9, inp, np.ones(15),
                 np.zeros(N_UNWRAP, dtype=np.int64), np.ones(4, dtype=np.int64), 1.0,
                 np.zeros(4), np.ones(2))
