"""Per-signal encode/decode between engineering units and 16-bit register words.

Pure functions over one :class:`~brakebench.device.signals.Signal`: the reference that the
compiled whole-span codec (:mod:`brakebench.device.spancodec`) must match word for word.
``_make_codec`` precomputes a signal's coding parameters once; ``_encode`` / ``_decode`` take
them and are what :class:`~brakebench.device.regmap.RegisterMap` and the span codec call per
signal (internal to the device package).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable

from .signals import _INT_RANGE, DType, RegisterMapError, Signal, WordOrder

_F32 = struct.Struct(">f")
_HH = struct.Struct(">HH")
#: Largest finite float32; larger magnitudes do not encode.
_FLOAT_MAX = 3.4028234663852886e38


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
    """A float32 signal's words for any float, NaN and inf included (fault injection only:
    :func:`encode_value` refuses non-finite values). NaN is the quiet NaN 0x7FC00000."""
    if signal.dtype is not DType.FLOAT32:
        raise RegisterMapError(f"{signal.name}: not a float32 signal")
    b = b"\x7f\xc0\x00\x00" if math.isnan(value) else _F32.pack(value)
    w0, w1 = _HH.unpack(b)
    return [w0, w1] if signal.word_order is WordOrder.HIGH_FIRST else [w1, w0]


def counts_delta(prev: int, new: int) -> int:
    """Wrap-safe difference new - prev of two int32 encoder readings (|true delta| < 2**31)."""
    return ((new - prev + 2**31) % 2**32) - 2**31


def u32_delta(prev: int, new: int) -> int:
    """Wrap-safe forward difference of two uint32 counters (sample_counter, plant_time_us)."""
    return (new - prev) % 2**32


def _make_codec(s: Signal) -> tuple:
    """Precomputed (kind, scale, raw_lo, raw_hi, high_first, name, unit) for fast coding.

    kind: 0 = 16-bit integer, 1 = 32-bit integer, 2 = float32.
    """
    kind = 2 if s.dtype is DType.FLOAT32 else (0 if s.dtype.words == 1 else 1)
    lo, hi = _INT_RANGE.get(s.dtype, (0, 0))
    return (kind, s.scale, lo, hi, s.word_order is WordOrder.HIGH_FIRST, s.name, s.unit)


def _range_error(c: tuple, value) -> RegisterMapError:
    kind, scale, lo, hi = c[:4]
    elo, ehi = (-_FLOAT_MAX, _FLOAT_MAX) if kind == 2 else (lo * scale, hi * scale)
    return RegisterMapError(
        f"{c[5]}: must be in [{elo:g}, {ehi:g}] {c[6]}, got {value!r}".replace(" ,", ",")
    )


def _encode(c: tuple, value) -> tuple[int, ...]:
    kind, scale, lo, hi, high_first = c[:5]
    if value.__class__ is bool:
        value = int(value)
    if value.__class__ is not int and value.__class__ is not float:
        if not isinstance(value, int | float):
            raise RegisterMapError(f"{c[5]}: need a finite number, got {value!r}")
        value = float(value) if isinstance(value, float) else int(value)
    if value.__class__ is float and not math.isfinite(value):
        raise RegisterMapError(f"{c[5]}: need a finite number, got {value!r}")
    if kind == 2:
        if not -_FLOAT_MAX <= value <= _FLOAT_MAX:
            raise _range_error(c, value)
        w0, w1 = _HH.unpack(_F32.pack(value))
        return (w0, w1) if high_first else (w1, w0)
    try:
        raw = value if (scale == 1.0 and value.__class__ is int) else round(value / scale)
    except OverflowError:  # a finite value whose raw count overflows a float (1e306 / 0.001)
        raise _range_error(c, value) from None
    if not lo <= raw <= hi:
        raise _range_error(c, value)
    if kind == 0:
        return (raw & 0xFFFF,)
    w0, w1 = (raw >> 16) & 0xFFFF, raw & 0xFFFF
    return (w0, w1) if high_first else (w1, w0)


def _decode(c: tuple, words, i: int = 0) -> int | float:
    kind, scale, lo, hi, high_first = c[:5]
    if kind == 0:
        raw = words[i]
        if lo < 0 and raw & 0x8000:
            raw -= 0x10000
    else:
        w0, w1 = (words[i], words[i + 1]) if high_first else (words[i + 1], words[i])
        if kind == 2:
            return _F32.unpack(_HH.pack(w0, w1))[0]
        raw = (w0 << 16) | w1
        if lo < 0 and raw & 0x80000000:
            raw -= 0x100000000
    return raw if scale == 1.0 else raw * scale
