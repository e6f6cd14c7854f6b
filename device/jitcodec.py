"""The cycle's FC23 codec as compiled calls: the command's values into the request's bytes,
the reply's bytes into a :class:`~brakebench.device.protocol.SensorFrame`.

:meth:`brakebench.device.modbus.ModbusDevice.exchange` does this once per cycle. In Python it
is the command's clamp (``_command_vector``), the span codec's encode
(``SpanCodec.encode_bytes``), its decode (``InputDecoder.decode_single_bytes``) and the
counts' and plant time's unwrapping (``_frame_from``): some forty small Python operations, each
slow after the loop's sleep, when code and data come back through cold caches. Here each
direction is one call:

* :func:`encode_command`: the command's values clamped as ``_command_vector`` clamps them (a
  current that is not finite refused, as there), and
  the span's words written as big-endian bytes (int16/uint16/int32/uint32/float32, either
  word order, scale: the words the span codec writes);
* :func:`decode_frame`: the input span's values read from the reply as the span codec reads
  them, the encoder counts and the plant time unwrapped as ``_frame_from`` unwraps them, and
  the frame's values as one tuple.

Each is the same operations on the same numbers as the Python code;
``tests/test_device_jitcodec.py`` checks request bytes and frames bit for bit. A command value
the encoder does not take (out of its signal's range, not finite) makes :func:`encode_command`
return 1 before writing; the caller then encodes it in Python, which says what is wrong.

The tables (:func:`layout`) and the byte helpers (:func:`get_raw`, :func:`encode_into`) are
the emulator's too (:mod:`brakebench.emulator.jitreply` encodes the inputs and decodes the
command with them).
"""

from __future__ import annotations

import math

import numpy as np

from .codec import _FLOAT_MAX
from .signals import DType, WordOrder
from .spancodec import CMD_CANON, IN_CANON

try:  # numba is optional: without it the Python codec runs everywhere
    import numba
except ImportError:  # pragma: no cover - exercised on hosts without numba
    numba = None

__all__ = ["DeviceCodec", "available", "decode_frame", "encode_command", "encode_into",
           "entry_point", "get_raw", "layout", "where"]

#: dtype codes of the layout
CODES = {DType.INT16: 0, DType.UINT16: 1, DType.INT32: 2, DType.UINT32: 3, DType.FLOAT32: 4}


def available() -> bool:
    return numba is not None


def _njit(fn):
    if numba is None:
        return fn
    return numba.njit(cache=True, nogil=True, error_model="numpy")(fn)


def entry_point(fn, args):
    """What to call for the compiled function ``fn`` on ``args``: its overload's own entry
    point where one matches their types exactly, else ``fn`` (numba's dispatcher).

    The dispatcher looks the overload up from the argument types on every call (~0.2 µs an
    argument); the arrays keep their types, so it is looked up once. The entry point checks
    nothing about an array's type, hence the exact match."""
    ov = fn.overloads.get(tuple(numba.typeof(a) for a in args))
    return ov.entry_point if ov is not None else fn


def where(codec, s) -> tuple[int, int, int]:
    """Signal ``s`` of ``codec``'s span: (byte offset in the span, dtype code, low word
    first)."""
    return (2 * (s.address - codec.span.address), CODES[s.dtype],
            int(s.words == 2 and s.word_order is WordOrder.LOW_FIRST))


def layout(codec, names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray, int]:
    """The encoder's tables for ``codec`` (a :class:`~brakebench.device.spancodec.SpanCodec`
    over a span that holds exactly the signals ``names``): per signal, (index in ``names``,
    byte offset in the span, dtype code, low word first) and its scale; and the span's bytes."""
    rows = [(names.index(s.name), *where(codec, s)) for s in codec.signals]
    return (np.array(rows, dtype=np.int64),
            np.array([float(s.scale) for s in codec.signals], dtype=np.float64),
            2 * codec.span.count)


def read_layout(codec, names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """The decoder's tables for the values ``names`` of ``codec``'s span (any other signals
    of the span are not read): per name, (its index, byte offset in the span, dtype code, low
    word first) and its scale."""
    sig = [codec.signals[codec.index(n)] for n in names]
    return (np.array([(k, *where(codec, s)) for k, s in enumerate(sig)], dtype=np.int64),
            np.array([float(s.scale) for s in sig], dtype=np.float64))


@_njit
def get_raw(pdu, at, code, low_first):
    """The raw value of dtype ``code`` at byte ``at`` of ``pdu`` (big-endian words)."""
    if code <= 1:
        u = (np.int64(pdu[at]) << 8) | np.int64(pdu[at + 1])
        return float(u - 65536 if code == 0 and u >= 32768 else u)
    hi = (np.int64(pdu[at]) << 8) | np.int64(pdu[at + 1])
    lo = (np.int64(pdu[at + 2]) << 8) | np.int64(pdu[at + 3])
    if low_first:
        hi, lo = lo, hi
    u = (hi << 16) | lo
    if code == 4:
        return float(np.array([u], dtype=np.uint32).view(np.float32)[0])
    return float(u - 4294967296 if code == 2 and u >= 2147483648 else u)


@_njit
def _put(buf, at, u, nbytes, low_first):
    """The unsigned ``u`` as ``nbytes`` big-endian bytes at ``at`` (a 32-bit value with its
    low word first if ``low_first``)."""
    if nbytes == 2:
        buf[at] = (u >> 8) & 0xFF
        buf[at + 1] = u & 0xFF
        return
    hi, lo = (u >> 16) & 0xFFFF, u & 0xFFFF
    if low_first:
        hi, lo = lo, hi
    buf[at] = hi >> 8
    buf[at + 1] = hi & 0xFF
    buf[at + 2] = lo >> 8
    buf[at + 3] = lo & 0xFF


@_njit
def encode_into(vals, rows, scales, buf):
    """The span's words of the values ``vals`` (indexed by ``rows[:, 0]``; tables of
    :func:`layout`) as big-endian bytes into ``buf`` (gaps zero), as the span codec encodes
    them: an integer signal takes ``round(value / scale)``, half to even. Returns 0, or 1
    (nothing written) for a value its signal does not take: not finite, out of range."""
    n = rows.shape[0]
    for j in range(n):  # check every value first: nothing written unless all encode
        v = vals[rows[j, 0]]
        code = rows[j, 2]
        if code == 4:
            if not -_FLOAT_MAX <= v <= _FLOAT_MAX:
                return 1
        else:
            x = np.rint(v) if scales[j] == 1.0 else np.rint(v / scales[j])
            if not math.isfinite(x):
                return 1
            if code == 0:
                lo, hi = -32768.0, 32767.0
            elif code == 1:
                lo, hi = 0.0, 65535.0
            elif code == 2:
                lo, hi = -2147483648.0, 2147483647.0
            else:
                lo, hi = 0.0, 4294967295.0
            if not lo <= x <= hi:
                return 1
    buf[:] = 0
    for j in range(n):
        v = vals[rows[j, 0]]
        at, code, low_first = rows[j, 1], rows[j, 2], rows[j, 3] != 0
        if code == 4:
            u = np.int64(np.array([v], dtype=np.float32).view(np.uint32)[0])
            _put(buf, at, u, 4, low_first)
            continue
        x = np.int64(np.rint(v) if scales[j] == 1.0 else np.rint(v / scales[j]))
        if code == 0:
            _put(buf, at, x & 0xFFFF, 2, False)
        elif code == 1:
            _put(buf, at, x, 2, False)
        else:
            _put(buf, at, x & 0xFFFFFFFF, 4, low_first)
    return 0


@_njit
def _clamp(c, m):
    """min(max(c, 0.0), m) with Python's semantics (NaN stays NaN, -0.0 stays -0.0), except
    that ±inf stays itself: a current that is not finite is refused (:func:`encode_into`
    returns 1 and the Python codec says why), never clamped to the limit."""
    if not math.isfinite(c):
        return c
    x = 0.0 if 0.0 > c else c
    return m if m < x else x


@_njit
def encode_command(bits, heartbeat, c0, c1, c2, c3, cmax, rows, scales, vals, buf):
    """``ModbusDevice._command_vector`` and the span codec's ``encode_bytes``: the command
    word ``bits``, the heartbeat (its low 16 bits) and the four currents [A] clamped to
    ``[0, cmax[i]]``, in ``CMD_CANON`` order into ``vals``, then :func:`encode_into` ``buf``.
    Returns :func:`encode_into`'s code."""
    vals[0] = bits
    vals[1] = heartbeat & 0xFFFF
    vals[2] = _clamp(c0, cmax[0])
    vals[3] = _clamp(c1, cmax[1])
    vals[4] = _clamp(c2, cmax[2])
    vals[5] = _clamp(c3, cmax[3])
    return encode_into(vals, rows, scales, buf)


@_njit
def _value(pdu, offset, rows, scales, k):
    """Value ``k`` of the read layout as the span codec decodes it: the raw integer, times
    its scale where that is not 1; a float32 as it is."""
    x = get_raw(pdu, offset + rows[k, 1], rows[k, 2], rows[k, 3] != 0)
    if rows[k, 2] != 4 and scales[k] != 1.0:
        return x * scales[k]
    return x


@_njit
def decode_frame(pdu, offset, rows, scales, st, sign, scale, off, fs):
    """``InputDecoder.decode_single_bytes`` and ``ModbusDevice._frame_from``: the ``IN_CANON``
    values of the input span from byte ``offset`` of ``pdu`` (tables of :func:`read_layout`),
    the encoder counts and the plant time unwrapped in ``st`` (:data:`N_UNWRAP`: have a
    previous frame, the four previous counts, the four unwrapped counts, the previous raw plant
    time, the unwrapped plant time [µs]), then ``θB = sign·counts·scale + off`` and ``F =
    force·fs``. Returns the :class:`SensorFrame`'s fields as one tuple."""
    status = np.int64(_value(pdu, offset, rows, scales, 0))
    faults = np.int64(_value(pdu, offset, rows, scales, 1))
    echo = np.int64(_value(pdu, offset, rows, scales, 2))
    counter = np.int64(_value(pdu, offset, rows, scales, 3))
    time_raw = np.int64(_value(pdu, offset, rows, scales, 4))
    first = st[0] == 0
    for i in range(4):
        raw = np.int64(_value(pdu, offset, rows, scales, 5 + i))
        if first:
            st[5 + i] = raw
        else:  # counts_delta: wrap-safe int32 difference
            st[5 + i] += ((raw - st[1 + i] + 0x80000000) & 0xFFFFFFFF) - 0x80000000
        st[1 + i] = raw
    if first:
        st[10] = time_raw
    else:  # u32_delta
        st[10] += (time_raw - st[9]) & 0xFFFFFFFF
    st[9] = time_raw
    st[0] = 1
    fx = _value(pdu, offset, rows, scales, 9)
    fy = _value(pdu, offset, rows, scales, 10)
    return ((float(sign[0] * st[5]) * scale + off[0], float(sign[1] * st[6]) * scale + off[1],
             float(sign[2] * st[7]) * scale + off[2], float(sign[3] * st[8]) * scale + off[3]),
            (fx * fs[0], fy * fs[1]), status, faults, counter, float(st[10]) * 1e-6, echo,
            (_value(pdu, offset, rows, scales, 11), _value(pdu, offset, rows, scales, 12),
             _value(pdu, offset, rows, scales, 13), _value(pdu, offset, rows, scales, 14)))


N_UNWRAP = 11  #: ``st`` of :func:`decode_frame`


class DeviceCodec:
    """The compiled codec of one device: its tables, the unwrapping state and the two calls.

    ``encode(bits, heartbeat, c0, c1, c2, c3, body)`` writes the command's span into ``body``
    (a uint8 array) and returns 0, or 1 where the Python codec must encode it;
    ``decode(pdu, offset)`` returns the frame's fields (a tuple in ``SensorFrame`` order)."""

    __slots__ = ("_crow", "_cscale", "_body_bytes", "_cmax", "_cvals", "_irow", "_iscale",
                 "_reply_bytes", "st", "_sign", "_scale", "_off", "_fs", "_enc", "_dec")

    def __init__(self, cmd_codec, in_codec, profile, scale: float):
        self._crow, self._cscale, self._body_bytes = layout(cmd_codec, CMD_CANON)
        self._cmax = np.array([float(m) for m in profile.current_max_a], dtype=np.float64)
        self._cvals = np.zeros(len(CMD_CANON))
        self._irow, self._iscale = read_layout(in_codec, IN_CANON)
        self._reply_bytes = 9 + 2 * in_codec.span.count  # MBAP, function, byte count, words
        self.st = np.zeros(N_UNWRAP, dtype=np.int64)
        self._sign = np.array([int(s) for s in profile.encoder_sign], dtype=np.int64)
        self._scale = float(scale)
        self._off = np.array([float(o) for o in profile.encoder_offset_rad], dtype=np.float64)
        self._fs = np.array([float(f) for f in profile.force_scale], dtype=np.float64)
        self._enc = self._dec = None

    def prepare(self) -> None:
        """Compile (or load from numba's cache) and look up both calls now, so that the first
        cycle does not (a load from the cache takes ~0.7 s)."""
        if self._enc is None:
            self._enc = _resolve(encode_command, (
                0, 0, 0.0, 0.0, 0.0, 0.0, self._cmax, self._crow, self._cscale, self._cvals,
                np.zeros(self._body_bytes, dtype=np.uint8)), copy=10)
        if self._dec is None:
            self._dec = _resolve(decode_frame, (
                np.zeros(self._reply_bytes, dtype=np.uint8), 9, self._irow, self._iscale,
                self.st, self._sign, self._scale, self._off, self._fs), copy=4)

    def reset(self) -> None:
        """Forget the previous frame (a new connection: the next counts start afresh)."""
        self.st[:] = 0

    def encode(self, bits: int, heartbeat: int, c0, c1, c2, c3, body: np.ndarray) -> int:
        if self._enc is None:
            self.prepare()
        return self._enc(bits, heartbeat, c0, c1, c2, c3, self._cmax, self._crow,
                         self._cscale, self._cvals, body)

    def decode(self, pdu: np.ndarray, offset: int) -> tuple:
        if self._dec is None:
            self.prepare()
        return self._dec(pdu, offset, self._irow, self._iscale, self.st, self._sign,
                         self._scale, self._off, self._fs)


def _resolve(fn, args: tuple, copy: int):
    """:func:`entry_point` of ``fn`` for ``args``, compiled first where it is not (on a copy of
    ``args[copy]``, the array it writes)."""
    f = entry_point(fn, args)
    if f is fn:
        fn(*args[:copy], args[copy].copy(), *args[copy + 1:])
        f = entry_point(fn, args)
    return f


def warm_up() -> None:
    """Compile (or load from numba's cache) both calls for the default map now, not in the
    first cycle."""
    if not available():
        return
    from .modbus import ModbusDevice

    d = ModbusDevice("127.0.0.1", 502)
    if d._jit is None:
        raise RuntimeError("jitcodec.warm_up: the default map has no compiled codec")
    d._jit.prepare()


if __name__ == "__main__":  # `python -m brakebench.device.jitcodec`: fill numba's cache
    import time as _time

    _t = _time.perf_counter()
    warm_up()
    print(f"brakebench.device.jitcodec: {'compiled' if available() else 'numba not installed'}"
          f" in {_time.perf_counter() - _t:.1f} s")
