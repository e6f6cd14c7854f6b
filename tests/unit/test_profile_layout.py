"""The profile's signal model and cycle plan (device/signals.py, codec.py, regmap.py, layout.py).

Encode/decode is checked against pymodbus' own register conversion (``convert_to_registers`` /
``convert_from_registers``: a well-kept third-party reference for types and word orders), with
byte swapping, scale and offset on top; the planner against the rules of docs/profile.md.
"""

from __future__ import annotations

import json
import math
import os
import struct
import subprocess
import sys
from pathlib import Path

import pytest
from brakebench.device import registers as R
from brakebench.device.codec import _decode, _encode, _make_codec, decode_value, encode_value
from brakebench.device.layout import (
    MAX_GAP_WORDS,
    DeviceSpec,
    ProfileError,
    Transfer,
    build_layout,
)
from brakebench.device.profile import load_profile
from brakebench.device.signals import (
    BRAKES,
    Access,
    ByteOrder,
    DType,
    RegisterMapError,
    Signal,
    Table,
    WordOrder,
)
from hypothesis import assume, given
from hypothesis import strategies as st
from pymodbus.client.mixin import ModbusClientMixin as PM

REG_TYPES = [DType.INT16, DType.UINT16, DType.INT32, DType.UINT32, DType.FLOAT32, DType.FLOAT64]
PM_TYPE = {DType.INT16: PM.DATATYPE.INT16, DType.UINT16: PM.DATATYPE.UINT16,
           DType.INT32: PM.DATATYPE.INT32, DType.UINT32: PM.DATATYPE.UINT32,
           DType.FLOAT32: PM.DATATYPE.FLOAT32, DType.FLOAT64: PM.DATATYPE.FLOAT64}
SCALES = [1.0, 0.01, 0.001, 0.5, 2.0, -1.0, 1e-6]
OFFSETS = [0.0, 0.0, 1.5, -273.15, 1000.0]


def _swap(words):
    return [((w & 0xFF) << 8) | (w >> 8) for w in words]


def reference_words(s: Signal, raw) -> list[int]:
    """The words of raw register value ``raw`` per pymodbus (then bytes swapped by hand)."""
    wo = "big" if s.word_order is WordOrder.HIGH_FIRST else "little"
    w = PM.convert_to_registers(raw, PM_TYPE[s.dtype], word_order=wo)
    return _swap(w) if s.byte_order is ByteOrder.SWAPPED else list(w)


def reference_raw(s: Signal, words):
    wo = "big" if s.word_order is WordOrder.HIGH_FIRST else "little"
    w = _swap(words) if s.byte_order is ByteOrder.SWAPPED else list(words)
    return PM.convert_from_registers(w, PM_TYPE[s.dtype], word_order=wo)


signals = st.builds(
    lambda t, wo, bo, sc, off: Signal("x", 1, 0, t, Access.RW, sc, word_order=wo,
                                      byte_order=bo, offset=off, device="d"),
    st.sampled_from(REG_TYPES), st.sampled_from(list(WordOrder)), st.sampled_from(list(ByteOrder)),
    st.sampled_from(SCALES), st.sampled_from(OFFSETS))


@given(signals, st.data())
def test_words_to_value_to_words_is_exact(s, data):
    """Any register words decode to a value that encodes back to the same words (integers;
    finite floats at scale 1, offset 0), and the decoded value is pymodbus' raw · scale + offset."""
    words = data.draw(st.lists(st.integers(0, 0xFFFF), min_size=s.words, max_size=s.words))
    raw = reference_raw(s, words)
    if s.dtype.is_float:
        assume(math.isfinite(raw))
    v = decode_value(s, words)
    if s.scale == 1.0 and s.offset == 0.0:
        assert v == raw and type(v) is type(raw)
    else:
        assert v == pytest.approx(raw * s.scale + s.offset, rel=1e-12, abs=1e-9)
    if not s.dtype.is_float or (s.scale == 1.0 and s.offset == 0.0):
        assert encode_value(s, v) == words


@given(signals, st.data())
def test_value_to_words_matches_pymodbus(s, data):
    """Encoding an engineering value gives pymodbus' words of (value - offset) / scale, and
    decodes back to the value within the resolution."""
    if s.dtype.is_float:
        raw = data.draw(st.floats(-2.0**100, 2.0**100, allow_nan=False, width=32 if s.dtype is
                                  DType.FLOAT32 else 64))
    else:
        raw = data.draw(st.integers(*R.Signal("r", 1, 0, s.dtype, Access.R).range))
    value = raw * s.scale + s.offset
    words = encode_value(s, value)
    if s.dtype.is_float:
        expect_raw = (value - s.offset) / s.scale if (s.scale, s.offset) != (1.0, 0.0) else value
        if s.dtype is DType.FLOAT32:
            expect_raw = struct.unpack(">f", struct.pack(">f", expect_raw))[0]
        assert words == reference_words(s, expect_raw)
        back = decode_value(s, words)
        assert back == pytest.approx(value, rel=1e-6 if s.dtype is DType.FLOAT32 else 1e-12,
                                     abs=1e-9 + abs(s.offset) * 1e-12)
    else:
        assert words == reference_words(s, raw)
        assert decode_value(s, words) == pytest.approx(value, abs=abs(s.scale) * 1e-6)


def test_range_errors_and_bools():
    s = Signal("force_x_n", 1, 0, DType.INT16, Access.R, 0.01, "N", device="d")
    assert encode_value(s, 327.67) == [32767]
    with pytest.raises(RegisterMapError, match=r"force_x_n: must be in \[-327.68, 327.67\] N"):
        encode_value(s, 327.7)
    off = Signal("t", 1, 0, DType.UINT16, Access.R, 0.1, offset=-40.0, device="d")
    assert encode_value(off, -40.0) == [0] and decode_value(off, [1000]) == pytest.approx(60.0)
    with pytest.raises(RegisterMapError, match=r"t: must be in \[-40, 6513.5\]"):
        encode_value(off, -41)
    for bad in (math.nan, math.inf, "1"):
        with pytest.raises(RegisterMapError, match="need a finite number"):
            encode_value(s, bad)
    b = Signal("c", 1, 0, DType.BOOL, Access.RW, table=Table.COIL, device="d")
    assert encode_value(b, True) == [1] and encode_value(b, 0) == [0]
    assert decode_value(b, [1]) == 1 and decode_value(b, [0]) == 0
    with pytest.raises(RegisterMapError, match="c: must be 0 or 1"):
        encode_value(b, 2)


def test_native_maps_words_unchanged():
    """The native maps' signals are holding registers, big-endian, without offsets or bits, and
    code as before."""
    for m in (R.DEFAULT_MAP, R.SPLIT_MAP):
        for s in m:
            assert s.table is Table.HOLDING and s.byte_order is ByteOrder.BIG
            assert s.offset == 0.0 and s.device == "" and s.bits == ()
    s = R.DEFAULT_MAP["encoder1_counts"]
    assert _encode(_make_codec(s), -2) == (0xFFFF, 0xFFFE)
    assert _decode(_make_codec(s), [0xFFFF, 0xFFFE]) == -2


def test_regmap_overlaps_per_device_and_table():
    """The same address on two devices, or on two tables of one device, is no overlap; the
    same register of one table of one device is."""
    a = Signal("a", 1, 10, DType.INT32, Access.R, device="d1")
    R.RegisterMap("ok", [a, Signal("b", 1, 10, DType.INT32, Access.R, device="d2"),
                         Signal("c", 1, 10, DType.INT16, Access.R, device="d1",
                                table=Table.INPUT)])
    with pytest.raises(RegisterMapError, match="b: device d1 holding address 11 already used by a"):
        R.RegisterMap("bad", [a, Signal("b", 1, 11, DType.INT16, Access.R, device="d1")])
    with pytest.raises(RegisterMapError, match="u: unit 1 holding address 1 already used by t"):
        R.RegisterMap("bad", [Signal("t", 1, 0, DType.FLOAT64, Access.R),
                              Signal("u", 1, 1, DType.INT16, Access.R)])


# ---- the planner ----------------------------------------------------------------------------


def enc(dev="enc", base=4096, step=2, t=DType.INT32, table=Table.HOLDING):
    return [Signal(f"encoder{i}_counts", 0, base + step * (i - 1), t, Access.R, device=dev,
                   table=table) for i in BRAKES]


def amp_signals(i, dev=None):
    dev = dev or f"amp{i}"
    return [Signal(f"brake{i}_current_cmd_a", 0, 8192, DType.FLOAT32, Access.W, device=dev),
            Signal(f"brake{i}_current_a", 0, 8194, DType.FLOAT32, Access.R, device=dev),
            Signal(f"brake{i}_status", 0, 12288, DType.UINT16, Access.R, device=dev,
                   bits=(("fault", 1),)),
            Signal(f"brake{i}_control", 0, 12289, DType.UINT16, Access.W, device=dev,
                   bits=(("enable", 1), ("fault_reset", 128)))]


def force(dev="force", table=Table.INPUT):
    return [Signal("force_x_n", 0, 0, DType.INT16, Access.R, 0.01, device=dev, table=table),
            Signal("force_y_n", 0, 1, DType.INT16, Access.R, 0.01, device=dev, table=table)]


def vendor(functions=frozenset({3, 6, 16})):
    devs = [DeviceSpec("enc", port=5021, functions=frozenset({3, 4})),
            *(DeviceSpec(f"amp{i}", port=5021 + i, functions=functions, watchdog_timeout_ms=100)
              for i in BRAKES),
            DeviceSpec("force", port=5026, functions=frozenset({4}))]
    sig = enc() + [s for i in BRAKES for s in amp_signals(i)] + force()
    return devs, sig


def test_vendor_plan():
    lay = build_layout("vendor", *vendor())
    plans = {p.device.name: p for p in lay.plans()}
    assert [t.function for t in plans["enc"].reads] == [3] and plans["enc"].writes == ()
    assert plans["enc"].reads[0].count == 8
    amp = plans["amp1"]
    assert [(t.function, t.address, t.count) for t in amp.writes] == [(16, 8192, 2),
                                                                     (16, 12289, 1)]
    assert [(t.function, t.address, t.count) for t in amp.reads] == [(3, 8194, 2),
                                                                    (3, 12288, 1)]
    assert plans["force"].reads == (Transfer("force", Table.INPUT, 4, 0, 2,
                                             ("force_x_n", "force_y_n")),)
    assert lay.substitutes == ("host_time", "read_success", "device_timeouts", "no_echo_check")
    t = amp.writes[0]
    assert lay.encode_transfer(t, {"brake1_current_cmd_a": 1.5}) == [0x3FC0, 0]
    assert lay.decode_transfer(plans["force"].reads[0], [0xFFFF, 100]) == pytest.approx(
        {"force_x_n": -0.01, "force_y_n": 1.0})
    assert lay.bits("brake1_control") == {"enable": 1, "fault_reset": 128}


def test_fc6_without_fc16_and_refusal_for_two_words():
    devs, sig = vendor(frozenset({3, 6}))
    with pytest.raises(ProfileError, match=r"^devices.amp1.functions: brake1_current_cmd_a "
                       r"\(float32, 2 words\) needs FC16; the device lists \[3, 6\]$"):
        build_layout("v", devs, sig)
    sig = [s if s.name.endswith("_cmd_a") is False else
           Signal(s.name, 0, s.address, DType.UINT16, Access.W, 0.001, device=s.device)
           for s in sig]
    plan = build_layout("v", devs, sig).plan("amp2")
    assert [(t.function, t.address, t.count) for t in plan.writes] == [(6, 8192, 1),
                                                                      (6, 12289, 1)]


@given(st.lists(st.integers(1, 40), min_size=8, max_size=8), st.sampled_from([1, 2]))
def test_read_merging_gaps(gaps, words):
    """Reads merge exactly where the gap is at most MAX_GAP_WORDS, and never pass 125."""
    t = DType.INT16 if words == 1 else DType.INT32
    roles = [f"encoder{i}_counts" for i in BRAKES] + [f"brake{i}_current_a" for i in BRAKES]
    addr, sig = 0, []
    for role, g in zip(roles, gaps, strict=True):
        sig.append(Signal(role, 0, addr, t, Access.R, device="a"))
        addr += words + g
    sig += [Signal(f"brake{i}_current_cmd_a", 0, 60000 + i, DType.UINT16, Access.W, device="a")
            for i in BRAKES] + force("a", Table.INPUT)
    lay = build_layout("g", [DeviceSpec("a", functions=frozenset({3, 4, 16}))], sig)
    reads = [t for t in lay.plan("a").reads if t.table is Table.HOLDING]
    by_start = sorted(sig[:8], key=lambda s: s.address)
    expect, cur = [], [by_start[0]]
    for s in by_start[1:]:
        if s.address - cur[-1].end <= MAX_GAP_WORDS and s.end - cur[0].address <= 125:
            cur.append(s)
        else:
            expect.append(cur)
            cur = [s]
    expect.append(cur)
    assert [t.signals for t in reads] == [tuple(s.name for s in g) for g in expect]
    assert all(t.count <= 125 and t.function == 3 for t in reads)
    writes = lay.plan("a").writes
    assert [(t.function, t.address, t.count) for t in writes] == [(16, 60001, 4)]


def test_writes_never_cover_foreign_registers():
    """A gap of one register between two written signals splits the write."""
    sig = enc("a", 0) + force("a") + [
        Signal("brake1_current_cmd_a", 0, 100, DType.UINT16, Access.W, device="a"),
        Signal("brake2_current_cmd_a", 0, 101, DType.UINT16, Access.W, device="a"),
        Signal("brake3_current_cmd_a", 0, 103, DType.UINT16, Access.W, device="a"),
        Signal("brake4_current_cmd_a", 0, 104, DType.UINT16, Access.W, device="a")]
    lay = build_layout("w", [DeviceSpec("a")], sig)
    writes = lay.plan("a").writes
    assert [(t.function, t.address, t.count) for t in writes] == [(16, 100, 2), (16, 103, 2)]
    for t in writes:
        owned = {a for n in t.signals for a in range(lay.regmap[n].address, lay.regmap[n].end)}
        assert owned == set(range(t.address, t.address + t.count))


def test_write_and_read_limits():
    """Gaps above 8 split reads; any gap splits writes; 123 registers per write, 125 per read."""
    sig = force("a") + [
        Signal(f"brake{i}_current_cmd_a", 0, 62 * (i - 1), DType.FLOAT64, Access.W, device="a")
        for i in BRAKES]
    sig += [Signal(f"encoder{i}_counts", 0, a, DType.INT32, Access.R, device="a")
            for i, a in zip(BRAKES, (1000, 1060, 1120, 1126), strict=True)]
    lay = build_layout("l", [DeviceSpec("a")], sig)
    assert [(t.address, t.count) for t in lay.plan("a").reads
            if t.table is Table.HOLDING] == [(1000, 2), (1060, 2), (1120, 8)]
    assert [t.address for t in lay.plan("a").writes] == [0, 62, 124, 186]
    run = [Signal(f"brake{i}_current_cmd_a", 0, 4 * (i - 1), DType.FLOAT64, Access.W,
                  device="a") for i in BRAKES]
    run.append(Signal("heartbeat", 0, 16, DType.UINT16, Access.W, device="a"))
    lay2 = build_layout("l2", [DeviceSpec("a")], force("a") + enc("a", 2000) + run)
    assert [(t.function, t.address, t.count) for t in lay2.plan("a").writes] == [(16, 0, 17)]
    # the roles cannot fill 123 registers: the limits are checked on the grouping itself
    from brakebench.device.layout import _groups

    many = [Signal(f"s{k}", 0, 4 * k, DType.FLOAT64, Access.R, device="a") for k in range(40)]
    groups = _groups(many, 125, MAX_GAP_WORDS)
    assert [len(g) for g in groups] == [31, 9]
    assert [len(g) for g in _groups(many, 123, 0)] == [30, 10]


def test_fc23_only_where_listed():
    native = [DeviceSpec("rig", functions=frozenset({3, 6, 16, 23}))]
    m = R.DEFAULT_MAP
    sig = [Signal(s.name, 0, s.address, s.dtype, s.access, s.scale, word_order=s.word_order,
                  device="rig") for s in m.block("command") + m.block("input")]
    lay = build_layout("native", native, sig)
    p = lay.plan("rig")
    assert [(t.function, t.address, t.count) for t in p.writes] == [(23, 0, 6)]
    assert [(t.function, t.address, t.count) for t in p.reads] == [(23, 16, 25)]
    assert p.requests == 1 and lay.substitutes == ()
    plain = build_layout("native", [DeviceSpec("rig", functions=frozenset({3, 16}))], sig)
    p = plain.plan("rig")
    assert [t.function for t in p.writes + p.reads] == [16, 3] and p.requests == 2
    # the vendor rig lists no FC23 anywhere
    assert 23 not in {t.function for p in build_layout("v", *vendor()).plans()
                      for t in p.writes + p.reads}


# ---- profiles: parsing, refusals, `brakebench profile check` ------------------------------

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "profiles"


def vendor_doc() -> dict:
    return json.loads((EXAMPLES / "vendor_split.json").read_text())


def _sig(doc, name):
    return next(s for s in doc["signals"] if s["name"] == name)


def _dev(doc, name):
    return next(d for d in doc["devices"] if d["name"] == name)


def _edit(fn):
    doc = vendor_doc()
    fn(doc)
    return doc


#: (what is wrong, the edit of the vendor profile, the one line expected, from its start)
REFUSALS = [
    ("unknown device",
     lambda d: _sig(d, "force_x_n").update(device="forcee"),
     "signals.force_x_n.device: unknown device 'forcee'; the devices are encoders, amp1, amp2, "
     "amp3, amp4, force"),
    ("unknown role",
     lambda d: d["signals"].append({"name": "brake5_current_a", "device": "amp1",
                                    "address": 100, "type": "float32"}),
     "signals.brake5_current_a.name: unknown role 'brake5_current_a'"),
    ("duplicate signal",
     lambda d: d["signals"].append(dict(_sig(d, "encoder1_counts"), address=0)),
     "signals.encoder1_counts.name: signal 'encoder1_counts' defined twice"),
    ("overlapping addresses",
     lambda d: _sig(d, "encoder2_counts").update(address=4097),
     "signals.encoder2_counts.address: holding 4097 on device encoders overlaps "
     "encoder1_counts"),
    ("bool on registers",
     lambda d: _sig(d, "brake1_status").update(type="bool"),
     "signals.brake1_status.type: bool does not fit table holding"),
    ("register type on a coil",
     lambda d: _sig(d, "brake1_control").update(table="coil"),
     "signals.brake1_control.type: uint16 does not fit table coil"),
    ("write role on a read-only table",
     lambda d: _sig(d, "brake2_current_cmd_a").update(table="input"),
     "signals.brake2_current_cmd_a.table: brake2_current_cmd_a is written, but table input is "
     "read-only"),
    ("write to a device without FC6/FC16",
     lambda d: _dev(d, "amp3").update(functions=[3]),
     "devices.amp3.functions: writing brake3_current_cmd_a needs FC6 or FC16; the device "
     "lists [3]"),
    ("holding read without FC3",
     lambda d: _dev(d, "encoders").update(functions=[4]),
     "devices.encoders.functions: reading encoder1_counts (holding) needs FC3; the device "
     "lists [4]"),
    ("input read without FC4",
     lambda d: _dev(d, "force").update(functions=[3]),
     "devices.force.functions: reading force_x_n (input) needs FC4; the device lists [3]"),
    ("required role missing",
     lambda d: d["signals"].remove(_sig(d, "force_y_n")),
     "signals: the controllers need force_y_n, and it is missing"),
    ("bits on a non-bit word",
     lambda d: _sig(d, "brake1_current_a").update(bits={"fault": 1}),
     "signals.brake1_current_a.bits: brake1_current_a (float32) is not a bit word"),
    ("register_map with devices",
     lambda d: d.update(register_map="split"),
     "register_map: not with devices"),
    ("unit_ids with devices",
     lambda d: d.update(unit_ids={"1": 2}),
     "unit_ids: not with devices"),
    ("type that needs an integer",
     lambda d: _sig(d, "encoder3_counts").update(type="float32"),
     "signals.encoder3_counts.type: encoder3_counts needs an integer type"),
    ("control word without its enable bit",
     lambda d: _sig(d, "brake4_control").update(bits={"fault_reset": 128}),
     "signals.brake4_control.bits: brake4_control needs the 'enable' bit"),
    ("unknown field of a device",
     lambda d: _dev(d, "amp1").update(baud=9600),
     "devices.amp1.baud: unknown field"),
    ("watchdog signal that does not exist",
     lambda d: _dev(d, "amp1").update(watchdog={"timeout_ms": 100, "signal": "wd_ms"}),
     "devices.amp1.watchdog.signal: no signal named 'wd_ms'"),
    ("two devices on one host:port and unit",
     lambda d: _dev(d, "amp2").update(port=5022),
     "devices.amp2.unit: 127.0.0.1:5022 unit 1 is device amp1 already"),
    ("a 2-word write without FC16",
     lambda d: _dev(d, "amp1").update(functions=[3, 6]),
     "devices.amp1.functions: brake1_current_cmd_a (float32, 2 words) needs FC16"),
]


@pytest.mark.parametrize(("doc", "line"), [(_edit(e), line) for _, e, line in REFUSALS],
                         ids=[w for w, _, _ in REFUSALS])
def test_each_refusal_names_the_field(doc, line):
    with pytest.raises(ProfileError) as exc:
        load_profile(doc)
    msg = str(exc.value)
    assert msg.startswith(line) and "\n" not in msg


def test_vendor_example_is_the_issue_rig():
    p = load_profile(EXAMPLES / "vendor_split.json")
    lay = p.layout()
    assert p.register_map == "devices" and len(lay.devices) == 6
    assert len({(d.host, d.port) for d in lay.devices}) == 6
    assert all(23 not in d.functions for d in lay.devices)
    assert lay.device("encoders").functions == {3, 4} and lay.device("force").functions == {4}
    enc1 = lay.regmap["encoder1_counts"]
    assert (enc1.address, enc1.dtype, enc1.word_order) == (0x1000, DType.INT32,
                                                            WordOrder.HIGH_FIRST)
    for i in BRAKES:
        d = lay.device(f"amp{i}")
        assert d.watchdog_timeout_ms == 100 and d.watchdog_signal is None
        assert lay.regmap[f"brake{i}_current_cmd_a"].address == 0x2000
        assert lay.regmap[f"brake{i}_current_a"].address == 0x2002
        assert lay.bits(f"brake{i}_status") == {"fault": 1}
        assert lay.bits(f"brake{i}_control") == {"enable": 1, "fault_reset": 0x80}
    fx = lay.regmap["force_x_n"]
    assert (fx.table, fx.dtype, fx.scale) == (Table.INPUT, DType.INT16, 0.01)
    assert p.layout() is lay  # one layout per profile, its plans computed once
    assert load_profile(json.loads(json.dumps(p.to_dict()))) == p  # the JSON form reloads


def test_native_example_is_the_default_map():
    """examples/profiles/native.json describes DEFAULT_MAP's unit 1 signal for signal."""
    p = load_profile(EXAMPLES / "native.json")
    m = p.regmap()
    for s in m:
        n = R.DEFAULT_MAP[s.name]
        assert (s.unit_id, s.address, s.dtype, s.scale, s.word_order, s.access, s.block,
                s.unit) == (n.unit_id, n.address, n.dtype, n.scale, n.word_order, n.access,
                            n.block, n.unit)
        assert _make_codec(s)[:5] == _make_codec(n)[:5]
    assert {s.name for s in m} == {s.name for s in R.DEFAULT_MAP
                                   if s.unit_id == 1 and s.block != "session"}
    plan = p.layout().plan("rig")
    assert plan.requests == 1 and plan.writes[0].function == 23
    assert p.layout().device("rig").watchdog_signal == "watchdog_timeout_ms"
    assert load_profile({}).layout() is None and load_profile({}).register_map == "default"


def _cli(*args):
    env = {**os.environ, "BRAKEBENCH_NO_REALTIME": "1"}
    return subprocess.run([sys.executable, "-m", "brakebench", *args], capture_output=True,
                          text=True, timeout=120, env=env)


@pytest.mark.parametrize("name", ["native.json", "vendor_split.json"])
def test_profile_check_prints_the_tables(name):
    r = _cli("profile", "check", str(EXAMPLES / name))
    assert r.returncode == 0, r.stderr
    out = r.stdout
    for head in ("devices", "signals (engineering value", "cycle plan", "substitutes"):
        assert f"\n{head}" in out
    if name == "vendor_split.json":
        assert "18 Modbus requests per cycle" in out
        assert "force     FC4       read   input    0 (0x0000)      2      force_x_n force_y_n" \
            in out
        assert "host_time: no plant_time_us" in out and "FC23 pair" not in out
    else:
        assert "1 Modbus requests per cycle" in out and "write (FC23 pair)" in out
        assert "substitutes: none" in out


def test_profile_check_refuses_in_one_line(tmp_path):
    """Every refusal of the list, through the CLI: exit 2, one line on stderr, no traceback."""
    for what, edit, line in REFUSALS:
        f = tmp_path / "p.json"
        f.write_text(json.dumps(_edit(edit)))
        r = _cli("profile", "check", str(f))
        assert r.returncode == 2, (what, r.stdout, r.stderr)
        assert r.stdout == ""
        assert r.stderr.startswith(f"brakebench: error: {line}"), (what, r.stderr)
        assert r.stderr.count("\n") == 1, (what, r.stderr)


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-70000, 70000) | st.floats() | st.text(max_size=12),
    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=8), c, max_size=3),
    max_leaves=6)


@given(st.sampled_from(["devices", "signals"]), st.integers(0, 21),
       st.sampled_from(["name", "device", "table", "address", "type", "word_order",
                        "byte_order", "scale", "offset", "bits", "port", "unit", "functions",
                        "watchdog", "timeout_s", "host"]),
       JSON_VALUES)
def test_any_bad_value_is_a_profile_error(kind, i, key, value):
    """Whatever value any field of the vendor profile gets, loading it either works or raises
    one ProfileError line: never another exception."""
    doc = vendor_doc()
    items = doc[kind]
    items[i % len(items)][key] = value
    try:
        p = load_profile(doc)
    except ProfileError as exc:
        assert "\n" not in str(exc) and str(exc).split(":", 1)[0]
    else:
        assert p.layout() is not None


def test_transfer_coding_refuses_missing_values_and_short_reads():
    lay = load_profile(vendor_doc()).layout()
    w = lay.plan("amp1").writes[0]
    with pytest.raises(RegisterMapError, match="no value for brake1_current_cmd_a"):
        lay.encode_transfer(w, {})
    r = lay.plan("encoders").reads[0]
    with pytest.raises(RegisterMapError, match=r"encoders @4096: need 8 words, got 7"):
        lay.decode_transfer(r, [0] * 7)
    assert lay.decode_transfer(r, [0xFFFF, 0xFFFF, 0, 5, 1, 0, 0x8000, 0]) == {
        "encoder1_counts": -1, "encoder2_counts": 5, "encoder3_counts": 65536,
        "encoder4_counts": -(2**31)}
    # the amplifiers' floats are low word first: 1.5 A is 0x3FC00000 -> [0x0000, 0x3FC0]
    assert lay.encode_transfer(w, {"brake1_current_cmd_a": 1.5}) == [0, 0x3FC0]
