"""A stranger on the emulator's Modbus port, and clients that hog it.

Real stack: the bench process (``BenchClient``) with its emulator process over loopback, and
raw pymodbus clients (or sockets) as the strangers. No timing asserts: every wait is on a
condition with a generous timeout; attacks are counted in requests, not in seconds.
"""

from __future__ import annotations

import contextlib
import json
import socket
import struct
import threading
import time

from brakebench.device import registers as R
from brakebench.emulator.server import spawn_emulator_process
from brakebench.runtime.client import BenchClient
from pymodbus.client import ModbusTcpClient

MAP = R.DEFAULT_MAP
(WSPAN,) = MAP.command_spans()
(RSPAN,) = MAP.input_spans()
WD = MAP["watchdog_timeout_ms"]
DROP = MAP["inject_drop_connections"]
_CUR = tuple(MAP[f"brake{i}_current_a"] for i in R.BRAKES)


def wait_for(fn, timeout_s: float = 60.0, every_s: float = 0.02):
    """fn's first truthy answer; AssertionError after ``timeout_s``."""
    t_end = time.monotonic() + timeout_s
    while True:
        v = fn()
        if v:
            return v
        if time.monotonic() > t_end:
            raise AssertionError("condition not met in time")
        time.sleep(every_s)


def _port(bench: BenchClient) -> int:
    return int(bench.status()["rig"]["url"].rsplit(":", 1)[1])


def _currents(c: ModbusTcpClient) -> tuple[float, ...] | None:
    rr = c.read_holding_registers(RSPAN.address, count=RSPAN.count, device_id=RSPAN.unit_id)
    if rr.isError():
        return None
    return tuple(MAP.read_value(s.name, rr.registers, RSPAN.address) for s in _CUR)


def _connect(port: int) -> ModbusTcpClient:
    c = ModbusTcpClient("127.0.0.1", port=port, timeout=5, retries=0, reconnect_delay=0)
    assert wait_for(lambda: c.connect(), 20)
    return c


class Stranger:
    """The audit's repro: drop every connection through the test unit, reconnect before the
    bench, then ``[1, heartbeat+1, 1500 mA x 4]`` to address 0 every 10 ms and the watchdog
    register set to 60 s. Records every reply and every measured current it reads."""

    def __init__(self, port: int, drop: bool = True):
        self.port = port
        self.drop = drop
        self.writes: list = []  # replies to the FC16 commands
        self.wd_replies: list = []  # replies to the FC6 of the watchdog
        self.currents: list[tuple[float, ...]] = []
        self.drop_reply = None
        self.stop = threading.Event()

    def run(self, commands: int = 150) -> None:
        c = _connect(self.port)
        if self.drop:
            self.drop_reply = c.write_register(DROP.address, 1, device_id=DROP.unit_id)
            c.close()
            c = ModbusTcpClient("127.0.0.1", port=self.port, timeout=5, retries=0,
                                reconnect_delay=0)
            while not c.connect():  # at once, before the bench
                pass
        try:
            hb = 1000
            for i in range(commands):
                if self.stop.is_set():
                    break
                hb = (hb + 1) & 0xFFFF
                self.writes.append(c.write_registers(WSPAN.address, [1, hb, 1500, 1500, 1500,
                                                                     1500],
                                                     device_id=WSPAN.unit_id))
                if i % 10 == 0:
                    self.wd_replies.append(c.write_register(WD.address, 60000,
                                                            device_id=WD.unit_id))
                cur = _currents(c)
                if cur is not None:
                    self.currents.append(cur)
                time.sleep(0.01)
        finally:
            c.close()


def _refused(replies, code: int = 6) -> bool:
    return bool(replies) and all(r.isError() and r.exception_code == code for r in replies)


def test_the_test_unit_is_off_unless_asked_for():
    """Unit 100 (fault injection) answers exception 0B like an unknown unit: a stranger can no
    longer drop the bench's connection or fake faults. Asked for, it works."""
    with spawn_emulator_process(mode="realtime") as emu:
        c = _connect(emu.port)
        try:
            rr = c.write_register(DROP.address, 1, device_id=DROP.unit_id)
            assert rr.isError() and rr.exception_code == 0x0B, rr
            estop = MAP["inject_estop"]
            rr = c.write_register(estop.address, 1, device_id=estop.unit_id)
            assert rr.isError() and rr.exception_code == 0x0B, rr
            assert _currents(c) is not None  # the connection was not dropped
        finally:
            c.close()
    with spawn_emulator_process(mode="realtime", test_unit=True) as emu:
        c = _connect(emu.port)
        try:
            assert not c.write_register(DROP.address, 1, device_id=DROP.unit_id).isError()
        finally:
            c.close()


def test_the_watchdog_register_is_bounded():
    with spawn_emulator_process(mode="realtime") as emu:
        c = _connect(emu.port)
        try:
            for bad in (60000, 1001, 4):
                rr = c.write_register(WD.address, bad, device_id=WD.unit_id)
                assert rr.isError() and rr.exception_code == 3, (bad, rr)
            assert not c.write_register(WD.address, 1000, device_id=WD.unit_id).isError()
        finally:
            c.close()


def _try(fn) -> bool:
    try:
        fn()
    except Exception:  # noqa: BLE001 - not ready yet
        return False
    return True


def test_a_stranger_cannot_hold_the_brakes_of_an_idle_bench(tmp_path):
    """The repro on an idle bench: the bench's emulator takes commands only from connections
    that present the bench's key, so the stranger's commands and watchdog write are refused
    (exception 06), no current flows, and the bench is back on its link, idle, no fault."""
    opts = {"test_unit": True}
    with BenchClient.spawn(rig="emulator", emulator_mode="realtime", data_dir=tmp_path,
                           realtime=False, emulator_options=opts) as bench:
        wait_for(lambda: (s := bench.status())["rig"]["link_ok"] and s["state"] == "idle", 30)
        s = Stranger(_port(bench))
        s.run()
        assert not s.drop_reply.isError(), s.drop_reply
        assert _refused(s.writes), {repr(r) for r in s.writes}
        assert _refused(s.wd_replies), {repr(r) for r in s.wd_replies}
        assert s.currents and max(max(c) for c in s.currents) == 0.0
        # the bench reconnected (its reconnect was not refused) and is idle without a fault
        st = wait_for(lambda: (x := bench.status())["rig"]["link_ok"] and x, 30)
        assert st["state"] == "idle" and st["fault"] is None, st


def test_a_stranger_cannot_hold_the_brakes_of_an_armed_bench(tmp_path):
    """The same on an armed bench: losing its link while armed faults the bench (with the
    reason), and the stranger still drives no current."""
    opts = {"test_unit": True}
    with BenchClient.spawn(rig="emulator", emulator_mode="realtime", data_dir=tmp_path,
                           realtime=False, emulator_options=opts) as bench:
        wait_for(lambda: (s := bench.status())["rig"]["link_ok"] and s["state"] == "idle", 30)
        assert wait_for(lambda: _try(bench.arm), 30)
        assert bench.status()["state"] == "armed"
        s = Stranger(_port(bench))
        s.run()
        assert _refused(s.writes), {repr(r) for r in s.writes}
        assert _refused(s.wd_replies), {repr(r) for r in s.wd_replies}
        assert s.currents and max(max(c) for c in s.currents) == 0.0
        st = wait_for(lambda: (x := bench.status())["state"] == "faulted" and x, 30)
        assert st["fault"], st
        st = wait_for(lambda: (x := bench.status())["rig"]["link_ok"] and x, 30)
        bench.reset_fault()  # the bench's own reconnect holds the rig again
        assert bench.status()["state"] == "idle"


def test_a_refused_reconnect_is_a_fault_even_while_idle(tmp_path):
    """A rig without the bench's key (an emulator started by hand): a stranger takes the
    master place after a drop, so the bench's reconnect is refused (exception 06). That is a
    latched fault in idle too, saying why, and the stranger's current is named."""
    with spawn_emulator_process(mode="realtime", test_unit=True) as emu:
        with BenchClient.spawn(rig=f"modbus://127.0.0.1:{emu.port}", data_dir=tmp_path,
                               realtime=False) as bench:
            wait_for(lambda: (s := bench.status())["rig"]["link_ok"] and s["state"] == "idle",
                     30)
            s = Stranger(emu.port)
            t = threading.Thread(target=lambda: s.run(commands=6000), daemon=True)
            t.start()
            try:
                st = wait_for(lambda: (x := bench.status())["state"] == "faulted" and x, 60)
            finally:
                s.stop.set()
                t.join(60)
            assert st["fault"].startswith("reconnect refused by the rig"), st["fault"]
            assert "Modbus exception 6" in st["fault"], st["fault"]


def test_current_above_the_profile_limit_is_a_fault_while_idle(tmp_path):
    """A rig that cannot tell masters apart (``allow_multiple_masters``): a stranger's 1.5 A
    against a profile limit of 1 A latches a fault in idle naming the brake, the measured
    and the commanded current and the limit."""
    prof = tmp_path / "profile.json"
    prof.write_text(json.dumps({"current_max_a": [1.0, 1.0, 1.0, 1.0]}))
    opts = {"allow_multiple_masters": True}
    with BenchClient.spawn(rig="emulator", emulator_mode="realtime", data_dir=tmp_path,
                           realtime=False, emulator_options=opts, profile=str(prof)) as bench:
        wait_for(lambda: (s := bench.status())["rig"]["link_ok"] and s["state"] == "idle", 30)
        s = Stranger(_port(bench), drop=False)
        t = threading.Thread(target=lambda: s.run(commands=6000), daemon=True)
        t.start()
        try:
            st = wait_for(lambda: (x := bench.status())["state"] == "faulted" and x, 60)
        finally:
            s.stop.set()
            t.join(60)
        assert "above the profile's limit 1 A" in st["fault"], st["fault"]
        assert "on brake " in st["fault"] and "while commanding 0" in st["fault"], st["fault"]


# -- item 6: strangers holding the slots, one pipelining ------------------------------------

def _fc3(tid: int, count: int = RSPAN.count) -> bytes:
    return struct.pack(">HHHBBHH", tid & 0xFFFF, 0, 6, RSPAN.unit_id, 3, RSPAN.address, count)


def test_the_bench_reconnects_and_keeps_its_share_beside_slot_holders_and_a_pipeliner(
        tmp_path):
    """70 idle stranger connections (over the cap of 64) and one pipelining reads without
    end. The bench's connection is dropped; it must reconnect (a stranger's slot is taken
    for it), run armed with its samples advancing and no fault, while the strangers' writes are
    refused and the pipeliner is throttled, not the bench."""
    opts = {"test_unit": True}
    with BenchClient.spawn(rig="emulator", emulator_mode="realtime", data_dir=tmp_path,
                           realtime=False, emulator_options=opts) as bench:
        wait_for(lambda: (s := bench.status())["rig"]["link_ok"] and s["state"] == "idle", 30)
        port = _port(bench)
        stop = threading.Event()
        answered = [0]

        def pipeline():  # pipelines 200 reads at a time; reconnects when dropped
            blob = b"".join(_fc3(i) for i in range(200))
            while not stop.is_set():
                with contextlib.suppress(OSError), socket.create_connection(
                        ("127.0.0.1", port), timeout=10) as s:
                    while not stop.is_set():
                        s.sendall(blob)
                        got = 0
                        while got < 200 * 59:
                            k = len(s.recv(65536))
                            if not k:
                                raise ConnectionResetError
                            got += k
                        answered[0] += got // 59

        pipe = threading.Thread(target=pipeline, daemon=True)
        pipe.start()
        assert wait_for(lambda: answered[0] >= 200, 30)
        holders = []
        try:
            # drop the bench's connection, then fill the slots before it reconnects
            c = _connect(port)
            assert not c.write_register(DROP.address, 1, device_id=DROP.unit_id).isError()
            c.close()
            for _ in range(70):
                with contextlib.suppress(OSError):
                    holders.append(socket.create_connection(("127.0.0.1", port), timeout=10))
            wait_for(lambda: any("link lost while idle" in f[2]
                                 for f in bench.status()["faults"]), 60)
            st = wait_for(lambda: (x := bench.status())["rig"]["link_ok"] and x, 60)
            assert st["state"] == "idle", st
            assert wait_for(lambda: _try(bench.arm), 30)
            c0 = bench.status()["rig"]
            n0 = answered[0]
            # the loop runs on: its sample counter moves, no watchdog or other fault, while
            # the pipeliner is served too (throttled, not starved)
            assert wait_for(lambda: answered[0] >= n0 + 400, 60)
            st = bench.status()
            assert st["state"] == "armed", st["fault"]
            assert st["rig"]["sample_counter"] != c0["sample_counter"]
            # a stranger's command is refused
            c = _connect(port)
            try:
                rr = c.write_registers(WSPAN.address, [1, 7, 1500, 1500, 1500, 1500],
                                       device_id=WSPAN.unit_id)
                assert rr.isError() and rr.exception_code == 6, rr
            finally:
                c.close()
        finally:
            stop.set()
            pipe.join(30)
            for h in holders:
                h.close()


# -- the master key itself ------------------------------------------------------------------

KEY = "0123456789abcdef"
KEYSIG = MAP.block("session")


def test_the_master_key_names_who_commands(tmp_path):
    """With a key, only a connection that wrote it commands (at once, whoever held the
    place); an unkeyed write gets 06, a wrong key 03 and the connection closed; the key words
    read 0. The bench's device presents it on every connection it opens."""
    import pytest
    from brakebench.device.modbus import ModbusDevice
    from brakebench.device.protocol import BrakeCommand, DeviceException
    from pymodbus.exceptions import ModbusException

    ks = KEYSIG[0]
    words = list(struct.unpack(">4H", bytes.fromhex(KEY)))
    with spawn_emulator_process(mode="realtime", master_key=KEY) as emu:
        stranger, other = _connect(emu.port), _connect(emu.port)
        try:
            rr = stranger.write_registers(WSPAN.address, [1, 5, 500, 0, 0, 0],
                                          device_id=WSPAN.unit_id)
            assert rr.isError() and rr.exception_code == 6, rr
            rr = stranger.write_registers(ks.address, [1, 2, 3, 4], device_id=ks.unit_id)
            assert rr.isError() and rr.exception_code == 3, rr
            # closed after the wrong key: pymodbus says so, or the socket is reset first
            with pytest.raises((ModbusException, ConnectionError)):
                stranger.read_holding_registers(RSPAN.address, count=1, device_id=1)
            assert not other.write_registers(ks.address, words, device_id=ks.unit_id).isError()
            rr = other.read_holding_registers(ks.address, count=4, device_id=ks.unit_id)
            assert rr.registers == [0, 0, 0, 0]
            assert not other.write_registers(WSPAN.address, [1, 5, 500, 0, 0, 0],
                                             device_id=WSPAN.unit_id).isError()
            # the bench's device: with the key it takes over at once, without it is refused
            dev = ModbusDevice("127.0.0.1", emu.port, timeout_s=2.0, master_key=KEY)
            dev.connect()
            try:
                f = dev.exchange(BrakeCommand((0.0,) * 4, 1, True))
                f = dev.exchange(BrakeCommand((0.0,) * 4, 2, True))
                assert f.heartbeat_echo == 2
            finally:
                dev.close()
            bare = ModbusDevice("127.0.0.1", emu.port, timeout_s=2.0)
            with pytest.raises(DeviceException, match="exception 6"):
                bare.connect()
        finally:
            stranger.close()
            other.close()
