"""The emulator serving a profile's devices (``brakebench emulator --profile``).

The vendor-style split rig (``examples/profiles/vendor_split.json``): an encoder
card (int32, high word first, at 0x1000, FC3/FC4 only), four brake amplifiers each its own
device (float32 setpoint at 0x2000, low word first, measured current after it, status word
0x3000 with a fault bit, control word 0x3001 with enable bit 0 and reset bit 7, a 100 ms
watchdog each), a force sensor (int16 at 0.01 N per count, FC4 only), no FC23; each on its
own free port. Talked to with pymodbus' own client, decoded here with ``struct`` (not the
model's codec), over loopback.
"""

from __future__ import annotations

import dataclasses
import json
import math
import queue
import struct
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from brakebench.device.profile import load_profile
from brakebench.device.signals import WordOrder
from brakebench.emulator import sensors
from brakebench.emulator.profilerig import parse_device_line
from brakebench.emulator.profileserver import run_profile_in_thread
from pymodbus.client import ModbusTcpClient
from support.loop import wait_until

ROOT = Path(__file__).resolve().parents[2]
VENDOR = ROOT / "examples" / "profiles" / "vendor_split.json"
EXAMPLE = ROOT / "examples" / "wall_following.json"
ENC, CMD, MEAS, STATUS, CONTROL = 0x1000, 0x2000, 0x2002, 0x3000, 0x3001
ENABLE, RESET, FAULT = 0x0001, 0x0080, 0x0001
AMPS = ("amp1", "amp2", "amp3", "amp4")


def _profile():
    return load_profile(VENDOR)


#: the amplifiers' float32 word order, as the profile declares it
LOW_FIRST = _profile().layout().regmap["brake1_current_cmd_a"].word_order is WordOrder.LOW_FIRST


def _f32(v: float) -> list[int]:
    w = list(struct.unpack(">HH", struct.pack(">f", v)))
    return w[::-1] if LOW_FIRST else w


def _from_f32(words) -> float:
    w = list(words)
    return struct.unpack(">f", struct.pack(">HH", *(w[::-1] if LOW_FIRST else w)))[0]


def _counts(words) -> list[int]:
    return [struct.unpack(">i", struct.pack(">HH", words[k], words[k + 1]))[0]
            for k in range(0, 8, 2)]


class Rig:
    """One pymodbus client per served device."""

    def __init__(self, emu):
        self.emu = emu
        self.c = {n: ModbusTcpClient(h, port=p, timeout=5, retries=0)
                  for n, (h, p) in emu.addresses.items()}
        for c in self.c.values():
            assert c.connect()

    def close(self):
        for c in self.c.values():
            c.close()

    def ok(self, rr):
        assert not rr.isError(), rr
        return rr

    def encoders(self) -> list[int]:
        return _counts(self.ok(self.c["encoders"].read_holding_registers(
            ENC, count=8, device_id=1)).registers)

    def force(self) -> tuple[float, float]:
        w = self.ok(self.c["force"].read_input_registers(0, count=2, device_id=1)).registers
        return tuple(struct.unpack(">h", struct.pack(">H", x))[0] * 0.01 for x in w)

    def command(self, amp: str, current_a: float, control: int) -> None:
        self.ok(self.c[amp].write_registers(CMD, _f32(current_a), device_id=1))
        self.ok(self.c[amp].write_register(CONTROL, control, device_id=1))

    def measured(self, amp: str) -> float:
        return _from_f32(self.ok(self.c[amp].read_holding_registers(
            MEAS, count=2, device_id=1)).registers)

    def status(self, amp: str) -> int:
        return self.ok(self.c[amp].read_holding_registers(STATUS, count=1,
                                                          device_id=1)).registers[0]


def _serve(**kw):
    kw.setdefault("design", "after")
    return run_profile_in_thread(_profile(), **kw)


def test_each_device_on_its_own_port_reads_the_declared_types():
    doc = json.loads(EXAMPLE.read_text())
    with _serve(mode="lockstep", script=doc, lockstep_hold_s=2.0) as emu:
        assert len({p for _, p in emu.addresses.values()}) == 6  # six devices, six ports
        rig = Rig(emu)
        try:
            for _ in range(400):  # the hand moves the handle and pushes on it
                for amp in AMPS:
                    rig.command(amp, 0.0, 0)
                counts = rig.encoders()
                fx, fy = rig.force()
            plant = emu.call(lambda p: (sensors.encoder_counts(p.rig.plant, p.rig.state),
                                        p.value("force_x_n"), p.value("force_y_n")))
            assert counts == list(plant[0])  # int32, high word first, at 0x1000
            assert len(set(counts)) > 1 and any(abs(c) > 100 for c in counts)
            # int16 at 0.01 N per count, FC4
            assert math.isclose(fx, round(plant[1] / 0.01) * 0.01, abs_tol=1e-9)
            assert math.isclose(fy, round(plant[2] / 0.01) * 0.01, abs_tol=1e-9)
            assert abs(fx) + abs(fy) > 0.05, (fx, fy)
        finally:
            rig.close()


def test_a_current_written_with_enable_is_measured_and_without_it_is_not():
    with _serve(mode="lockstep", lockstep_hold_s=2.0) as emu:
        rig = Rig(emu)
        try:
            for _ in range(20):  # current, no enable: nothing flows
                for amp in AMPS:
                    rig.command(amp, 1.25, 0)
                assert rig.measured("amp3") == 0.0
            assert emu.call(lambda p: p.bank.output_a) == (0.0,) * 4
            for _ in range(300):  # with enable (a brake lag, if modelled, settles)
                for k, amp in enumerate(AMPS):
                    rig.command(amp, 0.5 + 0.25 * k, ENABLE)
                got = [rig.measured(a) for a in AMPS]
            assert got == pytest.approx([0.5, 0.75, 1.0, 1.25], abs=1e-3)
            # the setpoint reads back as written (float32), the status has no fault
            for k, amp in enumerate(AMPS):
                w = rig.ok(rig.c[amp].read_holding_registers(CMD, count=2,
                                                             device_id=1)).registers
                assert _from_f32(w) == 0.5 + 0.25 * k
                assert rig.status(amp) & FAULT == 0
        finally:
            rig.close()


def test_function_codes_a_device_lacks_get_exception_01_and_bad_requests_02_03():
    with _serve(mode="lockstep", lockstep_hold_s=0.01) as emu:
        rig = Rig(emu)
        try:
            c = rig.c
            # no FC23 anywhere
            rr = c["amp1"].readwrite_registers(read_address=MEAS, read_count=2,
                                               write_address=CMD, values=_f32(0.1),
                                               device_id=1)
            assert rr.isError() and rr.exception_code == 1, rr
            # the encoder card reads only
            rr = c["encoders"].write_registers(ENC, [0, 0], device_id=1)
            assert rr.isError() and rr.exception_code == 1, rr
            rr = c["encoders"].write_register(ENC, 0, device_id=1)
            assert rr.isError() and rr.exception_code == 1, rr
            # the force sensor: FC4 only
            rr = c["force"].read_holding_registers(0, count=2, device_id=1)
            assert rr.isError() and rr.exception_code == 1, rr
            # amplifiers list 3, 6, 16: not FC4, not coils
            rr = c["amp2"].read_input_registers(MEAS, count=2, device_id=1)
            assert rr.isError() and rr.exception_code == 1, rr
            rr = c["amp2"].read_coils(0, count=1, device_id=1)
            assert rr.isError() and rr.exception_code == 1, rr
            # outside a device's signals: 02
            rr = c["encoders"].read_holding_registers(ENC - 1, count=2, device_id=1)
            assert rr.isError() and rr.exception_code == 2, rr
            rr = c["amp1"].read_holding_registers(MEAS, count=3, device_id=1)
            assert rr.isError() and rr.exception_code == 2, rr
            rr = c["amp1"].write_registers(MEAS, _f32(1.0), device_id=1)  # read-only
            assert rr.isError() and rr.exception_code == 2, rr
            rr = c["amp1"].write_register(CMD, 0, device_id=1)  # half a float32
            assert rr.isError() and rr.exception_code == 2, rr
            # a bad value: 03, and nothing applied
            for bad in (math.nan, math.inf, -0.5):
                rr = c["amp1"].write_registers(CMD, _f32(bad), device_id=1)
                assert rr.isError() and rr.exception_code == 3, (bad, rr)
            assert emu.call(lambda p: p.written["brake1_current_cmd_a"]) == 0
            # another unit on a device's port: 0B
            rr = c["force"].read_input_registers(0, count=2, device_id=7)
            assert rr.isError() and rr.exception_code == 0x0B, rr
            # the card lists FC4, but its counters are holding registers: no input there
            rr = c["encoders"].read_input_registers(ENC, count=8, device_id=1)
            assert rr.isError() and rr.exception_code == 2, rr
        finally:
            rig.close()


def test_a_stopped_writer_trips_its_own_amplifiers_watchdog_and_fault_reset_clears_it():
    with _serve(mode="realtime") as emu:
        rig = Rig(emu)
        try:
            for _ in range(5):  # amp2 commanded: its watchdog is armed
                rig.command("amp2", 0.75, ENABLE)
            assert emu.call(lambda p: p.bank.output_a[1]) == 0.75
            assert rig.status("amp2") & FAULT == 0
            # the writer stops: the 100 ms watchdog releases brake 2 and latches its fault
            assert wait_until(lambda: rig.status("amp2") & FAULT, 30.0)
            assert emu.call(lambda p: p.bank.output_a[1]) == 0.0
            assert wait_until(lambda: rig.measured("amp2") == 0.0, 30.0)
            # the other amplifiers have their own watchdogs: never commanded, never tripped
            assert all(rig.status(a) & FAULT == 0 for a in ("amp1", "amp3", "amp4"))
            # still latched while the writer commands again without a reset
            rig.command("amp2", 0.75, ENABLE)
            assert rig.status("amp2") & FAULT
            assert emu.call(lambda p: p.bank.output_a[1]) == 0.0

            def reset_and_command() -> bool:
                rig.command("amp2", 0.75, ENABLE | RESET)  # rising reset: fault cleared
                rig.command("amp2", 0.75, ENABLE)
                return rig.status("amp2") & FAULT == 0 and emu.call(
                    lambda p: p.bank.output_a[1]) == 0.75
            assert wait_until(reset_and_command, 30.0)
        finally:
            rig.close()


def _scripted_run(order: str, noise: bool = False) -> list:
    """A lockstep run of 400 cycles with currents that change by cycle; ``order``: "writes"
    (every amplifier written, then the encoders and the force read) or "reads" (those reads
    sent first, from another thread, while the amplifiers are written). ``noise``: the force
    sensor's noise on (drawn once per plant sample, whatever reads it first)."""
    doc = json.loads(EXAMPLE.read_text())
    if noise:
        doc["fidelity"] = {"level": "rigid", "sensor_noise": True}
    out: list = []
    with _serve(mode="lockstep", script=doc, lockstep_hold_s=10.0) as emu:
        rig = Rig(emu)
        jobs: queue.Queue = queue.Queue()
        done: queue.Queue = queue.Queue()

        def reader():
            while jobs.get() is not None:
                done.put((rig.force(), rig.encoders()))

        t = threading.Thread(target=reader, daemon=True)
        t.start()
        try:
            for k in range(400):  # the hand holds still for 0.2 s, then moves the handle
                cur = 0.25 * ((k // 20) % 3)  # braking on and off
                if order == "reads":
                    jobs.put(1)
                for b, amp in enumerate(AMPS):
                    rig.command(amp, cur if (k + b) % 7 else 0.0, ENABLE)
                if order == "writes":
                    out.append((rig.force(), rig.encoders()))
                else:
                    out.append(done.get(timeout=30))
        finally:
            jobs.put(None)
            t.join(10)
            rig.close()
    return out


def test_lockstep_is_deterministic_whatever_the_order_the_devices_are_served_in():
    a = _scripted_run("writes")
    b = _scripted_run("writes")
    c = _scripted_run("reads")
    assert a == b
    assert a == c  # a read that came before the cycle's writes waited for them
    assert len({tuple(enc) for _, enc in a}) > 10  # the handle moved


def test_lockstep_sensor_noise_is_drawn_once_per_sample_whatever_the_order():
    a = _scripted_run("writes", noise=True)
    c = _scripted_run("reads", noise=True)
    assert a == c
    assert len({f for f, _ in a[:150]}) > 20  # the hand holds still: only the noise varies


def test_the_emulator_process_prints_one_line_per_device_with_its_port(tmp_path):
    from brakebench.runtime.bench.supervision import EmulatorChild as EmulatorProcess

    emu = EmulatorProcess.start("after", None, "lockstep", 1000.0, tmp_path,
                                {"profile": str(VENDOR), "free_ports": True})
    try:
        assert set(emu.devices) == {"encoders", *AMPS, "force"}
        assert len({p for _, p in emu.devices.values()}) == 6
        assert "profile vendor-split" in emu.banner
        h, p = emu.devices["encoders"]
        c = ModbusTcpClient(h, port=p, timeout=5, retries=0)
        assert c.connect()
        try:
            rr = c.write_registers(ENC, [0, 0], device_id=1)
            assert rr.isError() and rr.exception_code == 1
        finally:
            c.close()
    finally:
        emu.stop()
    from brakebench.emulator.server import spawn_emulator_process

    with spawn_emulator_process(profile=str(VENDOR), free_ports=True, mode="realtime") as e:
        assert set(e.devices) == {"encoders", *AMPS, "force"}
        assert e.port == e.devices["encoders"][1]
    assert parse_device_line("brakebench emulator: device amp1 unit 3 listening on "
                             "127.0.0.1:5022") == ("amp1", 3, "127.0.0.1", 5022)
    assert parse_device_line("brakebench emulator: listening on 127.0.0.1:5022 (x)") is None


def _pointed(layout, addresses):
    """``layout`` with each device at the address the emulator bound for it."""
    from brakebench.device.layout import RigLayout

    devs = tuple(dataclasses.replace(d, host=addresses[d.name][0], port=addresses[d.name][1])
                 for d in layout.devices)
    return RigLayout(layout.name, devs, layout.regmap, layout.substitutes)


def _commands(n: int):
    from brakebench.device.protocol import BrakeCommand

    for k in range(n):
        cur = 0.25 * ((k // 20) % 3)  # exact in uint16 mA and in float32
        yield BrakeCommand((cur, cur, 0.0 if k % 5 else cur, cur), k + 1)


def _multidevice_run(path: Path, n: int = 400) -> list:
    """The project's multi-device client (all devices at once) against the emulator serving
    ``path``, lockstep, under the wall-following hand."""
    from brakebench.device.multidevice import MultiDevice

    prof = load_profile(path)
    with run_profile_in_thread(prof, mode="lockstep", design="after",
                               script=json.loads(EXAMPLE.read_text())) as emu:
        dev = MultiDevice(_pointed(prof.layout(), emu.addresses), prof, timeout_s=5.0)
        dev.connect()
        try:
            return [dev.exchange(cmd) for cmd in _commands(n)]
        finally:
            dev.close()


def _native_run(n: int = 400) -> list:
    """The native map served natively (FC23 lane) to the native client, the same commands."""
    from brakebench.device.modbus import ModbusDevice
    from brakebench.emulator.server import run_emulator_in_thread

    prof = load_profile(None)
    with run_emulator_in_thread(design="after", mode="lockstep",
                                script=json.loads(EXAMPLE.read_text())) as emu:
        dev = ModbusDevice("127.0.0.1", emu.port, prof, timeout_s=5.0)
        dev.connect()
        try:
            return [dev.exchange(cmd) for cmd in _commands(n)]
        finally:
            dev.close()


def test_the_multidevice_client_drives_both_example_profiles_as_the_native_map_does():
    """Lockstep over the six-device vendor rig (concurrent connections) is deterministic, and
    the same plant under the same commands reads the same brake angles as the native map
    (served natively, and as the native profile through the profile path); the force differs
    only by the vendor sensor's 0.01 N quantum."""
    vendor = _multidevice_run(VENDOR)
    again = _multidevice_run(VENDOR)
    native_profile = _multidevice_run(ROOT / "examples" / "profiles" / "native.json")
    native = _native_run()
    assert [f.theta_b_rad for f in vendor] == [f.theta_b_rad for f in again]
    assert [f.force_n for f in vendor] == [f.force_n for f in again]
    assert len({f.theta_b_rad for f in vendor}) > 50  # the handle moved
    theta = [f.theta_b_rad for f in native]
    assert [f.theta_b_rad for f in native_profile] == theta
    assert [f.theta_b_rad for f in vendor] == theta
    for v, m in zip(vendor, native, strict=True):
        assert all(abs(a - b) <= 0.005 + 1e-9 for a, b in zip(v.force_n, m.force_n, strict=True))
    assert [f.current_a for f in vendor] == [f.current_a for f in native]
    assert all(f.faults == 0 for f in (*vendor, *native_profile))


def _brakebench_run(tmp_path: Path, name: str, *extra: str) -> tuple[dict, object]:
    """``brakebench run examples/wall_following.json --rig emulator [extra]`` in lockstep (the
    default), as its own process; its summary and its log."""
    from brakebench.runtime.logwriter import read_log

    d = tmp_path / name
    r = subprocess.run([sys.executable, "-m", "brakebench", "run", str(EXAMPLE), "--rig",
                        "emulator", "--data-dir", str(d), "--summary-json", *extra],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-2000:])
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    return summary, read_log(summary["log_path"])


def _same_log(a, b) -> list[str]:
    """The columns where two logs differ (NaN equal to NaN; the host's timing and the loop's
    own cycle count at the start left out)."""
    skip = {"lateness_us", "compute_us", "io_us", "period_us", "cycle"}
    out = []
    for c in a.column_names:
        if c in skip:
            continue
        x, y = a[c].to_pylist(), b[c].to_pylist() if c in b.column_names else None
        if y is None or len(x) != len(y) or any(
                p != q and not (isinstance(p, float) and isinstance(q, float)
                                and math.isnan(p) and math.isnan(q))
                for p, q in zip(x, y, strict=True)):
            out.append(c)
    return out


def test_brakebench_run_over_the_vendor_profile_completes_close_to_the_native_run(tmp_path):
    """End to end: the bench starts the emulator serving the profile (free ports), points the
    multi-device client at them and runs the experiment in lockstep.

    * The native profile (the native map as one FC23 device) through this path writes the same
      log as the native map served natively: every column but the host's timing.
    * The vendor rig twice: the same log (deterministic over six concurrent connections).
    * The vendor rig against the native run: the same plant, but its force sensor quantises
      to 0.01 N (int16) where the native map carries float32, and its setpoints are float32
      where the native map has 1 mA steps, so the closed loop drifts apart a little: the
      summary is compared loosely (same status, duration and stuck time; the distance along
      the wall within 1 %, the largest gamma within 3 degrees, the largest penetration within
      1 mm of each other)."""
    native, native_log = _brakebench_run(tmp_path, "native")
    native_profile, np_log = _brakebench_run(
        tmp_path, "native-profile", "--profile", str(ROOT / "examples/profiles/native.json"))
    vendor, vendor_log = _brakebench_run(tmp_path, "vendor", "--profile", str(VENDOR))
    again, again_log = _brakebench_run(tmp_path, "vendor-again", "--profile", str(VENDOR))
    assert native["status"] == native_profile["status"] == vendor["status"] == "completed"
    assert _same_log(native_log, np_log) == []
    assert _same_log(vendor_log, again_log) == []
    assert [d["name"] for d in vendor["numerics"]["devices"]] == ["encoders", *AMPS, "force"]
    assert vendor["duration_s"] == pytest.approx(native["duration_s"], abs=1e-6)
    assert vendor["cycles"] == native["cycles"]
    assert vendor["stuck_s"] == pytest.approx(native["stuck_s"], abs=0.01)
    assert vendor["distance_along_wall_m"] == pytest.approx(native["distance_along_wall_m"],
                                                            rel=0.01)
    assert abs(vendor["max_gamma_deg"] - native["max_gamma_deg"]) < 3.0
    assert abs(vendor["max_penetration_m"] - native["max_penetration_m"]) < 1e-3


def _shared_port_profile() -> dict:
    """The vendor rig on two ports: encoder card (unit 2) and force sensor (unit 3) share one,
    the four amplifiers (units 11..14) the other; encoders low word first with swapped bytes,
    the force a float32 input with an offset."""
    doc = json.loads(VENDOR.read_text())
    units = {"encoders": 2, "force": 3, "amp1": 11, "amp2": 12, "amp3": 13, "amp4": 14}
    for d in doc["devices"]:
        d["unit"] = units[d["name"]]
        d["port"] = 5101 if d["name"] in ("encoders", "force") else 5102
    for s in doc["signals"]:
        if s["name"].startswith("encoder"):
            s.update(word_order="low_first", byte_order="swapped")
        if s["name"].startswith("force"):
            s.update(type="float32", scale=1.0, offset=0.5,
                     address=2 * int(s["name"] == "force_y_n"))
    return doc


def test_devices_sharing_a_port_are_told_apart_by_unit_in_any_word_and_byte_order():
    doc = json.loads(EXAMPLE.read_text())
    prof = load_profile(_shared_port_profile())
    with run_profile_in_thread(prof, mode="lockstep", design="after", script=doc,
                               lockstep_hold_s=2.0) as emu:
        ports = {n: p for n, (_, p) in emu.addresses.items()}
        assert len(set(ports.values())) == 2
        assert ports["encoders"] == ports["force"] and ports["amp1"] == ports["amp4"]
        enc = ModbusTcpClient("127.0.0.1", port=ports["encoders"], timeout=5, retries=0)
        amps = ModbusTcpClient("127.0.0.1", port=ports["amp1"], timeout=5, retries=0)
        assert enc.connect() and amps.connect()
        try:
            for _ in range(300):
                for u in (11, 12, 13, 14):
                    assert not amps.write_registers(CMD, _f32(0.0), device_id=u).isError()
                    assert not amps.write_register(CONTROL, 0, device_id=u).isError()
                w = enc.read_holding_registers(ENC, count=8, device_id=2).registers
                f = enc.read_input_registers(0, count=4, device_id=3).registers
            plant = emu.call(lambda p: (sensors.encoder_counts(p.rig.plant, p.rig.state),
                                        p.value("force_x_n"), p.value("force_y_n")))

            def swap(x: int) -> int:
                return ((x & 0xFF) << 8) | (x >> 8)
            counts = [struct.unpack(">i", struct.pack(">HH", swap(w[k + 1]), swap(w[k])))[0]
                      for k in (0, 2, 4, 6)]
            assert counts == list(plant[0]) and any(abs(c) > 100 for c in counts)
            force = [struct.unpack(">f", struct.pack(">HH", f[k], f[k + 1]))[0] + 0.5
                     for k in (0, 2)]
            assert force == pytest.approx([plant[1], plant[2]], abs=1e-5)
            # the amplifiers' unit on the encoders' port is not there: 0B
            rr = enc.read_holding_registers(CMD, count=2, device_id=11)
            assert rr.isError() and rr.exception_code == 0x0B
            # each amplifier its own: unit 13's setpoint is brake 3's
            assert not amps.write_registers(CMD, _f32(0.5), device_id=13).isError()
            assert emu.call(lambda p: p.written["brake3_current_cmd_a"]) == 0.5
            assert emu.call(lambda p: p.written["brake2_current_cmd_a"]) == 0.0
        finally:
            enc.close()
            amps.close()


def test_an_injected_exception_on_one_device_leaves_the_others_answering():
    with _serve(mode="lockstep", lockstep_hold_s=0.01) as emu:
        rig = Rig(emu)
        try:
            emu.inject(device="force", exception_code=4)
            rr = rig.c["force"].read_input_registers(0, count=2, device_id=1)
            assert rr.isError() and rr.exception_code == 4, rr
            rig.command("amp1", 0.5, ENABLE)  # the others answer and act
            assert emu.call(lambda p: p.bank.output_a[0]) == 0.5
            rig.encoders()
            emu.inject(device="force", exception_code=0)
            rig.force()
            with pytest.raises(ValueError, match="device"):
                emu.inject(device="nope", exception_code=4)
        finally:
            rig.close()


def test_the_native_profile_takes_fc23_a_heartbeat_and_its_watchdog_signal():
    """examples/profiles/native.json through the profile path: FC23 (listed) writes the
    command block and reads the inputs in one request; a repeated heartbeat does not step the
    plant; the watchdog signal takes 5..1000 ms (else 03) and sets the amplifiers' timeout."""
    prof = load_profile(ROOT / "examples" / "profiles" / "native.json")
    with run_profile_in_thread(prof, mode="lockstep", design="after") as emu:
        (h, p), = set(emu.addresses.values())
        c = ModbusTcpClient(h, port=p, timeout=5, retries=0)
        assert c.connect()
        try:
            rr = c.write_register(67, 3000, device_id=1)
            assert rr.isError() and rr.exception_code == 3, rr
            assert not c.write_register(67, 200, device_id=1).isError()
            assert emu.call(lambda p: {a.watchdog_timeout_s for a in p.bank.amps}) == {0.2}
            assert c.read_holding_registers(67, count=1, device_id=1).registers == [200]
            assert c.read_holding_registers(64, count=1, device_id=1).registers == [1]

            def fc23(hb: int) -> list[int]:
                rr = c.readwrite_registers(read_address=16, read_count=25, write_address=0,
                                           values=[ENABLE, hb, 500, 500, 0, 250], device_id=1)
                assert not rr.isError(), rr
                return rr.registers
            first = fc23(7)
            counter = (first[5] << 16) | first[6]  # sample_counter, uint32 at 21
            assert counter == 1 and first[2] == 7  # one step; heartbeat_echo
            again = fc23(7)  # the same heartbeat: a retried frame, no step
            assert (again[5] << 16) | again[6] == 1
            later = fc23(8)
            assert (later[5] << 16) | later[6] == 2
            assert later[9:13] == [500, 500, 0, 250]  # measured currents, mA
            assert emu.call(lambda p: p.bank.output_a) == (0.5, 0.5, 0.0, 0.25)
        finally:
            c.close()
