"""Compiled whole-span register codec: the per-cycle fast path of
:mod:`brakebench.device.registers`.

A :class:`SpanCodec` compiles the signals of one block inside one contiguous span (say the
default map's 25-word input image) to a single ``struct.Struct`` - big-endian words, the
map's word orders as a fixed permutation of the words, int16/uint16/int32/uint32/float32,
scales applied in one compiled expression - so a whole block decodes or encodes in one call
instead of one call per signal. :class:`InputDecoder` does all input spans of a map at once
into one vector (``IN_CANON`` order), which ``unpack_inputs``, ``ModbusDevice`` and the
emulator use.

The map is an argument (anything with ``signals``, ``spans``, ``span_codec`` and lookup by
name, i.e. a :class:`~brakebench.device.regmap.RegisterMap`), so this module builds only on
:mod:`~brakebench.device.signals` and :mod:`~brakebench.device.codec`, and ``regmap`` imports
it at module level.

Contract: word for word and value for value the same as the per-signal ``encode_value`` /
``decode_value`` (tests/test_registers_codec.py checks it with hypothesis over every signal
and its full range); the per-signal path stays the reference and takes every value the
compiled path does not accept as a plain ``int``/``float``.
"""

from __future__ import annotations

import operator
import struct
from collections.abc import Iterable, Mapping, Sequence
from typing import TYPE_CHECKING

from .codec import _FLOAT_MAX, _encode, _make_codec
from .signals import DType, FaultBits, Inputs, RegisterMapError, Span, StatusBits, WordOrder

if TYPE_CHECKING:
    from .regmap import RegisterMap

_STRUCT_CODES = {
    DType.INT16: "h",
    DType.UINT16: "H",
    DType.INT32: "i",
    DType.UINT32: "I",
    DType.FLOAT32: "f",
}


class _Slow(Exception):
    """A value the compiled path does not take as is: use the per-signal codec."""


def _raise_slow():
    raise _Slow


class SpanCodec:
    """The signals of one block inside one span, compiled to a single ``struct.Struct``.

    ``decode(words)`` turns the span's words (``words[0]`` = address ``span.address``) into the
    engineering values of ``names`` in one ``struct`` call (plus one multiply per scaled
    signal); ``encode(values)`` does the reverse for a whole block, gaps as 0. Word order is a
    fixed permutation of the words (a low-word-first 32-bit signal swaps its pair), so any
    map can be expressed. Results are those of the per-signal ``encode_value`` /
    ``decode_value`` word for word (the test suite checks it over every signal's range);
    values the compiled path does not take as plain ``int``/``float`` (numpy scalars,
    strings, NaN, out of range, ...) go to the per-signal codec, which gives the same words
    or raises the same :class:`RegisterMapError`.
    """

    __slots__ = ("span", "block", "names", "signals", "_codecs", "_words", "_values", "_perm",
                 "_enc", "_scaled", "_post", "_fast_encode", "_fast_bytes")

    def __init__(self, regmap: RegisterMap, span: Span, block: str):
        end = span.address + span.count
        sig = [s for s in regmap.signals if s.unit_id == span.unit_id and s.block == block
               and span.address <= s.address and s.end <= end]
        self.span, self.block = span, block
        self.signals = tuple(sig)
        self.names = tuple(s.name for s in sig)
        self._codecs = tuple((s.address - span.address, _make_codec(s)) for s in sig)
        fmt, pos, perm = [">"], span.address, list(range(span.count))
        for s in sig:
            if s.address > pos:
                fmt.append(f"{2 * (s.address - pos)}x")
            fmt.append(_STRUCT_CODES[s.dtype])
            if s.words == 2 and s.word_order is WordOrder.LOW_FIRST:
                i = s.address - span.address
                perm[i], perm[i + 1] = i + 1, i
            pos = s.end
        if end > pos:
            fmt.append(f"{2 * (end - pos)}x")
        self._values = struct.Struct("".join(fmt))
        self._words = struct.Struct(f">{span.count}H")
        self._perm = None if perm == list(range(span.count)) else operator.itemgetter(*perm)
        self._enc = tuple((s.dtype is DType.FLOAT32, s.scale) for s in sig)
        self._scaled = tuple((i, s.scale) for i, s in enumerate(sig)
                             if s.dtype is not DType.FLOAT32 and s.scale != 1.0)
        self._post = self.pick_function(range(len(sig))) if self._scaled else None
        self._fast_encode = self._encode_function()
        self._fast_bytes = self._encode_function(to_bytes=True) if self._perm is None else None

    def _encode_function(self, to_bytes: bool = False):
        """The compiled half of :meth:`encode`: one generated function (values -> words) with
        the loop over the signals unrolled, each signal's dtype and scale fixed in its source;
        ``_Slow`` (or the error of ``round``/``struct``) for a value it does not take as is,
        exactly where the generic loop would (see :meth:`encode`)."""
        terms = []
        for i, (f32, sc) in enumerate(self._enc):
            v = f"v{i}"
            if f32:  # plain float/int in float32 range (NaN fails the comparison)
                terms.append(f"({v} if {v}.__class__ in _FI and -_M <= {v} <= _M else _slow())")
            elif sc == 1.0:  # int/bool as is, float rounded
                terms.append(f"({v} if {v}.__class__ in _IB else round({v}) "
                             f"if {v}.__class__ is float else _slow())")
            else:
                terms.append(f"(round({v} / {sc!r}) if {v}.__class__ in _FIB else _slow())")
        names = ", ".join(f"v{i}" for i in range(len(terms)))
        src = (f"def encode(values):\n"
               f"    {names}{',' if len(terms) == 1 else ''} = values\n"
               f"    return {'' if to_bytes else '_unpack('}_pack({', '.join(terms)})"
               f"{'' if to_bytes else ')'}\n")
        env = {"_FI": (float, int), "_IB": (int, bool), "_FIB": (float, int, bool),
               "_M": _FLOAT_MAX, "_slow": _raise_slow, "round": round, "float": float,
               "_pack": self._values.pack, "_unpack": self._words.unpack,
               "__builtins__": {}}
        exec(src, env)  # noqa: S102 - source built above from the map's dtypes and scales
        return env["encode"]

    def pick_function(self, indices: Iterable[int]):
        """A compiled ``raw -> tuple`` taking the values ``indices`` (positions in ``names``)
        from the raw ``struct`` tuple, scale applied (``raw * scale``, as ``decode_value``)."""
        sc = dict(self._scaled)
        parts = [f"v[{i}] * {sc[i]!r}" if i in sc else f"v[{i}]" for i in indices]
        return eval(f"lambda v: ({', '.join(parts)},)", {"__builtins__": {}})  # noqa: S307

    def decode_raw(self, words: Sequence[int]) -> tuple:
        """The span's words -> the raw ``struct`` tuple (no scale applied)."""
        try:
            w = words if self._perm is None else self._perm(words)
            return self._values.unpack(self._words.pack(*w))
        except (struct.error, TypeError, IndexError):
            raise RegisterMapError(
                f"unit {self.span.unit_id} @{self.span.address}: need {self.span.count} words "
                f"in 0..65535, got {list(words)!r}") from None

    def index(self, name: str) -> int:
        return self.names.index(name)

    def decode(self, words: Sequence[int]) -> tuple:
        """The span's words -> values in ``names`` order (ints stay int when scale is 1)."""
        raw = self.decode_raw(words)
        return raw if self._post is None else self._post(raw)

    def decode_raw_bytes(self, buf, offset: int = 0) -> tuple:
        """:meth:`decode_raw` of the span's words as they stand in ``buf`` from ``offset``."""
        if self._perm is not None:
            return self.decode_raw(self._words.unpack_from(buf, offset))
        return self._values.unpack_from(buf, offset)

    def decode_bytes(self, buf, offset: int = 0) -> tuple:
        """:meth:`decode` of the span's words as they stand in ``buf`` from ``offset``
        (big-endian, as in a Modbus PDU), without making the words."""
        raw = self.decode_raw_bytes(buf, offset)
        return raw if self._post is None else self._post(raw)

    def encode_bytes(self, values: Sequence[float | int]) -> bytes:
        """:meth:`encode` as the words' big-endian bytes (as in a Modbus PDU), without making
        the words where the generated path takes the values."""
        fast = self._fast_bytes
        if fast is not None and len(values) == len(self._enc):
            try:
                return fast(values)
            except (_Slow, ValueError, OverflowError, struct.error):
                pass
        return self._words.pack(*self.encode(values))

    def encode(self, values: Sequence[float | int]) -> list[int]:
        """Values in ``names`` order -> the span's words. Raises RegisterMapError.

        Plain ``float``/``int``/``bool`` values go through the generated function of
        :meth:`_encode_function` (float32 signals take ``float``/``int`` within float32's
        range; integer signals take ``int``/``bool`` as is and ``float`` rounded after the
        scale); anything else, and every value out of range, goes to the per-signal codec,
        which converts it or says what is wrong."""
        try:
            if len(values) != len(self._enc):
                raise _Slow
            words = self._fast_encode(values)  # range: struct.error; NaN/inf: round's errors
        except (_Slow, ValueError, OverflowError, struct.error):
            return self._encode_slow(values)
        return list(words) if self._perm is None else list(self._perm(words))

    def _encode_slow(self, values: Sequence[float | int]) -> list[int]:
        if len(values) != len(self._codecs):
            raise RegisterMapError(
                f"unit {self.span.unit_id} @{self.span.address}: need {len(self._codecs)} "
                f"values ({', '.join(self.names)}), got {len(values)}")
        out = [0] * self.span.count
        for (i, c), v in zip(self._codecs, values, strict=True):
            w = _encode(c, v)
            out[i] = w[0]
            if len(w) == 2:
                out[i + 1] = w[1]
        return out


#: The command as one vector: CommandBits word, heartbeat, four current magnitudes [A].
CMD_CANON = ("command", "heartbeat", *(f"brake{i}_current_cmd_a" for i in (1, 2, 3, 4)))
#: The inputs as one vector, in the order of :class:`Inputs`' constructor below.
IN_CANON = ("status", "faults", "heartbeat_echo", "sample_counter", "plant_time_us",
             *(f"encoder{i}_counts" for i in (1, 2, 3, 4)), "force_x_n", "force_y_n",
             *(f"brake{i}_current_a" for i in (1, 2, 3, 4)), "late_steps")


def _picker(idx: Sequence[int]):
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

    __slots__ = ("spans", "_pick", "single", "_single_fn")

    def __init__(self, layout):
        self.spans, self._pick = layout
        self.single = self.spans[0][3] if len(self.spans) == 1 else None
        if self.single is not None:
            self._single_fn = self.single.pick_function(self.single.index(n) for n in IN_CANON)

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
        return self._single_fn(self.single.decode_raw(words))

    def decode_single_bytes(self, buf, offset: int = 0) -> tuple:
        """:meth:`decode_single` of the span's words as they stand in ``buf`` from
        ``offset`` (big-endian, as in a Modbus reply)."""
        return self._single_fn(self.single.decode_raw_bytes(buf, offset))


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
