"""Per-signal encode/decode between engineering units and 16-bit register words.

The formulas are those of :mod:`brakebench.device.kernels.codec` (the one source of the
register codec, compiled where numba is); this module checks the values a caller hands in,
names the signal and its range when a value does not fit, and gives back Python ints where a
signal holds integers at scale 1. ``_make_codec`` precomputes a signal's coding parameters
once; ``_encode`` / ``_decode`` take them and are what
:class:`~brakebench.device.regmap.RegisterMap` and the rig layouts call per signal (internal
to the device package).
"""

from __future__ import annotations

import math
from collections.abc import Iterable

from brakebench import jit

from .kernels import codec as _k
from .signals import _INT_RANGE, ByteOrder, DType, RegisterMapError, Signal, WordOrder

#: Largest finite float32; larger magnitudes do not encode.
_FLOAT_MAX = _k.FLOAT32_MAX
_ew, _dw, _rw = _k.encode_words, _k.decode_words, _k.raw_words
_ik = jit.interpreted(_k)  # the integer formulas below, on Python ints
#: the kernels hand back numpy scalars where they run interpreted
_NUMPY_OUT = jit.is_interpreted(vars(_k))


_prepared = False


def prepare() -> None:
    """Load (or compile) the codec's kernels now, once per process, rather than between two
    requests of a device's first exchange (the first call of a compiled kernel loads it from
    numba's cache: about half a second)."""
    global _prepared
    if not _prepared:
        _k.warm_up()
        _prepared = True


def encode_value(signal: Signal, value: float | int) -> list[int]:
    """Engineering value -> register words. Raises RegisterMapError if it does not fit."""
    return list(_encode(_make_codec(signal), value))


def decode_value(signal: Signal, words: Iterable[int]) -> int | float:
    """Register words -> engineering value (ints stay int when scale is 1)."""
    w = list(words)
    if len(w) != signal.words or any(not 0 <= x <= 0xFFFF for x in w):
        raise RegisterMapError(f"{signal.name}: need {signal.words} words in 0..65535, got {w!r}")
    return _decode(_make_codec(signal), w)


#: Non-finite float32 payloads by code (inject_force_*_nonfinite): quiet NaN, +inf, -inf.
NONFINITE_F32 = {1: math.nan, 2: math.inf, 3: -math.inf}


def float32_words_unchecked(signal: Signal, value: float) -> list[int]:
    """A float signal's words for any raw float, NaN and inf included (fault injection only:
    :func:`encode_value` refuses non-finite values). NaN is the quiet NaN 0x7FC00000 (float64:
    0x7FF8000000000000). The value is the raw register value: scale and offset are not applied.
    """
    if signal.dtype not in (DType.FLOAT32, DType.FLOAT64):
        raise RegisterMapError(f"{signal.name}: not a float32 signal")
    c = _make_codec(signal)
    return [int(w) for w in _rw(float(value), c[0], c[3], c[4])[:c[5]]]


def counts_delta(prev: int, new: int) -> int:
    """Wrap-safe difference new - prev of two int32 encoder readings (|true delta| < 2**31)."""
    return _ik.count_step(0, prev, new)


def u32_delta(prev: int, new: int) -> int:
    """Wrap-safe forward difference of two uint32 counters (sample_counter, plant_time_us)."""
    return _ik.time_step(0, prev, new)


def is_native(s: Signal) -> bool:
    """True for the signals of the native maps' kinds: int16/uint16/int32/uint32 or float32 at
    scale 1, big-endian bytes, no offset (the span codecs take only these)."""
    return (s.dtype in _INT_RANGE or (s.dtype is DType.FLOAT32 and s.scale == 1.0)) and (
        s.byte_order is ByteOrder.BIG and s.offset == 0.0)


def _make_codec(s: Signal) -> tuple:
    """Precomputed (type code, scale, offset, low word first, bytes swapped, words, decodes to
    an int, name, unit, (lowest, highest) value for the range message, is a bit)."""
    as_int = (s.dtype in _INT_RANGE or s.dtype is DType.BOOL) and s.scale == 1.0 and (
        s.offset == 0.0)
    if is_native(s) and s.dtype is not DType.FLOAT32:
        lo, hi = _INT_RANGE[s.dtype]
        bounds = (lo * s.scale, hi * s.scale)
    else:
        bounds = s.range
    return (_k.CODES[s.dtype], float(s.scale), float(s.offset),
            s.words > 1 and s.word_order is WordOrder.LOW_FIRST,
            s.byte_order is ByteOrder.SWAPPED, s.words, as_int, s.name, s.unit, bounds,
            s.dtype is DType.BOOL)


def _range_error(c: tuple, value) -> RegisterMapError:
    lo, hi = c[9]
    return RegisterMapError(
        f"{c[7]}: must be in [{lo:g}, {hi:g}] {c[8]}, got {value!r}".replace(" ,", ","))


def _encode(c: tuple, value) -> tuple[int, ...]:
    """Engineering value -> the signal's words (RegisterMapError naming what is wrong)."""
    if value.__class__ is not float:
        if value.__class__ is bool:
            value = int(value)
        elif value.__class__ is not int:
            if not isinstance(value, int | float) or isinstance(value, bool):
                raise RegisterMapError(f"{c[7]}: need a finite number, got {value!r}")
            value = float(value) if isinstance(value, float) else int(value)
    if value.__class__ is float and not math.isfinite(value):
        raise RegisterMapError(f"{c[7]}: need a finite number, got {value!r}")
    if c[10] and value != 0 and value != 1:
        raise RegisterMapError(f"{c[7]}: must be 0 or 1, got {value!r}")
    try:
        ok, w0, w1, w2, w3 = _ew(float(value), c[0], c[1], c[2], c[3], c[4])
    except OverflowError:  # an int beyond any float
        ok = False
    if not ok:
        raise _range_error(c, value)
    n = c[5]
    if _NUMPY_OUT:
        w0, w1, w2, w3 = int(w0), int(w1), int(w2), int(w3)
    return (w0,) if n == 1 else (w0, w1) if n == 2 else (w0, w1, w2, w3)


def _decode(c: tuple, words, i: int = 0) -> int | float:
    """The signal's words (``words[i:i + words]``) -> its engineering value."""
    n = c[5]
    if n == 1:
        v = _dw(words[i], 0, 0, 0, c[0], c[1], c[2], c[3], c[4])
    elif n == 2:
        v = _dw(words[i], words[i + 1], 0, 0, c[0], c[1], c[2], c[3], c[4])
    else:
        v = _dw(words[i], words[i + 1], words[i + 2], words[i + 3], c[0], c[1], c[2], c[3],
                c[4])
    if c[6]:
        return int(v)
    return float(v) if _NUMPY_OUT else v
