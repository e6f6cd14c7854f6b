"""The loop keeps its decimated telemetry as packed bytes (objects the garbage collector does
not track): every field must come back as it went in, and the buffer must serve the frames
after a sequence number, across its wrap-around."""

from __future__ import annotations

import gc
import math
import struct

import pytest
from brakebench.control.cycle import CycleConfig, CycleResult
from brakebench.control.design import load_design
from brakebench.control.fme import LABELS
from brakebench.control.loop import ControlLoop, LoopConfig
from brakebench.control.loopstate import MODE_CODES, State, TelemetryCodec, telemetry_frame
from brakebench.control.passive import Decision
from brakebench.device.fake import FakeDevice
from brakebench.device.protocol import SensorFrame
from hypothesis import given, settings
from hypothesis import strategies as st

F = st.floats(allow_nan=True, allow_infinity=True, width=64)
F2 = st.tuples(F, F)
F4 = st.tuples(F, F, F, F)
MODES = st.sampled_from(sorted(MODE_CODES)) | st.text(min_size=0, max_size=40)


@st.composite
def records(draw):
    d = Decision(draw(F4), draw(F), draw(F), draw(F), draw(st.integers(0, 255)),
                 draw(st.tuples(*[st.booleans()] * 4)), draw(st.booleans()), draw(MODES),
                 draw(st.tuples(*[st.sampled_from((-1, 0, 1))] * 4)))
    w = draw(st.none() | st.tuples(F4, F4))
    r = CycleResult(draw(F2), draw(F2), draw(F2), draw(F), d, draw(F4), draw(st.booleans()),
                    "", draw(F4), w)
    frame = SensorFrame(draw(F4), draw(F2), 0, 0, 1, draw(F))
    return (draw(st.integers(0, 2**62)), frame, r, draw(F4),
            draw(st.sampled_from([s.value for s in State])), draw(st.none() | F))


def _same(a, b) -> bool:
    """Equal, with NaN equal to NaN (bit patterns aside) and lists compared element-wise."""
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return type(a) is type(b) and a == b


def _expected(seq, frame, r, current_a, state, exp_t_s) -> dict:
    d, w = r.decision, r.w_rows
    return {
        "seq": seq, "t_s": frame.t_s,
        "exp_t_s": None if exp_t_s is None or math.isnan(exp_t_s) else exp_t_s,
        "p_m": list(r.p_m), "v_m_per_s": list(r.v_m_per_s), "theta_rad": list(r.theta_rad),
        "theta_b_rad": list(frame.theta_b_rad), "F_h": list(frame.force_n),
        "F_d": list(r.fd_n), "F_disp": [d.fx_n, d.fy_n],
        "gamma_deg": None if math.isnan(d.gamma_rad) else math.degrees(d.gamma_rad),
        "active": [LABELS[j] for j in range(8) if d.active >> j & 1], "pfc": d.pfc,
        "slip": list(d.slip), "mode": d.mode, "current_a": list(current_a),
        "penetration_m": r.max_penetration_m, "state": state,
        "ref_dir_rad": None if w is None else [math.atan2(w[1][i], w[0][i]) for i in range(4)],
        "allowed_sign": list(d.signs),
    }


@settings(max_examples=300, deadline=None)
@given(st.lists(records(), min_size=1, max_size=6))
def test_every_field_comes_back_as_it_went_in(recs):
    codec = TelemetryCodec()
    packed = [codec.pack(*rec) for rec in recs]
    for rec, b in zip(recs, packed, strict=True):  # codes of new modes stay valid
        assert type(b) is bytes and not gc.is_tracked(b)
        got, want = codec.unpack(b), _expected(*rec)
        assert got.keys() == want.keys()
        for k in want:
            assert _same(got[k], want[k]), (k, got[k], want[k])
        assert codec.seq(b) == rec[0]


def test_a_field_of_the_wrong_length_is_refused_not_shifted():
    codec = TelemetryCodec()
    d = Decision((0.0,) * 4, 0.0, 0.0, 0.0, 0, (False,) * 4, False, "free")
    r = CycleResult((0.0, 0.0), (0.0, 0.0), (0.0, 0.0), 0.0, d, (0.0,) * 4, True)
    frame = SensorFrame((0.0,) * 3, (0.0, 0.0), 0, 0, 1, 0.0)  # three angles, not four
    with pytest.raises(struct.error):
        codec.pack(1, frame, r, (0.0,) * 4, "idle", None)


def test_telemetry_frame_is_the_codec_round_trip():
    rec = (3, SensorFrame((0.1, 0.2, 0.3, 0.4), (1.0, -1.0), 0, 0, 1, 2.5),
           CycleResult((0.3, 0.1), (0.0, 0.0), (0.0, 0.0), 0.0,
                       Decision((0.0,) * 4, 0.0, 0.0, math.nan, 0, (False,) * 4, False,
                                "pathfollow"), (0.0,) * 4, True),
           (0.5, 0.0, 0.0, 0.0), "running", 1.25)
    got, want = telemetry_frame(*rec), _expected(*rec)
    assert got.keys() == want.keys() and all(_same(got[k], want[k]) for k in want)
    assert got["mode"] == "pathfollow" and got["exp_t_s"] == 1.25


def _record_loop():
    d = load_design("after")
    return ControlLoop(FakeDevice(), CycleConfig(d), LoopConfig(mode="lockstep", realtime=False))


def test_the_buffer_serves_the_frames_after_a_seq_across_its_wrap():
    loop = _record_loop()
    assert loop.telemetry_since(0) == []
    frame = SensorFrame((0.1, 0.2, 0.3, 0.4), (1.0, -1.0), 0, 0, 1, 0.0)
    d = Decision((0.0,) * 4, 0.0, 0.0, math.nan, 0, (False,) * 4, False, "free")
    r = CycleResult((0.3, 0.1), (0.0, 0.0), (0.0, 0.0), 0.0, d, (0.0,) * 4, True)
    cap = loop._telemetry.maxlen  # noqa: SLF001
    for n in (1, 7, cap, cap + 123):
        while loop._seq < n:  # noqa: SLF001
            loop._record(frame, r, 0, 1)  # noqa: SLF001 - decimation 1: every call records
        oldest = max(1, n - cap + 1)
        assert all(not gc.is_tracked(t) for t in loop._telemetry)  # noqa: SLF001
        for since in (-5, 0, oldest - 1, oldest, n // 2, n - 1, n, n + 10):
            seqs = [f["seq"] for f in loop.telemetry_since(since)]
            assert seqs == list(range(max(since + 1, oldest), n + 1)), (n, since)
