"""Per-signal encode/decode between engineering units and 16-bit register words.

Pure functions over one :class:`~brakebench.device.signals.Signal`: the reference that the
compiled whole-span codec (:mod:`brakebench.device.spancodec`) must match word for word.
``_make_codec`` precomputes a signal's coding parameters once; ``_encode`` / ``_decode`` take
them and are what :class:`~brakebench.device.regmap.RegisterMap` and the span codec call per
signal (internal to the device package).

The native signals (int16/uint16/int32/uint32/float32, big-endian bytes, no offset, float32 at
scale 1) take the fast path below, unchanged. Every other signal a profile can describe
(float64, bool, swapped bytes, an offset, a scaled float) takes the general path
:func:`_encode_any` / :func:`_decode_any` (codec kind 3).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable

from .signals import _INT_RANGE, ByteOrder, DType, RegisterMapError, Signal, WordOrder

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
    """A float signal's words for any raw float, NaN and inf included (fault injection only:
    :func:`encode_value` refuses non-finite values). NaN is the quiet NaN 0x7FC00000 (float64:
    0x7FF8000000000000). The value is the raw register value: scale and offset are not applied.
    """
    if signal.dtype is DType.FLOAT64:
        b = b"\x7f\xf8" + bytes(6) if math.isnan(value) else struct.pack(">d", value)
        return _order_words(signal, list(struct.unpack(">4H", b)))
    if signal.dtype is not DType.FLOAT32:
        raise RegisterMapError(f"{signal.name}: not a float32 signal")
    b = b"\x7f\xc0\x00\x00" if math.isnan(value) else _F32.pack(value)
    w0, w1 = _HH.unpack(b)
    if signal.byte_order is not ByteOrder.BIG:
        return _order_words(signal, [w0, w1])
    return [w0, w1] if signal.word_order is WordOrder.HIGH_FIRST else [w1, w0]


def counts_delta(prev: int, new: int) -> int:
    """Wrap-safe difference new - prev of two int32 encoder readings (|true delta| < 2**31)."""
    return ((new - prev + 2**31) % 2**32) - 2**31


def u32_delta(prev: int, new: int) -> int:
    """Wrap-safe forward difference of two uint32 counters (sample_counter, plant_time_us)."""
    return (new - prev) % 2**32


#: struct codes of the raw register value of each type (big-endian, most significant word first)
_RAW = {
    DType.INT16: struct.Struct(">h"),
    DType.UINT16: struct.Struct(">H"),
    DType.INT32: struct.Struct(">i"),
    DType.UINT32: struct.Struct(">I"),
    DType.FLOAT32: struct.Struct(">f"),
    DType.FLOAT64: struct.Struct(">d"),
}
_WORDS = {1: struct.Struct(">H"), 2: _HH, 4: struct.Struct(">4H")}
_FLOAT64_MAX = 1.7976931348623157e308


def is_native(s: Signal) -> bool:
    """True for the signals the fast path (and the compiled span codecs) code."""
    return (s.dtype in _INT_RANGE or (s.dtype is DType.FLOAT32 and s.scale == 1.0)) and (
        s.byte_order is ByteOrder.BIG and s.offset == 0.0)


def _order_words(s: Signal, words: list[int]) -> list[int]:
    """Most-significant-first words -> the signal's word and byte order (an involution)."""
    if s.word_order is WordOrder.LOW_FIRST:
        words.reverse()
    if s.byte_order is ByteOrder.SWAPPED:
        words = [((w & 0xFF) << 8) | (w >> 8) for w in words]
    return words


def _number(s: Signal, value) -> int | float:
    if value.__class__ is bool:
        return int(value)
    if not isinstance(value, int | float) or isinstance(value, bool):
        raise RegisterMapError(f"{s.name}: need a finite number, got {value!r}")
    value = float(value) if isinstance(value, float) else int(value)
    if value.__class__ is float and not math.isfinite(value):
        raise RegisterMapError(f"{s.name}: need a finite number, got {value!r}")
    return value


def _any_range_error(s: Signal, value) -> RegisterMapError:
    lo, hi = s.range
    return RegisterMapError(f"{s.name}: must be in [{lo:g}, {hi:g}] {s.unit}, got {value!r}"
                            .replace(" ,", ","))


def _encode_any(s: Signal, value) -> list[int]:
    """Engineering value -> words, for any signal (the general path)."""
    value = _number(s, value)
    if s.dtype is DType.BOOL:
        if value not in (0, 1):
            raise RegisterMapError(f"{s.name}: must be 0 or 1, got {value!r}")
        return [int(value)]
    try:
        if s.scale == 1.0 and s.offset == 0.0:
            raw = value
        elif s.offset == 0.0:
            raw = value / s.scale
        else:
            raw = (value - s.offset) / s.scale
        if not s.dtype.is_float:
            raw = raw if raw.__class__ is int else round(raw)
    except (OverflowError, ValueError):  # a raw count that overflows a float (or inf / nan)
        raise _any_range_error(s, value) from None
    if s.dtype.is_float:
        top = _FLOAT_MAX if s.dtype is DType.FLOAT32 else _FLOAT64_MAX
        if not -top <= raw <= top:
            raise _any_range_error(s, value)
    else:
        lo, hi = _INT_RANGE[s.dtype]
        if not lo <= raw <= hi:
            raise _any_range_error(s, value)
    b = _RAW[s.dtype].pack(raw)
    return _order_words(s, list(_WORDS[s.dtype.words].unpack(b)))


def _decode_any(s: Signal, words) -> int | float:
    """Words (in the signal's order) -> engineering value, for any signal."""
    if s.dtype is DType.BOOL:
        return 1 if words[0] else 0
    w = _order_words(s, list(words))
    raw = _RAW[s.dtype].unpack(_WORDS[s.dtype.words].pack(*w))[0]
    if s.scale == 1.0 and s.offset == 0.0:
        return raw
    return raw * s.scale + s.offset


def _make_codec(s: Signal) -> tuple:
    """Precomputed (kind, scale, raw_lo, raw_hi, high_first, name, unit) for fast coding.

    kind: 0 = 16-bit integer, 1 = 32-bit integer, 2 = float32, 3 = any other signal (the
    general path; the tuple then ends with the signal itself).
    """
    if not is_native(s):
        return (3, s.scale, 0, 0, s.word_order is WordOrder.HIGH_FIRST, s.name, s.unit, s)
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
    if kind == 3:
        return tuple(_encode_any(c[7], value))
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
    if kind == 3:
        return _decode_any(c[7], words[i:i + c[7].words])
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
