"""The register codec's one source (device/kernels/codec.py) run both ways, and the device's
FC23 frames built from it: the counts and the plant time unwrapped across their wraps, a
command the codec refuses left to the span codec, which names the brake."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from brakebench.control.design import load_design
from brakebench.device import framecodec
from brakebench.device import registers as R
from brakebench.device.kernels import codec as K
from brakebench.device.modbus import ModbusDevice
from brakebench.device.profile import load_profile
from brakebench.device.protocol import BrakeCommand
from hypothesis import example, given
from hypothesis import strategies as st
from support.codec import RecordingLink, same

from brakebench import jit

IK = jit.interpreted(K)
CODES = (K.INT16, K.UINT16, K.INT32, K.UINT32, K.FLOAT32, K.FLOAT64, K.BOOL)
DESIGN = load_design("after")


def _ints(t):
    return tuple(int(x) if not isinstance(x, bool | float) else x for x in t)


@given(code=st.sampled_from(CODES), v=st.one_of(st.floats(), st.integers(-2**33, 2**33)),
       scale=st.sampled_from([1.0, 0.001, -0.5, 3.0]), offset=st.sampled_from([0.0, -40.0]),
       low=st.booleans(), swapped=st.booleans())
@example(code=K.INT16, v=-0.5, scale=1.0, offset=0.0, low=False, swapped=False)
@example(code=K.UINT16, v=2.5, scale=1.0, offset=0.0, low=False, swapped=False)
def test_the_interpreted_codec_encodes_as_the_compiled_one(code, v, scale, offset, low,
                                                           swapped) -> None:
    """One source, both ways: the same words (rounding half to even, ranges, NaN refused)."""
    a = _ints(K.encode_words(float(v), code, scale, offset, low, swapped))
    b = _ints(IK.encode_words(float(v), code, scale, offset, low, swapped))
    assert a == b


@given(code=st.sampled_from(CODES), words=st.lists(st.integers(0, 0xFFFF), min_size=4,
                                                   max_size=4),
       scale=st.sampled_from([1.0, 0.001, -0.5]), offset=st.sampled_from([0.0, 7.25]),
       low=st.booleans(), swapped=st.booleans())
def test_the_interpreted_codec_decodes_as_the_compiled_one(code, words, scale, offset, low,
                                                           swapped) -> None:
    a = K.decode_words(*words, code, scale, offset, low, swapped)
    b = float(IK.decode_words(*words, code, scale, offset, low, swapped))
    assert same(a, b)


def test_words_of_the_formulas() -> None:
    """Half to even, two's complement, low word first, swapped bytes, float32 and float64."""
    assert _ints(K.encode_words(2.5, K.UINT16, 1.0, 0.0, False, False)) == (True, 2, 0, 0, 0)
    assert _ints(K.encode_words(0.0035, K.UINT16, 0.001, 0.0, False, False))[:2] == (True, 4)
    assert _ints(K.encode_words(-2.0, K.INT32, 1.0, 0.0, True, False)) == (
        True, 0xFFFE, 0xFFFF, 0, 0)
    assert _ints(K.encode_words(0x1234, K.UINT16, 1.0, 0.0, False, True))[1] == 0x3412
    assert _ints(K.encode_words(1.5, K.FLOAT32, 1.0, 0.0, False, False))[1:3] == (0x3FC0, 0)
    w = _ints(K.encode_words(-1.25e300, K.FLOAT64, 1.0, 0.0, False, False))[1:]
    assert struct.pack(">4H", *w) == struct.pack(">d", -1.25e300)
    assert not K.encode_words(65535.6, K.UINT16, 1.0, 0.0, False, False)[0]
    assert not K.encode_words(math.nan, K.FLOAT32, 1.0, 0.0, False, False)[0]
    assert K.decode_words(0xFFFF, 0, 0, 0, K.INT16, 0.01, 0.0, False, False) == -0.01


def _image(codec, counts, t_us):
    vals = [0] * len(codec.names)
    for i, n in enumerate(codec.names):
        if n.startswith("encoder"):
            vals[i] = counts[int(n[7]) - 1]
        elif n == "plant_time_us":
            vals[i] = t_us
    return codec.encode(vals)


@pytest.mark.parametrize("compiled", [True, False], ids=("compiled", "python"))
@given(start=st.lists(st.integers(-2**31, 2**31 - 1), min_size=4, max_size=4),
       t0=st.integers(0, 2**32 - 1),
       moves=st.lists(st.tuples(st.lists(st.integers(-2**31 + 1, 2**31 - 1), min_size=4,
                                         max_size=4), st.integers(0, 2**32 - 1)),
                      min_size=1, max_size=6))
@example(start=[2**31 - 1] * 4, t0=2**32 - 1, moves=[([2**31 - 1] * 4, 2**32 - 1)] * 3)
def test_counts_and_plant_time_unwrap_across_wraps(compiled, start, t0, moves) -> None:
    """Counts that wrap int32 and a plant time that wraps uint32, frame after frame: the
    angles are sign·(true multi-turn counts)·2π/cpr + offset, the time the true time; a
    reconnect starts afresh."""
    prof = load_profile({"encoder_sign": [1, -1, 1, -1], "encoder_offset_rad": [0.1, 0, -0.2, 3]},
                        DESIGN.limits)
    dev = ModbusDevice("127.0.0.1", 1, prof)
    if not compiled:
        dev._jit = None
    elif dev._jit is None:
        pytest.skip("numba is not installed")
    codec = dev._in_dec.single
    counts, t = list(start), t0
    true, true_t = list(start), t0
    for k, (delta, dt) in enumerate([([0] * 4, 0), *moves]):
        counts = [(c + d + 2**31) % 2**32 - 2**31 for c, d in zip(counts, delta, strict=True)]
        t = (t + dt) % 2**32
        true = [c + d for c, d in zip(true, delta, strict=True)]
        true_t += dt
        if k == 3:
            dev._reset_unwrap()
            true, true_t = list(counts), t
        f = dev._frame_words(_image(codec, counts, t))
        sc = 2 * math.pi / prof.encoder_counts_per_rev
        assert f.theta_b_rad == tuple(s * c * sc + o for s, c, o in zip(
            prof.encoder_sign, true, prof.encoder_offset_rad, strict=True))
        assert f.t_s == true_t * 1e-6


@pytest.mark.skipif(not framecodec.available(), reason="numba is not installed")
def test_a_refused_command_leaves_the_request_and_is_named() -> None:
    """A NaN current: the compiled encoder writes nothing (code 1) and the span codec's error
    is the one the loop reports."""
    dev = ModbusDevice("127.0.0.1", 1, load_profile(None, DESIGN.limits))
    link = RecordingLink([0] * dev.regmap.input_spans()[0].count, dev._cmd_codec.span.count)
    dev._link = link
    dev.exchange(BrakeCommand((0.5, 0.0, 1.0, 0.25), 7, True))
    before = bytes(link.request)
    with pytest.raises(R.RegisterMapError, match="brake1_current_cmd_a: need a finite"):
        dev.exchange(BrakeCommand((math.nan, 0.0, 0.0, 0.0), 8, True))
    assert bytes(link.request) == before
    body = np.frombuffer(before, dtype=np.uint8)[link.body_offset:]
    assert struct.unpack(">6H", body.tobytes()) == (1, 7, 500, 0, 1000, 250)
