"""The multi-device client (device/multidevice.py) against devices brakebench did not write:
pymodbus' own TCP server, laid out from examples/profiles/vendor_split.json
(tests/support/pymodbus_rig.py).

Covers: probe prints what is in the datastores and writes nothing (unless --write-zero);
exchange writes float32 currents and control bits where the profile says and reads encoders
and force with their scale, in both word orders; no FC23 (nor any code a device lacks) is ever
sent; a fault on ONE device (an exception, a stopped server) releases every other amplifier
within the failing exchange; ``brakebench timing --rig profile`` runs against the devices and
prints a round trip per device.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
from brakebench.device.multidevice import MultiDevice
from brakebench.device.protocol import (
    BrakeCommand,
    DeviceDisconnected,
    DeviceError,
    DeviceException,
    DeviceTimeout,
)
from brakebench.device.signals import FaultBits, StatusBits, WordOrder
from support.pymodbus_rig import PymodbusRig, low_first

ROOT = Path(__file__).resolve().parents[2]
VENDOR = ROOT / "examples" / "profiles" / "vendor_split.json"
NATIVE = ROOT / "examples" / "profiles" / "native.json"
AMPS = ("amp1", "amp2", "amp3", "amp4")
BRAKES = (1, 2, 3, 4)


def vendor_doc(order: str = "high_first") -> dict:
    doc = json.loads(VENDOR.read_text())
    for d in doc["devices"]:  # loopback replies under a loaded test host: patient timeouts
        d["timeout_s"] = 0.5
    return low_first(doc) if order == "low_first" else doc


@pytest.fixture(params=["as_shipped", "low_first"])
def rig(request, tmp_path):
    """The vendor rig as shipped (int32 high word first, float32 low word first), and with
    every 32-bit value low word first."""
    with PymodbusRig(vendor_doc(request.param), tmpdir=tmp_path) as r:
        yield r


def order(rig, name: str) -> str:
    return ("high_first" if rig.regmap[name].word_order is WordOrder.HIGH_FIRST
            else "low_first")


@pytest.fixture
def hrig(tmp_path):
    with PymodbusRig(vendor_doc(), tmpdir=tmp_path) as r:
        yield r


def _device(rig, concurrency: str = "select") -> MultiDevice:
    dev = MultiDevice(rig.layout, rig.profile, concurrency=concurrency)
    dev.connect()
    return dev


def _cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {**os.environ, "BRAKEBENCH_NO_REALTIME": "1"}
    return subprocess.run([sys.executable, "-m", "brakebench", *args], capture_output=True,
                          text=True, timeout=timeout, env=env, cwd=ROOT)


def _words32(value: int, order: str) -> list[int]:
    """An int32's two words, computed here (not by brakebench's codec)."""
    raw = value & 0xFFFFFFFF
    hi, lo = raw >> 16, raw & 0xFFFF
    return [hi, lo] if order == "high_first" else [lo, hi]


def _float_words(value: float, order: str) -> list[int]:
    import struct

    hi, lo = struct.unpack(">HH", struct.pack(">f", value))
    return [hi, lo] if order == "high_first" else [lo, hi]


def _seen_writes(rig, device: str) -> list:
    return [r for r in rig.requests[device] if r[3] is not None]


# ------------------------------------------------------------------ probe
def test_probe_prints_the_datastore_and_writes_nothing(hrig):
    hrig.set_words("encoder1_counts", _words32(-123456, order(hrig, "encoder1_counts")))
    hrig.set_words("encoder3_counts", _words32(40000, order(hrig, "encoder3_counts")))
    hrig.set_words("force_x_n", [125])  # int16 at 0.01 N per count: 1.25 N
    hrig.set_words("force_y_n", [(-250) & 0xFFFF])  # -2.5 N
    hrig.set_words("brake2_current_a", _float_words(0.75, order(hrig, "brake2_current_a")))
    hrig.set("brake4_status", 1)  # its fault bit
    r = _cli("probe", "--profile", str(hrig.profile_path))
    assert r.returncode == 0, r.stderr
    out = r.stdout
    rows = {ln.split()[0]: ln.split() for ln in out.splitlines()[2:] if ln.startswith("  ")}
    assert rows["encoder1_counts"][5] == "-123456"
    assert rows["encoder3_counts"][5] == "40000"
    assert float(rows["force_x_n"][5]) == pytest.approx(1.25)
    assert float(rows["force_y_n"][5]) == pytest.approx(-2.5)
    assert float(rows["brake2_current_a"][5]) == pytest.approx(0.75)
    assert rows["brake4_status"][5] == "0x0001" and "fault" in rows["brake4_status"][6]
    assert "nothing written" in out
    assert "θB3 +6.2832 rad" in out  # 40000 counts at the profile's 40000 counts/rev
    for name in hrig.devices:
        assert _seen_writes(hrig, name) == [], name


def test_probe_write_zero_releases_every_amplifier(hrig):
    for i in BRAKES:
        hrig.set(f"brake{i}_current_cmd_a", 1.5)
        hrig.set(f"brake{i}_control", 1)
    r = _cli("probe", "--profile", str(hrig.profile_path), "--write-zero")
    assert r.returncode == 0, r.stderr
    for i in BRAKES:
        assert hrig.get(f"brake{i}_current_cmd_a") == 0.0
        assert hrig.get(f"brake{i}_control") == 0


def test_probe_current_drives_one_brake_then_releases(hrig):
    r = _cli("probe", "--profile", str(hrig.profile_path), "--current", "2:0.3",
             "--seconds", "0.3")
    assert r.returncode == 0, r.stderr
    assert "held brake 2 at 0.3 A" in r.stdout
    n = "brake2_current_cmd_a"
    held = _float_words(0.3, order(hrig, n))
    sent = [w[3] for w in _seen_writes(hrig, "amp2") if w[1] == hrig.regmap[n].address]
    assert held in sent  # brake 2 was driven...
    for a in ("amp1", "amp3", "amp4"):  # ...alone
        addr = hrig.regmap[f"brake{a[-1]}_current_cmd_a"].address
        assert all(w[3] == [0, 0] for w in _seen_writes(hrig, a) if w[1] == addr)
    _released(hrig, AMPS)  # and released after
    r = _cli("probe", "--profile", str(hrig.profile_path), "--current", "2:99")
    assert r.returncode == 2 and "current_max_a" in r.stderr


def test_probe_refuses_a_profile_without_devices(tmp_path):
    p = tmp_path / "native.json"
    p.write_text(json.dumps({"name": "plain"}))
    r = _cli("probe", "--profile", str(p))
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "has no devices" in r.stderr


# ------------------------------------------------------------------ the cycle
@pytest.mark.parametrize("concurrency", ["select", "threads"])
def test_exchange_writes_currents_and_bits_and_reads_with_scale(rig, concurrency):
    cpr = rig.profile.encoder_counts_per_rev
    rig.set_words("encoder1_counts", _words32(cpr // 4, order(rig, "encoder1_counts")))
    rig.set_words("encoder2_counts", _words32(-cpr // 2, order(rig, "encoder2_counts")))
    rig.set_words("force_x_n", [150])
    rig.set_words("force_y_n", [(-20) & 0xFFFF])
    for i in BRAKES:
        n = f"brake{i}_current_a"
        rig.set_words(n, _float_words(0.25 * i, order(rig, n)))
    dev = _device(rig, concurrency)
    try:
        f = dev.exchange(BrakeCommand((0.5, 1.0, 1.5, 0.125), 7, enable=True))
        for i, c in zip(BRAKES, (0.5, 1.0, 1.5, 0.125), strict=True):
            n = f"brake{i}_current_cmd_a"
            assert rig.words(n) == _float_words(c, order(rig, n))
            ctl = rig.regmap[f"brake{i}_control"]
            assert rig.get(f"brake{i}_control") == dict(ctl.bits)["enable"]
        s = rig.profile.encoder_sign
        assert f.theta_b_rad[0] == pytest.approx(s[0] * math.pi / 2)
        assert f.theta_b_rad[1] == pytest.approx(-s[1] * math.pi)
        assert f.force_n == pytest.approx((1.5, -0.2))
        assert f.current_a == pytest.approx((0.25, 0.5, 0.75, 1.0))
        assert f.faults == 0 and f.status & StatusBits.ENABLED
        # fault reset: the reset bit of each control word; enable off clears enable
        dev.exchange(BrakeCommand((0.0,) * 4, 8, enable=False, fault_reset=True))
        for i in BRAKES:
            bits = dict(rig.regmap[f"brake{i}_control"].bits)
            assert rig.get(f"brake{i}_control") == bits["fault_reset"]
        # one brake's fault bit: FAULT status and an AMPLIFIER fault
        rig.set("brake3_status", dict(rig.regmap["brake3_status"].bits)["fault"])
        f = dev.exchange(BrakeCommand((0.0,) * 4, 9, enable=True))
        assert f.faults == FaultBits.AMPLIFIER and f.status & StatusBits.FAULT
        # the substitutes: a counter that moves with each good read, host time
        f2 = dev.exchange(BrakeCommand((0.0,) * 4, 10, enable=True))
        assert f2.counter == f.counter + 1 and f2.t_s >= f.t_s
        info = dev.info()
        assert {"host_time", "read_success", "device_timeouts"} <= set(info["substitutes"])
        assert [d["name"] for d in info["devices"]] == [d.name for d in rig.layout.devices]
        assert all(d["roundtrip_us"]["n"] >= 4 for d in info["devices"])
    finally:
        dev.close()


@pytest.mark.parametrize("bad", [math.inf, math.nan, -math.inf])
def test_a_non_finite_current_is_refused_never_clamped(hrig, bad):
    from brakebench.device.signals import RegisterMapError

    dev = _device(hrig)
    try:
        dev.exchange(BrakeCommand((0.5, 0.5, 0.5, 0.5), 1, enable=True))
        n = len(_seen_writes(hrig, "amp3"))
        with pytest.raises(RegisterMapError, match="brake3_current_cmd_a"):
            dev.exchange(BrakeCommand((0.5, 0.5, bad, 0.5), 2, enable=True))
        assert len(_seen_writes(hrig, "amp3")) == n  # nothing written
        assert hrig.get("brake3_current_cmd_a") == 0.5
    finally:
        dev.close()


def test_no_fc23_nor_a_code_a_device_lacks(hrig):
    dev = _device(hrig)
    try:
        for k in range(20):
            dev.exchange(BrakeCommand((0.1, 0.2, 0.3, 0.4), k, enable=True))
        dev.write(BrakeCommand((0.0,) * 4, 21, enable=False))
        dev.read_every_signal()
    finally:
        dev.close()
    assert 23 not in hrig.functions_seen()
    for name, d in hrig.devices.items():
        seen = {r[0] for r in hrig.requests[name]}
        assert seen and seen <= set(d.functions), (name, seen)


# ------------------------------------------------------------------ safety on any rig
def _armed(rig, concurrency: str = "select") -> MultiDevice:
    dev = _device(rig, concurrency)
    dev.exchange(BrakeCommand((1.0, 1.25, 1.5, 1.75), 1, enable=True))
    for i in BRAKES:
        assert rig.get(f"brake{i}_current_cmd_a") > 0 and rig.get(f"brake{i}_control") & 1
    return dev


def _released(rig, amps) -> None:
    for a in amps:
        i = int(a[-1])
        assert rig.get(f"brake{i}_current_cmd_a") == 0.0, a
        enable = dict(rig.regmap[f"brake{i}_control"].bits)["enable"]
        assert not rig.get(f"brake{i}_control") & enable, a


@pytest.mark.parametrize("concurrency", ["select", "threads"])
@pytest.mark.parametrize("failing", ["force", "amp2", "encoders"])
def test_an_exception_from_one_device_releases_every_other_amplifier(hrig, failing,
                                                                     concurrency):
    dev = _armed(hrig, concurrency)
    try:
        hrig.fail[failing] = 4  # exception 04 (device failure) to everything it is asked
        with pytest.raises(DeviceException) as ei:
            dev.exchange(BrakeCommand((1.0, 1.25, 1.5, 1.75), 2, enable=True))
        msg = str(ei.value)
        assert msg.startswith(failing) and "exception 4" in msg and "@" in msg
        # released within that one exchange: nothing else was called, nothing closed
        _released(hrig, [a for a in AMPS if a != failing])
    finally:
        dev.close()


@pytest.mark.parametrize("concurrency", ["select", "threads"])
def test_a_stopped_device_releases_every_other_amplifier(hrig, concurrency):
    dev = _armed(hrig, concurrency)
    try:
        hrig.stop_port(hrig.devices["amp3"].port)
        with pytest.raises((DeviceDisconnected, DeviceTimeout)) as ei:
            dev.exchange(BrakeCommand((1.0, 1.25, 1.5, 1.75), 2, enable=True))
        assert str(ei.value).startswith("amp3")
        _released(hrig, ("amp1", "amp2", "amp4"))
    finally:
        dev.close()


def test_a_bad_value_releases_every_amplifier(hrig):
    dev = _armed(hrig)
    try:
        n = "brake1_current_a"  # a NaN measured current
        hrig.set_words(n, _float_words(math.nan, order(hrig, n)))
        with pytest.raises(DeviceError) as ei:
            dev.exchange(BrakeCommand((1.0, 1.25, 1.5, 1.75), 2, enable=True))
        assert "brake1_current_a" in str(ei.value) and str(ei.value).startswith("amp1")
        _released(hrig, AMPS)
    finally:
        dev.close()


def test_native_map_as_one_fc23_device_and_its_heartbeat_echo_checked(tmp_path):
    """examples/profiles/native.json served by pymodbus: one FC23 per cycle (write the
    command block, read the inputs), the watchdog written at connect, the echo checked: an
    echo that stops following the heartbeat is a fault that first releases the brakes."""
    doc = json.loads(NATIVE.read_text())
    for d in doc["devices"]:
        d["timeout_s"] = 0.5
    with PymodbusRig(doc, tmpdir=tmp_path) as rig:
        dev = _device(rig)
        try:
            for k in range(1, 6):
                f = dev.exchange(BrakeCommand((0.5, 0.25, 0.0, 1.0), k, enable=True))
                assert f.heartbeat_echo == k and f.counter == k
            assert rig.get("brake1_current_cmd_a") == pytest.approx(0.5)
            assert rig.get("command") & 1 and rig.get("heartbeat") == 5
            assert rig.get("watchdog_timeout_ms") == rig.layout.devices[0].watchdog_timeout_ms
            assert "no_echo_check" not in dev.info()["substitutes"]
            rig.echo = False  # the rig stops applying commands: its echo sticks
            with pytest.raises(DeviceError) as ei:
                dev.exchange(BrakeCommand((0.5, 0.25, 0.0, 1.0), 7, enable=True))
            assert "heartbeat_echo" in str(ei.value) and str(ei.value).startswith("rig ")
            assert rig.get("brake1_current_cmd_a") == 0.0 and rig.get("brake4_current_cmd_a") == 0
            assert not rig.get("command") & 1
        finally:
            dev.close()
        seen = rig.functions_seen()
        assert 23 in seen and seen <= {3, 6, 16, 23}


# ------------------------------------------------------------------ the bench
def test_timing_against_the_pymodbus_devices(hrig):
    hrig.rest_at_start_pose()
    r = _cli("timing", "--rig", "profile", "--profile", str(hrig.profile_path),
             "--seconds", "2", "--rate", "200", "--no-rt", "--emulator-priority", "normal",
             timeout=180)
    assert r.returncode in (0, 1), r.stderr  # 1: a timing target missed (no timing asserts)
    lines = r.stdout.splitlines()
    for name in hrig.devices:
        row = [ln for ln in lines if ln.strip().startswith(f"device {name} ")]
        assert row and "round trip p50" in row[0] and "p50 -" not in row[0], r.stdout
    assert any(ln.strip().startswith("substitutes: ") and "host_time" in ln for ln in lines)
    for name in hrig.devices:  # the bench talked to every device, never with FC23
        assert hrig.requests[name]
    assert 23 not in hrig.functions_seen()


def test_profile_rig_combinations_refused_in_one_line(tmp_path):
    plain = tmp_path / "plain.json"
    plain.write_text(json.dumps({"name": "plain"}))
    r = _cli("timing", "--rig", "profile", "--profile", str(plain), "--seconds", "1")
    assert r.returncode == 2 and "rig: profile needs a profile with devices" in r.stderr
    doc = vendor_doc()
    vp = tmp_path / "vendor.json"
    vp.write_text(json.dumps(doc))
    r = _cli("timing", "--rig", "modbus://127.0.0.1:1502", "--profile", str(vp),
             "--seconds", "1")
    assert r.returncode == 2 and "use --rig profile" in r.stderr
    assert r.stderr.count("\n") == 1
    r = _cli("run", str(ROOT / "examples" / "wall_following.json"), "--profile", str(vp),
             "--transport", "inprocess", "--data-dir", str(tmp_path))
    assert r.returncode == 2 and r.stderr.count("\n") == 1
    assert "inprocess serves the native register map only" in r.stderr


def test_bench_against_the_devices_one_fault_releases_and_says_which(hrig, tmp_path):
    """The bench process with ``--rig profile``: arms against the pymodbus devices, shows the
    substitutes and the per-device round trips in its status (GET /api/bench/rig), and a
    fault on the force sensor alone latches naming it, every amplifier released."""
    from brakebench.runtime.client import BenchClient
    from support.loop import wait_until

    hrig.rest_at_start_pose()
    client = BenchClient.spawn(rig="profile", profile=str(hrig.profile_path),
                               data_dir=tmp_path / "data", realtime=False, rate_hz=200.0)
    try:
        def armed():
            st = client.status()
            if st["state"] == "idle" and st["rig"]["link_ok"]:
                try:
                    client.arm()
                except Exception:  # noqa: BLE001 - not fresh yet: again
                    return False
            return client.status()["state"] == "armed"

        assert wait_until(armed, 60.0, 0.1)
        assert wait_until(lambda: all(hrig.get(f"brake{i}_control") & 1 for i in BRAKES), 30.0)
        rig = client.status()["rig"]
        assert rig["kind"] == "modbus-multi" and "host_time" in rig["substitutes"]
        assert {d["name"] for d in rig["devices"]} == set(hrig.devices)
        assert all(d["roundtrip_us"]["p50"] is not None for d in rig["devices"])
        hrig.fail["force"] = 4
        assert wait_until(lambda: client.status()["state"] == "faulted", 30.0, 0.02)
        st = client.status()
        assert "force" in st["fault"] and "exception 4" in st["fault"], st["fault"]
        _released(hrig, AMPS)
    finally:
        client.close()


def test_run_with_a_devices_profile_on_the_emulator_records_the_substitutes(tmp_path):
    """``brakebench run --profile vendor_split.json`` (``--rig emulator``, lockstep): the
    emulator serves the profile's devices, the bench talks to them, and the run's numerics
    record the substitutes (plant time from the lockstep periods) and the devices."""
    r = _cli("run", str(ROOT / "examples" / "wall_following.json"), "--profile", str(VENDOR),
             "--data-dir", str(tmp_path), "--summary-json", timeout=300)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["status"] == "completed"
    num = summary.get("numerics", summary)
    assert num["substitutes"][0] == "cycle_time" and "read_success" in num["substitutes"]
    assert [d["name"] for d in num["devices"]] == [
        "encoders", "amp1", "amp2", "amp3", "amp4", "force"]


def test_serve_with_rig_profile_shows_the_devices(hrig, tmp_path):
    """``brakebench serve --rig profile``: GET /api/bench/rig names every device with its
    round trip, and the substitutes."""
    import httpx
    from support.loop import wait_until
    from support.pymodbus_rig import free_ports

    (port,) = free_ports(1)
    token = "tok-" + "0123456789abcdef"
    env = {**os.environ, "BRAKEBENCH_NO_REALTIME": "1", "BRAKEBENCH_TOKEN": token}
    p = subprocess.Popen([sys.executable, "-m", "brakebench", "serve", "--rig", "profile",
                          "--profile", str(hrig.profile_path), "--port", str(port),
                          "--data-dir", str(tmp_path / "data")], env=env, cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    got = {}

    def rig_up():
        try:
            r = httpx.get(f"http://127.0.0.1:{port}/api/bench/rig", timeout=5,
                          headers={"Authorization": f"Bearer {token}"})
        except httpx.HTTPError:
            return False
        got.update(r.json() if r.status_code == 200 else {})
        return bool(got.get("link_ok")) and all(
            d["roundtrip_us"]["p50"] is not None for d in got.get("devices", []))

    try:
        assert wait_until(rig_up, 90.0, 0.2), got
        assert got["kind"] == "modbus-multi"
        assert [d["name"] for d in got["devices"]] == [d.name for d in hrig.layout.devices]
        assert set(got["substitutes"]) >= {"host_time", "read_success", "device_timeouts"}
    finally:
        p.terminate()
        p.communicate(timeout=60)


@pytest.mark.parametrize("concurrency", ["select", "threads"])
def test_amplifiers_sharing_one_port_by_unit(tmp_path, concurrency):
    """Four amplifiers behind one gateway (one port, units 1..4): one connection, each
    device's words at its unit; an exception from one unit releases the other three on that
    same connection."""
    doc = vendor_doc()
    for d in doc["devices"]:
        if d["name"].startswith("amp"):
            d["port"], d["unit"] = 5022, int(d["name"][-1])
    with PymodbusRig(doc, tmpdir=tmp_path) as rig:
        dev = _device(rig, concurrency)
        try:
            assert len(dev.info()["connections"]) == 3
            dev.exchange(BrakeCommand((0.25, 0.5, 0.75, 1.0), 1, enable=True))
            for i, c in zip(BRAKES, (0.25, 0.5, 0.75, 1.0), strict=True):
                assert rig.get(f"brake{i}_current_cmd_a") == c
            rig.fail["amp2"] = 4
            with pytest.raises(DeviceException) as ei:
                dev.exchange(BrakeCommand((0.25, 0.5, 0.75, 1.0), 2, enable=True))
            assert str(ei.value).startswith("amp2") and "unit 2" in str(ei.value)
            _released(rig, ("amp1", "amp3", "amp4"))
        finally:
            dev.close()


def test_run_the_wall_experiment_against_the_pymodbus_devices(hrig, tmp_path):
    """``brakebench run --rig profile`` with §8's document against pymodbus-served devices: the
    run completes (the handle rests: these devices have no plant), its numerics name the
    devices and the substitutes, and only the function codes the devices list were sent."""
    hrig.rest_at_start_pose()
    r = _cli("run", str(ROOT / "examples" / "wall_following.json"), "--rig", "profile",
             "--profile", str(hrig.profile_path), "--data-dir", str(tmp_path), "--summary-json",
             "--control-rate-hz", "200", timeout=300)
    assert r.returncode == 0, r.stderr + r.stdout[-3000:]  # a fault's reason is in the summary
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["status"] == "completed" and summary["cycles"] > 0
    num = summary["numerics"]
    assert num["rig"] == "profile" and "host_time" in num["substitutes"]
    assert [d["name"] for d in num["devices"]] == list(hrig.devices)
    assert hrig.functions_seen() <= {3, 4, 16}
