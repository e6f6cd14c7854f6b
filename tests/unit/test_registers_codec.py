"""The whole-span codec (device/spancodec.py: one call of the register codec's kernels per
span) is the per-signal codec (device/codec.py) signal by signal: the tables it builds (byte
offsets, word orders, gaps, the values it hands to the per-signal path) and the types it gives.

Bit-identical means: the same words, and the same values with the same types (floats compared
by their bytes, so NaN payloads and -0.0 count), or the same RegisterMapError message.
"""

from __future__ import annotations

import math
import struct
from functools import partial

import numpy as np
import pytest
from brakebench.control.design import load_design
from brakebench.device import registers as R
from brakebench.device.modbus import ModbusDevice
from brakebench.device.profile import load_profile
from brakebench.device.protocol import BrakeCommand, DeviceError
from brakebench.device.signals import _INT_RANGE
from hypothesis import given, settings
from hypothesis import strategies as st
from support.codec import RecordingLink, same, words_for

S, A, D, W = R.Signal, R.Access, R.DType, R.WordOrder
LOW = W.LOW_FIRST
#: Every type, both word orders, scales, gaps, and a register of another block in a gap.
EXOTIC = R.RegisterMap("exotic", [
    S("a", 5, 0, D.INT16, A.R, 0.01),
    S("b", 5, 2, D.INT32, A.R, word_order=LOW),
    S("c", 5, 4, D.FLOAT32, A.R, word_order=LOW),
    S("d", 5, 6, D.UINT32, A.R, 0.5, word_order=LOW),
    S("e", 5, 8, D.FLOAT32, A.R),
    S("h", 5, 10, D.UINT16, A.W, block="command"),
    S("f", 5, 11, D.UINT16, A.R),
    S("g", 5, 12, D.UINT32, A.R, 0.001),
    S("i", 5, 14, D.INT32, A.R, 2.0),
    S("j", 6, 3, D.INT16, A.R),
])
UNITS = load_profile({"unit_ids": {"1": 9}}).regmap()
MAPS = [R.DEFAULT_MAP, R.SPLIT_MAP, EXOTIC, UNITS]
SPANS = [(m, sp, blk) for m in MAPS[:3] for blk in ("command", "input", "config", "test")
         for sp in m.spans(blk)]


def value_for(sig: R.Signal):
    odd = st.sampled_from([math.nan, math.inf, -math.inf, "1", None, np.int64(3),
                           np.float64(0.5), True, False, 1e300, -1e300])
    if sig.dtype is D.FLOAT32:
        return st.one_of(st.floats(width=32), st.floats(), st.integers(-(10**40), 10**40), odd)
    lo, hi = _INT_RANGE[sig.dtype]
    raw = st.integers(lo - 2, hi + 2)
    eng = raw.map(lambda r: r * sig.scale) if sig.scale != 1.0 else raw
    elo, ehi = lo * sig.scale, hi * sig.scale
    span = (ehi - elo) * 0.01 + 1
    return st.one_of(eng, st.floats(elo - span, ehi + span), st.integers(lo - 2, hi + 2), odd)


def _outcome(fn):
    try:
        return ("ok", fn())
    except R.RegisterMapError as exc:
        return ("error", str(exc))


@pytest.mark.parametrize("regmap,span,block", SPANS,
                         ids=lambda x: getattr(x, "name", None) or str(x))
@settings(max_examples=40)
@given(data=st.data())
def test_span_decode_is_the_per_signal_decode(regmap, span, block, data) -> None:
    codec = regmap.span_codec(span, block)
    words = data.draw(words_for(span.count))
    ref = [R.decode_value(s, words[s.address - span.address:s.end - span.address])
           for s in codec.signals]
    assert same(list(codec.decode(words)), ref)


@pytest.mark.parametrize("regmap,span,block", SPANS,
                         ids=lambda x: getattr(x, "name", None) or str(x))
@settings(max_examples=40)
@given(data=st.data())
def test_span_encode_is_the_per_signal_encode(regmap, span, block, data) -> None:
    codec = regmap.span_codec(span, block)
    values = [data.draw(value_for(s)) for s in codec.signals]

    def ref():
        out = [0] * span.count
        for s, v in zip(codec.signals, values, strict=True):
            i = s.address - span.address
            out[i:i + s.words] = R.encode_value(s, v)
        return out

    assert _outcome(lambda: codec.encode(values)) == _outcome(ref)


@pytest.mark.parametrize("regmap,span,block", SPANS,
                         ids=lambda x: getattr(x, "name", None) or str(x))
@settings(max_examples=40)
@given(data=st.data())
def test_span_bytes_are_the_words_bytes(regmap, span, block, data) -> None:
    """decode_bytes / encode_bytes (the emulator's FC23 lane) are decode / encode of the
    words those bytes hold, errors included."""
    codec = regmap.span_codec(span, block)
    words = data.draw(words_for(span.count))
    buf = b"\x17\x32" + struct.pack(f">{span.count}H", *words)
    assert same(list(codec.decode_bytes(buf, 2)), list(codec.decode(words)))
    values = [data.draw(value_for(s)) for s in codec.signals]
    assert _outcome(lambda: codec.encode_bytes(values)) == _outcome(
        lambda: struct.pack(f">{span.count}H", *codec.encode(values)))


def test_span_codec_word_order_gaps_and_lengths() -> None:
    (sp, sp6) = EXOTIC.spans("input")
    codec = EXOTIC.span_codec(sp, "input")
    assert codec.names == ("a", "b", "c", "d", "e", "f", "g", "i")  # not the command register h
    words = codec.encode([-1.5, 0x12345678, 1.5, 7.0, -2.0, 9, 1.0, -4.0])
    assert words[2:4] == [0x5678, 0x1234]  # low word first
    assert words[1] == 0 and words[10] == 0  # gaps (and the other block's register) are 0
    assert words[12:14] == [0, 1000]
    with pytest.raises(R.RegisterMapError, match="need 8 values"):
        codec.encode([1, 2, 3])
    with pytest.raises(R.RegisterMapError, match="need 16 words"):
        codec.decode([0] * 15)
    with pytest.raises(R.RegisterMapError, match="need 16 words"):
        codec.decode([70000] + [0] * 15)
    assert EXOTIC.input_decoder() is None  # no Inputs in this map: unpack_inputs is generic


@pytest.mark.parametrize("regmap", [R.DEFAULT_MAP, R.SPLIT_MAP, UNITS], ids=lambda m: m.name)
@settings(max_examples=60)
@given(enable=st.booleans(), reset=st.booleans(), hb=st.integers(-5, 70000),
       cur=st.lists(st.one_of(st.floats(-1, 70), st.floats(), st.integers(-2, 70000),
                              st.sampled_from([np.float64(0.25), "x"])), min_size=4, max_size=4))
def test_pack_command_is_the_generic_one(regmap, enable, reset, hb, cur) -> None:
    cmd = R.Command(enable, hb, tuple(cur), reset)
    assert _outcome(lambda: R.pack_command(cmd, regmap)) == _outcome(
        lambda: R.pack_command_generic(cmd, regmap))


@pytest.mark.parametrize("regmap", [R.DEFAULT_MAP, R.SPLIT_MAP, UNITS], ids=lambda m: m.name)
@settings(max_examples=60)
@given(data=st.data())
def test_unpack_inputs_is_the_generic_one(regmap, data) -> None:
    assert regmap.input_decoder() is not None
    blocks = {sp.unit_id: (sp.address, data.draw(words_for(sp.count)))
              for sp in regmap.input_spans()}
    fast, ref = R.unpack_inputs(blocks, regmap), R.unpack_inputs_generic(blocks, regmap)
    for f in R.Inputs.__slots__:
        assert same(getattr(fast, f), getattr(ref, f)), f
    assert type(fast.status) is R.StatusBits and type(fast.faults) is R.FaultBits


def test_unpack_inputs_other_blocks_take_the_generic_path() -> None:
    (sp,) = R.DEFAULT_MAP.input_spans()
    words = R.DEFAULT_MAP.span_codec(sp, "input").encode(
        [1, 0, 7, 0, 5, 1000, 0.1, 0.2, 0.3, 0.4, -1, 2, -3, 4, 1.5, -2.5])
    wider = {sp.unit_id: (sp.address - 1, [0, *words, 0])}  # covers the span: still decodes
    assert R.unpack_inputs(wider) == R.unpack_inputs({sp.unit_id: (sp.address, words)})
    with pytest.raises(R.RegisterMapError, match="not in the blocks read"):
        R.unpack_inputs({sp.unit_id: (sp.address, words[:-1])})


DESIGN = load_design("after")


@pytest.mark.parametrize("spec", [None, {"encoder_sign": [1, -1, 1, -1],
                                         "encoder_offset_rad": [0.1, 0, -0.2, 3],
                                         "force_scale": [2.0, -1.0]}])
@settings(max_examples=25)
@given(frames=st.lists(st.data(), min_size=1, max_size=6))
def test_device_frame_words_is_the_generic_frame(spec, frames) -> None:
    prof = load_profile(spec, DESIGN.limits)
    fast, ref = (ModbusDevice("127.0.0.1", 1, prof) for _ in range(2))
    (sp,) = fast.regmap.input_spans()
    for data in frames:
        words = data.draw(words_for(sp.count))
        a = fast._frame_words(words)
        b = ref._frame({sp.unit_id: (sp.address, words)})
        for f in a.__slots__:
            assert same(getattr(a, f), getattr(b, f)), f
    with pytest.raises(DeviceError, match="cannot decode"):
        fast._frame_words(words[:-1])


@pytest.mark.parametrize("spec", [None, {"encoder_sign": [1, -1, 1, -1],
                                         "current_max_a": [1, 2, 0.5, 65],
                                         "force_scale": [2.0, -1.0]}])
@settings(max_examples=25)
@given(steps=st.lists(st.tuples(
    st.data(), st.booleans(), st.booleans(), st.integers(0, 70000),
    st.lists(st.one_of(st.floats(-5, 5), st.floats(), st.integers(-3, 10)), min_size=4,
             max_size=4)), min_size=1, max_size=5))
def test_device_exchange_in_bytes_is_the_words_exchange(spec, steps) -> None:
    """The cycle's exchange with the command encoded to bytes and the reply decoded from them
    sends the same bytes and gives the same frames as the words path, errors included."""
    prof = load_profile(spec, DESIGN.limits)
    fast, ref = (ModbusDevice("127.0.0.1", 1, prof) for _ in range(2))
    assert fast._bytes_path
    ref._bytes_path, ref._jit = False, None  # the words path, decoded in Python
    (sp,) = fast.regmap.input_spans()
    for data, enable, reset, hb, cur in steps:
        reply = data.draw(words_for(sp.count))
        fast._link = RecordingLink(reply, fast._cmd_codec.span.count)
        ref._link = RecordingLink(reply)
        cmd = BrakeCommand(tuple(cur), hb, enable, reset)
        a, b = _outcome(partial(fast.exchange, cmd)), _outcome(partial(ref.exchange, cmd))
        assert a[0] == b[0]
        assert fast._link.sent == ref._link.sent
        if a[0] == "ok":
            for f in a[1].__slots__:
                assert same(getattr(a[1], f), getattr(b[1], f)), f


@given(enable=st.booleans(), reset=st.booleans(), hb=st.integers(0, 70000),
       cur=st.lists(st.one_of(st.floats(-5, 5), st.floats(), st.integers(-3, 10)),
                    min_size=4, max_size=4))
def test_device_command_words_is_the_generic_clamp_and_pack(enable, reset, hb, cur) -> None:
    dev = ModbusDevice("127.0.0.1", 1, load_profile({"current_max_a": [1, 2, 0.5, 65]}))
    cmd = BrakeCommand(tuple(cur), hb, enable, reset)
    limit = dev.profile.current_max_a
    bad = [i for i, c in enumerate(cur) if not math.isfinite(c)]
    if bad:  # NaN and ±inf are refused naming the first such brake, never clamped
        assert _outcome(lambda: dev._command_words(cmd)) == (
            "error", f"brake{bad[0] + 1}_current_cmd_a: need a finite number, got {cur[bad[0]]!r}")
        return
    clamped = tuple(min(max(float(c), 0.0), limit[i]) for i, c in enumerate(cur))
    assert _outcome(lambda: dev._command_words(cmd)) == _outcome(
        lambda: R.pack_command_generic(R.Command(enable, hb, clamped, reset), dev.regmap))


def test_nonfinite_float32_words() -> None:
    for name in ("force_x_n", "force_y_n"):
        sig = R.DEFAULT_MAP[name]
        for code, v in R.NONFINITE_F32.items():
            w = R.float32_words_unchecked(sig, v)
            back = R.decode_value(sig, w)
            assert (math.isnan(back) if code == 1 else back == v), (code, w)
        assert R.float32_words_unchecked(sig, math.nan) == [0x7FC0, 0]
    low = S("x", 1, 0, D.FLOAT32, A.R, word_order=LOW)
    assert R.float32_words_unchecked(low, -math.inf) == [0, 0xFF80]
    with pytest.raises(R.RegisterMapError, match="not a float32"):
        R.float32_words_unchecked(R.DEFAULT_MAP["status"], math.nan)


@pytest.mark.parametrize("regmap,span,block", SPANS,
                         ids=lambda x: getattr(x, "name", None) or str(x))
@pytest.mark.parametrize("kind", ["numpy", "bool", "str", "nan", "huge", "none"])
def test_span_encode_of_values_the_generated_path_does_not_take(regmap, span, block,
                                                                kind) -> None:
    """numpy scalars, bools, strings, NaN, out-of-range and None in any one signal: the same
    words or the same error as the per-signal encode."""
    import numpy as np

    codec = regmap.span_codec(span, block)
    base = [0 for _ in codec.signals]
    for j in range(len(base)):
        values = list(base)
        values[j] = {"numpy": np.float64(1.0), "bool": True, "str": "1", "nan": math.nan,
                     "huge": 1e40, "none": None}[kind]

        def ref(values=values):
            out = [0] * span.count
            for s, v in zip(codec.signals, values, strict=True):
                i = s.address - span.address
                out[i:i + s.words] = R.encode_value(s, v)
            return out

        def outcome(fn):
            try:
                return ("ok", fn())
            except (R.RegisterMapError, TypeError, ValueError) as exc:
                return ("error", type(exc).__name__, str(exc))

        assert outcome(lambda values=values: codec.encode(values)) == outcome(ref)
