"""The cycle's FC23 codec compiled (device/jitcodec.py) against the Python bytes path.

The same device is built twice: once with its compiled codec, once without (``_jit = None``:
``_command_vector`` + ``SpanCodec.encode_bytes`` out, ``decode_single_bytes`` +
``_frame_from`` back). Over sequences of commands and replies they must send the same bytes
and give the same frames, floats compared by their bytes (NaN payloads and -0.0 count), the
unwrapping of counts and plant time carried from frame to frame, and the same errors.
"""

from __future__ import annotations

import math
import struct
from dataclasses import replace
from functools import partial

import numpy as np
import pytest
from brakebench.control.design import load_design
from brakebench.device import jitcodec
from brakebench.device import profile as P
from brakebench.device import registers as R
from brakebench.device.modbus import ModbusDevice
from brakebench.device.protocol import BrakeCommand, DeviceError
from hypothesis import example, given, settings
from hypothesis import strategies as st
from support.codec import RecordingLink, same, words_for

pytestmark = pytest.mark.skipif(not jitcodec.available(), reason="numba is not installed")

DESIGN = load_design("after")
D, W = R.DType, R.WordOrder


def _other_map() -> R.RegisterMap:
    """The default map with 32-bit signals low word first, the forces scaled int32, the
    currents signed int16 at other scales: every decoder branch but uint16/float32 currents."""
    out = []
    for s in R.DEFAULT_MAP.signals:
        if s.words == 2:
            s = replace(s, word_order=W.LOW_FIRST)
        if s.name.startswith("force_"):
            s = replace(s, dtype=D.INT32, scale=0.01)
        elif s.name.endswith("_current_cmd_a"):
            s = replace(s, dtype=D.INT16, scale=0.002)
        elif s.name.endswith("_current_a"):
            s = replace(s, dtype=D.INT16, scale=0.01)
        out.append(s)
    return R.RegisterMap("jitcodec-other", out)


MAPS = {"default": R.DEFAULT_MAP, "jitcodec-other": _other_map()}
SPECS = [{}, {"encoder_sign": [1, -1, 1, -1], "encoder_offset_rad": [0.1, 0, -0.2, 3],
              "current_max_a": [1, 2, 0.5, 65], "force_scale": [2.0, -1.0]}]


def _devices(map_name: str, spec: dict) -> tuple[ModbusDevice, ModbusDevice]:
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(P.MAPS, map_name, MAPS[map_name])
        prof = P.load_profile({**spec, "register_map": map_name}, DESIGN.limits)
        fast, ref = ModbusDevice("127.0.0.1", 1, prof), ModbusDevice("127.0.0.1", 1, prof)
    assert fast._jit is not None and fast._bytes_path
    ref._jit = None
    return fast, ref


def _outcome(fn):
    try:
        return ("ok", fn())
    except (DeviceError, R.RegisterMapError) as exc:
        return ("error", f"{type(exc).__name__}: {exc}")


_CURRENT = st.one_of(st.floats(-5, 70), st.floats(), st.integers(-3, 10),
                     st.sampled_from([-0.0, 0.0, 0.0005, 0.0015, 0.001, 32.767, 65.535, 66.0,
                                      math.nan, math.inf]))


@pytest.mark.parametrize("map_name", sorted(MAPS))
@pytest.mark.parametrize("spec", SPECS, ids=("defaults", "signs-offsets-limits"))
@settings(max_examples=60, deadline=None)
@given(steps=st.lists(st.tuples(
    st.data(), st.booleans(), st.booleans(), st.integers(0, 2**40),
    st.lists(_CURRENT, min_size=4, max_size=4)), min_size=1, max_size=8))
def test_the_compiled_exchange_is_the_python_exchange(map_name, spec, steps) -> None:
    fast, ref = _devices(map_name, spec)
    (sp,) = fast.regmap.input_spans()
    nc = fast._cmd_codec.span.count
    for data, enable, reset, hb, cur in steps:
        reply = data.draw(words_for(sp.count))
        fast._link, ref._link = RecordingLink(reply, nc), RecordingLink(reply, nc)
        cmd = BrakeCommand(tuple(cur), hb, enable, reset)
        a, b = _outcome(partial(fast.exchange, cmd)), _outcome(partial(ref.exchange, cmd))
        assert a[0] == b[0], (a, b)
        assert fast._link.sent == ref._link.sent
        if a[0] == "ok":
            assert type(a[1]) is type(b[1])
            for f in a[1]._fields:
                assert same(getattr(a[1], f), getattr(b[1], f)), f
        else:
            assert a == b


def _image(codec, counts, t_us):
    vals = [0] * len(codec.names)
    for i, n in enumerate(codec.names):
        if n.startswith("encoder"):
            vals[i] = counts[int(n[7]) - 1]
        elif n == "plant_time_us":
            vals[i] = t_us
    return codec.encode(vals)


@settings(max_examples=40, deadline=None)
@given(start=st.lists(st.integers(-2**31, 2**31 - 1), min_size=4, max_size=4),
       t0=st.integers(0, 2**32 - 1),
       moves=st.lists(st.tuples(st.lists(st.integers(-2**31 + 1, 2**31 - 1), min_size=4,
                                         max_size=4), st.integers(0, 2**32 - 1)),
                      min_size=1, max_size=6))
@example(start=[2**31 - 1] * 4, t0=2**32 - 1, moves=[([2**31 - 1] * 4, 2**32 - 1)] * 3)
def test_counts_and_plant_time_unwrap_across_wraps_as_in_python(start, t0, moves) -> None:
    """Counts that wrap int32 and a plant time that wraps uint32, frame after frame: the
    unwrapped angles and times are the Python path's, and a reconnect starts afresh."""
    fast, ref = _devices("default", SPECS[1])
    (sp,) = fast.regmap.input_spans()
    codec = fast._in_dec.single
    counts, t = list(start), t0
    for k, (delta, dt) in enumerate([([0] * 4, 0), *moves]):
        counts = [(c + d + 2**31) % 2**32 - 2**31 for c, d in zip(counts, delta, strict=True)]
        t = (t + dt) % 2**32
        words = _image(codec, counts, t)
        if k == 3:
            fast._reset_unwrap()
            ref._reset_unwrap()
        a = fast._frame_words(words)
        b = ref._frame_words(words)
        assert same(tuple(a), tuple(b))


def test_a_refused_command_is_encoded_and_refused_by_python() -> None:
    """A NaN current leaves the compiled encoder (code 1) to Python's codec, whose error is
    the one the loop reports; the request's buffer is untouched."""
    fast, _ = _devices("default", {})
    link = RecordingLink([0] * fast.regmap.input_spans()[0].count, fast._cmd_codec.span.count)
    fast._link = link
    fast.exchange(BrakeCommand((0.5, 0.0, 1.0, 0.25), 7, True))
    before = bytes(link.request)
    with pytest.raises(R.RegisterMapError, match="finite"):
        fast.exchange(BrakeCommand((math.nan, 0.0, 0.0, 0.0), 8, True))
    assert bytes(link.request) == before
    body = np.frombuffer(before, dtype=np.uint8)[link.body_offset:]
    assert struct.unpack(">6H", body.tobytes()) == (1, 7, 500, 0, 1000, 250)
