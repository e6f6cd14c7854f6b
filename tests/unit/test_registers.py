"""Register map: layout invariants and round trips of the pure encode/decode functions."""

from __future__ import annotations

import math
import struct
import subprocess
import sys
from pathlib import Path

import pytest
from brakebench.device import registers as R
from hypothesis import given
from hypothesis import strategies as st

ROOT = Path(__file__).resolve().parents[2]
ALL_SIGNALS = [s for m in (R.DEFAULT_MAP, R.SPLIT_MAP) for s in m]
signals = st.sampled_from(ALL_SIGNALS)


@given(signals, st.data())
def test_words_round_trip(sig: R.Signal, data) -> None:
    words = data.draw(st.lists(st.integers(0, 0xFFFF), min_size=sig.words, max_size=sig.words))
    value = R.decode_value(sig, words)
    if isinstance(value, float) and math.isnan(value):
        return  # NaN payloads need not survive a float round trip; NaN is never encoded
    assert R.encode_value(sig, value) == words


@given(signals, st.data())
def test_value_round_trip(sig: R.Signal, data) -> None:
    lo, hi = sig.range
    if sig.dtype is R.DType.FLOAT32:
        v = data.draw(st.floats(width=32, allow_nan=False, allow_infinity=False))
        assert R.decode_value(sig, R.encode_value(sig, v)) == v
    else:
        v = data.draw(st.floats(lo, hi, allow_nan=False))
        back = R.decode_value(sig, R.encode_value(sig, v))
        assert abs(back - v) <= sig.scale / 2 + 1e-12 * abs(v)


@given(st.sampled_from([s for s in ALL_SIGNALS if s.dtype is not R.DType.FLOAT32]), st.booleans())
def test_out_of_range_raises_naming_signal(sig: R.Signal, above: bool) -> None:
    lo, hi = sig.range
    v = hi + sig.scale if above else lo - sig.scale
    with pytest.raises(R.RegisterMapError, match=sig.name):
        R.encode_value(sig, v)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, "1", None])
def test_non_finite_raises(bad) -> None:
    with pytest.raises(ValueError, match="brake1_current_cmd_a"):
        R.encode_value(R.DEFAULT_MAP["brake1_current_cmd_a"], bad)


def test_int32_word_order_and_sign() -> None:
    sig = R.DEFAULT_MAP["encoder1_counts"]
    assert R.encode_value(sig, -1) == [0xFFFF, 0xFFFF]
    assert R.encode_value(sig, 0x12345678) == [0x1234, 0x5678]
    low_first = R.Signal("x", 1, 0, R.DType.INT32, R.Access.R, word_order=R.WordOrder.LOW_FIRST)
    assert R.encode_value(low_first, 0x12345678) == [0x5678, 0x1234]
    assert R.decode_value(low_first, [0x5678, 0x1234]) == 0x12345678
    f = R.DEFAULT_MAP["force_x_n"]
    assert R.encode_value(f, 1.5) == [w for w in struct.unpack(">HH", struct.pack(">f", 1.5))]


@given(st.integers(-(2**31), 2**31 - 1), st.integers(-(2**31) + 1, 2**31 - 1))
def test_counts_delta_is_wrap_safe(start: int, step: int) -> None:
    wrapped = ((start + step + 2**31) % 2**32) - 2**31
    assert R.counts_delta(start, wrapped) == step


@given(st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1))
def test_u32_delta(start: int, step: int) -> None:
    assert R.u32_delta(start, (start + step) % 2**32) == step


def test_default_map_is_one_contiguous_image_per_cycle() -> None:
    (w,) = R.DEFAULT_MAP.command_spans()
    (r,) = R.DEFAULT_MAP.input_spans()
    assert w.unit_id == r.unit_id == R.RIG_UNIT_ID
    assert w.count <= 121 and r.count <= 125  # FC23 limits: one transaction per cycle
    # Input span has no holes and no command inside it (one FC23 cannot overlap write and read).
    owners = [R.DEFAULT_MAP.owner(r.unit_id, a) for a in range(r.address, r.address + r.count)]
    assert all(o is not None and R.DEFAULT_MAP[o].block == "input" for o in owners)


def test_split_map_spreads_inputs_over_three_units() -> None:
    assert {s.unit_id for s in R.SPLIT_MAP.input_spans()} == {1, 2, 3}
    assert {s.name for s in R.SPLIT_MAP} == {s.name for s in R.DEFAULT_MAP}


def test_overlap_is_rejected() -> None:
    a = R.Signal("a", 1, 0, R.DType.INT32, R.Access.R)
    b = R.Signal("b", 1, 1, R.DType.UINT16, R.Access.R)
    with pytest.raises(R.RegisterMapError, match="address 1 already used by a"):
        R.RegisterMap("bad", [a, b])


@pytest.mark.parametrize("regmap", [R.DEFAULT_MAP, R.SPLIT_MAP], ids=lambda m: m.name)
@given(
    enable=st.booleans(),
    reset=st.booleans(),
    hb=st.integers(0, 0xFFFF),
    cur=st.lists(st.floats(0, 65.535), min_size=4, max_size=4),
)
def test_pack_command_decodes_back(regmap, enable, reset, hb, cur) -> None:
    blocks = R.pack_command(R.Command(enable, hb, tuple(cur), reset), regmap)
    got = {}
    for unit, (start, words) in blocks.items():
        got.update(regmap.decode(unit, start, words))
    assert R.CommandBits(got["command"]) == (R.CommandBits.ENABLE if enable else 0) | (
        R.CommandBits.FAULT_RESET if reset else 0
    )
    assert got["heartbeat"] == hb
    for i, c in enumerate(cur, 1):
        assert abs(got[f"brake{i}_current_cmd_a"] - c) <= 0.0005 + 1e-12


@pytest.mark.parametrize("regmap", [R.DEFAULT_MAP, R.SPLIT_MAP], ids=lambda m: m.name)
def test_unpack_inputs(regmap) -> None:
    vals = {
        "status": 0x9,
        "faults": 0x5,
        "heartbeat_echo": 7,
        "late_steps": 3,
        "sample_counter": 2**32 - 1,
        "plant_time_us": 123456,
        "force_x_n": -2.5,
        "force_y_n": 0.25,
    }
    for i in R.BRAKES:
        vals[f"encoder{i}_counts"] = -i * 1000
        vals[f"brake{i}_current_a"] = 0.5 * i
    words = regmap.encode(vals)
    blocks = {
        sp.unit_id: (
            sp.address,
            [words.get((sp.unit_id, sp.address + j), 0) for j in range(sp.count)],
        )
        for sp in regmap.input_spans()
    }
    inp = R.unpack_inputs(blocks, regmap)
    assert inp.status == R.StatusBits.ENABLED | R.StatusBits.LOCKSTEP
    assert inp.faults == R.FaultBits.WATCHDOG | R.FaultBits.ESTOP
    assert inp.encoder_counts == (-1000, -2000, -3000, -4000)
    assert inp.current_a == (0.5, 1.0, 1.5, 2.0)
    assert inp.force_n == (-2.5, 0.25)
    assert inp.sample_counter == 2**32 - 1 and inp.plant_time_us == 123456 and inp.late_steps == 3
    with pytest.raises(R.RegisterMapError, match="not in the blocks read"):
        R.unpack_inputs({}, regmap)


def test_committed_doc_is_up_to_date() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "brakebench.device.registers"],
        cwd=ROOT,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    assert (ROOT / "docs" / "registers.md").read_text() == out, (
        "docs/registers.md is stale: "
        "run `python -m brakebench.device.registers > docs/registers.md`"
    )


def test_huge_finite_value_is_a_range_error_not_a_crash() -> None:
    # 1e306 / 0.001 overflows a float: the codec must still name the signal and the range
    with pytest.raises(R.RegisterMapError, match=r"brake1_current_cmd_a: must be in \[0, 65.535\]"):
        R.encode_value(R.DEFAULT_MAP["brake1_current_cmd_a"], 1e306)
    with pytest.raises(R.RegisterMapError, match="brake1_current_cmd_a"):
        R.pack_command(R.Command(True, 1, (1e306, 0.0, 0.0, 0.0)))
