"""Whole-span register codec: the signals of one block inside one contiguous span, coded in
one call, the per-cycle path of :mod:`brakebench.device.registers`.

A :class:`SpanCodec` holds the tables of its span (:func:`~.kernels.codec.span_tables`: per
signal its byte offset, type, word and byte order, scale and offset) and codes a whole block
with one call of :func:`~.kernels.codec.decode_span` / :func:`~.kernels.codec.encode_span`,
the formulas of the per-signal codec, so the words are those of ``encode_value`` /
``decode_value`` by construction. :class:`InputDecoder` does all input spans of a map at once
into one vector (``IN_CANON`` order), which ``unpack_inputs``, ``ModbusDevice`` and the
emulator use.

The map is an argument (anything with ``signals``, ``spans``, ``span_codec`` and lookup by
name, i.e. a :class:`~brakebench.device.regmap.RegisterMap`), so this module builds only on
:mod:`~brakebench.device.signals` and :mod:`~brakebench.device.codec`, and ``regmap`` imports
it at module level.
"""

from __future__ import annotations

import operator
import struct
import threading
from collections.abc import Mapping, Sequence
from typing import Protocol

import numpy as np

from brakebench import jit

from .codec import _encode, _make_codec
from .kernels import codec as _k
from .signals import DType, FaultBits, Inputs, RegisterMapError, Signal, Span, StatusBits


class RegisterMap(Protocol):
    """What this module reads of a map (:class:`brakebench.device.regmap.RegisterMap` is one):
    its signals, its spans per block, a span's codec, a signal by name."""

    signals: tuple[Signal, ...]

    def spans(self, block: str) -> tuple[Span, ...]: ...

    def span_codec(self, span: Span, block: str) -> SpanCodec: ...

    def __getitem__(self, name: str) -> Signal: ...

#: the values the span's tables take as they are (anything else: the per-signal codec)
_PLAIN = frozenset({float, int, bool})
_decode_span, _encode_span = _k.decode_span, _k.encode_span
#: the kernels' entry points (brakebench.jit.entry_point: no type dispatch per call) by the
#: class of the buffer decoded (bytes, bytearray) and for the encoder; every other argument
#: has the same types in every span codec
_EP: dict = {}


def _entry(key, fn, args):
    """``fn`` on ``args`` now (compiled or loaded where it is not), and its entry point."""
    fn(*args)
    ep = _EP[key] = jit.entry_point(fn, args)
    return ep


class SpanCodec:
    """The signals of one block inside one span, coded in one call.

    ``decode(words)`` turns the span's words (``words[0]`` = address ``span.address``) into the
    engineering values of ``names`` (ints stay int when a signal's scale is 1);
    ``encode(values)`` does the reverse for a whole block, gaps as 0. Values the tables do
    not take as plain ``float``/``int``/``bool`` (numpy scalars, strings, NaN, out of range,
    ...) go to the per-signal codec, which gives the same words or raises the
    :class:`RegisterMapError` naming the signal.
    """

    __slots__ = ("span", "block", "names", "signals", "_codecs", "_words", "_rows",
                 "_scales", "_offsets", "_pick", "_n", "_tls")

    def __init__(self, regmap: RegisterMap, span: Span, block: str):
        end = span.address + span.count
        sig = [s for s in regmap.signals if s.unit_id == span.unit_id and s.block == block
               and span.address <= s.address and s.end <= end]
        self.span, self.block = span, block
        self.signals = tuple(sig)
        self.names = tuple(s.name for s in sig)
        self._codecs = tuple((s.address - span.address, _make_codec(s)) for s in sig)
        as_int = [c[6] for _, c in self._codecs]
        self._rows, self._scales, self._offsets = _k.span_tables(span.address, sig, as_int)
        #: Modbus registers are big-endian 16-bit words: the span's words <-> its bytes
        self._words = struct.Struct(f">{span.count}H")
        self._n = n = len(sig)
        #: the values from the decoder's two outputs (floats, then integers)
        self._pick = _picker([n + j if a else j for j, a in enumerate(as_int)])
        #: per thread (the emulator and a device may share a map): the kernels' arrays
        self._tls = threading.local()

    def _scratch(self) -> tuple:
        """This thread's (float outputs, integer outputs, values, bytes) arrays."""
        try:
            return self._tls.s
        except AttributeError:
            n = self._n
            s = self._tls.s = (np.empty(n), np.empty(n, dtype=np.int64), np.empty(n),
                               np.empty(2 * self.span.count, dtype=np.uint8))
            return s

    def index(self, name: str) -> int:
        return self.names.index(name)

    def _bad_words(self, words) -> RegisterMapError:
        return RegisterMapError(
            f"unit {self.span.unit_id} @{self.span.address}: need {self.span.count} words "
            f"in 0..65535, got {list(words)!r}")

    def decode(self, words: Sequence[int]) -> tuple:
        """The span's words -> values in ``names`` order (ints stay int when scale is 1)."""
        try:
            b = self._words.pack(*words)
        except (struct.error, TypeError):
            raise self._bad_words(words) from None
        return self.decode_bytes(b)

    def decode_bytes(self, buf, offset: int = 0) -> tuple:
        """:meth:`decode` of the span's words as they stand in ``buf`` from ``offset``
        (big-endian, as in a Modbus PDU), without making the words."""
        if len(buf) < offset + 2 * self.span.count:
            raise self._bad_words(bytes(buf[offset:]))
        out, iout, _, _ = self._scratch()
        ep = _EP.get(buf.__class__)
        if ep is not None:
            ep(buf, offset, self._rows, self._scales, self._offsets, out, iout)
        elif buf.__class__ is bytes or buf.__class__ is bytearray:
            _entry(buf.__class__, _decode_span,
                   (buf, offset, self._rows, self._scales, self._offsets, out, iout))
        else:
            _decode_span(buf, offset, self._rows, self._scales, self._offsets, out, iout)
        return self._pick(out.tolist() + iout.tolist())

    def _encode_buf(self, values: Sequence[float | int]):
        """The span's bytes of ``values``, or None where a value is not a plain number the
        tables take (then the per-signal codec decides)."""
        if len(values) != self._n or not _PLAIN.issuperset(map(type, values)):
            return None
        _, _, vals, buf = self._scratch()
        try:
            vals[:] = values
        except (OverflowError, ValueError):
            return None
        ep = _EP.get("encode")
        if ep is None:
            ep = _entry("encode", _encode_span, (vals, self._rows, self._scales, self._offsets,
                                                 buf.copy()))
        if ep(vals, self._rows, self._scales, self._offsets, buf):
            return None
        return buf

    def encode_bytes(self, values: Sequence[float | int]) -> bytes:
        """:meth:`encode` as the words' big-endian bytes (as in a Modbus PDU)."""
        buf = self._encode_buf(values)
        if buf is None:
            return self._words.pack(*self._encode_slow(values))
        return buf.tobytes()

    def encode(self, values: Sequence[float | int]) -> list[int]:
        """Values in ``names`` order -> the span's words. Raises RegisterMapError."""
        buf = self._encode_buf(values)
        if buf is None:
            return self._encode_slow(values)
        return list(self._words.unpack(buf))

    def _encode_slow(self, values: Sequence[float | int]) -> list[int]:
        if len(values) != len(self._codecs):
            raise RegisterMapError(
                f"unit {self.span.unit_id} @{self.span.address}: need {len(self._codecs)} "
                f"values ({', '.join(self.names)}), got {len(values)}")
        out = [0] * self.span.count
        for (i, c), v in zip(self._codecs, values, strict=True):
            w = _encode(c, v)
            out[i:i + len(w)] = w
        return out


#: The command as one vector: CommandBits word, heartbeat, four current magnitudes [A].
CMD_CANON = ("command", "heartbeat", *(f"brake{i}_current_cmd_a" for i in (1, 2, 3, 4)))
#: The inputs as one vector, in the order of :class:`Inputs`' constructor below.
IN_CANON = ("status", "faults", "heartbeat_echo", "sample_counter", "plant_time_us",
             *(f"encoder{i}_counts" for i in (1, 2, 3, 4)), "force_x_n", "force_y_n",
             *(f"brake{i}_current_a" for i in (1, 2, 3, 4)), "late_steps")


def _picker(idx: Sequence[int]):
    """``v`` -> the tuple of ``v[i]`` for ``i`` in ``idx``."""
    if not idx:
        return lambda v: ()
    if len(idx) == 1:
        (i,) = idx
        return lambda v: (v[i],)
    return operator.itemgetter(*idx)


def command_layout(m: RegisterMap):
    """Per command span (unit, start, codec, pick from the CMD_CANON vector), or None."""
    out, seen = [], []
    for sp in m.spans("command"):
        c = m.span_codec(sp, "command")
        if not set(c.names) <= set(CMD_CANON):
            return None
        seen += c.names
        out.append((sp.unit_id, sp.address, c, _picker([CMD_CANON.index(n) for n in c.names])))
    return tuple(out) if sorted(seen) == sorted(CMD_CANON) else None


def input_layout(m: RegisterMap):
    """(((unit, start, count, codec), ...), pick of IN_CANON from the concatenation), or None."""
    spans, names = [], []
    for sp in m.spans("input"):
        c = m.span_codec(sp, "input")
        spans.append((sp.unit_id, sp.address, sp.count, c))
        names += c.names
    if not set(IN_CANON) <= set(names):
        return None
    return tuple(spans), operator.itemgetter(*(names.index(n) for n in IN_CANON))


class InputDecoder:
    """The input spans of a map decoded in one pass to the ``IN_CANON`` vector.

    ``decode(blocks)`` takes ``{unit: (start, words)}`` exactly as read from
    ``regmap.input_spans()``; anything else (other starts or lengths) returns None, and the
    caller uses the per-signal path.
    """

    __slots__ = ("spans", "_pick", "single", "_single_pick")

    def __init__(self, layout):
        self.spans, self._pick = layout
        self.single = self.spans[0][3] if len(self.spans) == 1 else None
        if self.single is not None:
            self._single_pick = operator.itemgetter(*(self.single.index(n) for n in IN_CANON))

    def decode(self, blocks: Mapping[int, tuple[int, Sequence[int]]]) -> tuple | None:
        if len(blocks) != len(self.spans):
            return None
        vals: list = []
        for unit, start, count, codec in self.spans:
            b = blocks.get(unit)
            if b is None or b[0] != start or len(b[1]) != count:
                return None
            vals += codec.decode(b[1])
        return self._pick(vals)

    def decode_single(self, words: Sequence[int]) -> tuple:
        """One-span maps: the span's words -> the ``IN_CANON`` vector, in one pass."""
        return self._single_pick(self.single.decode(words))

    def decode_single_bytes(self, buf, offset: int = 0) -> tuple:
        """:meth:`decode_single` of the span's words as they stand in ``buf`` from
        ``offset`` (big-endian, as in a Modbus reply)."""
        return self._single_pick(self.single.decode_bytes(buf, offset))


_STATUS_CACHE: dict[int, StatusBits] = {}
_FAULTS_CACHE: dict[int, FaultBits] = {}


def inputs_exact(m: RegisterMap) -> bool:
    """True if the decoded vector already has the types Inputs wants (no int()/float())."""
    def ok(name: str, want_float: bool) -> bool:
        s = m[name]
        is_float = s.dtype is DType.FLOAT32 or s.scale != 1.0
        return is_float == want_float
    return all(ok(n, n.startswith(("force_", "brake"))) for n in IN_CANON)


def inputs_from_vector(v, exact: bool = True) -> Inputs:
    if not exact:
        v = tuple(float(x) if n.startswith(("force_", "brake")) else int(x)
                  for n, x in zip(IN_CANON, v, strict=True))
    st = _STATUS_CACHE.get(v[0])
    if st is None:
        st = _STATUS_CACHE.setdefault(v[0], StatusBits(int(v[0])))
    ft = _FAULTS_CACHE.get(v[1])
    if ft is None:
        ft = _FAULTS_CACHE.setdefault(v[1], FaultBits(int(v[1])))
    return Inputs(st, ft, v[2], v[3], v[4], (v[5], v[6], v[7], v[8]), (v[9], v[10]),
                  (v[11], v[12], v[13], v[14]), v[15])
