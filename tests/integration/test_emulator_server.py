"""The emulator over loopback Modbus TCP, driven by a plain pymodbus master and the map only."""

from __future__ import annotations

import json
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
from brakebench.device import registers as R
from brakebench.emulator.rig import RigOptions
from brakebench.emulator.server import run_emulator_in_thread, spawn_emulator_process
from pymodbus.client import ModbusTcpClient
from pymodbus.exceptions import ModbusIOException

ROOT = Path(__file__).resolve().parents[2]
MAP = R.DEFAULT_MAP
(WSPAN,) = MAP.command_spans()
(RSPAN,) = MAP.input_spans()
WALL_DOC = {
    "name": "wall",
    "design": "after",
    "fidelity": {"level": "rigid"},
    "walls": [{"point_m": [0.3, 0.0], "normal": [-1.0, 0.0], "stiffness_n_per_m": 1e7}],
    "hand": {
        "start_m": [0.28, 0.12],
        "segments": [
            {"kind": "line", "to_m": [0.31, 0.12], "speed_m_per_s": 0.05},
            {
                "kind": "follow_wall",
                "direction": [0.0, -1.0],
                "speed_m_per_s": 0.05,
                "duration_s": 1.0,
                "press_n": [8.0, 0.0],
            },
        ],
    },
}


def _client(port: int, timeout: float = 10.0) -> ModbusTcpClient:
    # generous: these machines are shared and loaded; no test asserts on timing
    c = ModbusTcpClient("127.0.0.1", port=port, timeout=timeout, retries=0)
    assert c.connect()
    return c


def _cycle(c: ModbusTcpClient, hb: int, current=(0.0,) * 4, enable=True, reset=False) -> R.Inputs:
    _, words = R.pack_command(R.Command(enable, hb, tuple(current), reset), MAP)[WSPAN.unit_id]
    rr = c.readwrite_registers(
        read_address=RSPAN.address,
        read_count=RSPAN.count,
        write_address=WSPAN.address,
        values=words,
        device_id=WSPAN.unit_id,
    )
    assert not rr.isError(), rr
    return R.unpack_inputs({RSPAN.unit_id: (RSPAN.address, rr.registers)}, MAP)


def _read(c: ModbusTcpClient, name: str):
    s = MAP[name]
    rr = c.read_holding_registers(s.address, count=s.words, device_id=s.unit_id)
    assert not rr.isError(), rr
    return R.decode_value(s, rr.registers)


def _write(c: ModbusTcpClient, name: str, value):
    s = MAP[name]
    return c.write_registers(s.address, R.encode_value(s, value), device_id=s.unit_id)


def _until(pred, timeout_s: float = 10.0, every_s: float = 0.005):
    """Poll until pred() is truthy (a deadline, not a timing assert)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(every_s)
    raise AssertionError("condition not reached")


@pytest.fixture
def lockstep():
    with run_emulator_in_thread(mode="lockstep", script=WALL_DOC, seed=1, test_unit=True) as emu:
        yield emu


def test_lockstep_fc23_steps_once_per_new_heartbeat(lockstep) -> None:
    c = _client(lockstep.port)
    try:
        assert _read(c, "map_version") == R.MAP_VERSION
        cpr = _read(c, "encoder_counts_per_rev")
        first = _cycle(c, 1)
        assert first.status & R.StatusBits.LOCKSTEP and first.status & R.StatusBits.ENABLED
        assert (first.sample_counter, first.plant_time_us, first.heartbeat_echo) == (1, 1000, 1)
        again = _cycle(c, 1)  # a repeated frame: no step
        assert (again.sample_counter, again.plant_time_us) == (1, 1000)
        for hb in range(2, 601):  # brakes released: the hand leads the handle along its line
            last = _cycle(c, hb)
        assert (last.sample_counter, last.plant_time_us, last.heartbeat_echo) == (600, 600_000, 600)
        assert last.faults == 0
        pos = lockstep.call(lambda rig: rig.state.position_m)
        assert abs(pos[0] - 0.31) < 0.01
        # encoders report the plant's brake angles, absolute, in counts of the documented cpr
        from brakebench.emulator import sensors

        counts = lockstep.call(lambda rig: sensors.encoder_counts(rig.plant, rig.state))
        assert last.encoder_counts == counts and cpr == 40000
    finally:
        c.close()


def test_locked_brakes_hold_the_handle_and_currents_are_measured(lockstep) -> None:
    c = _client(lockstep.port)
    try:
        start = _cycle(c, 1, (2.0,) * 4)
        for hb in range(2, 400):
            last = _cycle(c, hb, (2.0,) * 4)
        assert last.encoder_counts == start.encoder_counts
        assert last.current_a == (2.0,) * 4
        assert last.force_n[0] != 0.0  # the hand pulls against the held handle
        rel = _cycle(c, 400, (0.0,) * 4, enable=False)
        assert rel.current_a == (0.0,) * 4 and not rel.status & R.StatusBits.ENABLED
    finally:
        c.close()


def test_lockstep_period_register(lockstep) -> None:
    c = _client(lockstep.port)
    try:
        assert not _write(c, "lockstep_period_us", 500).isError()
        assert _cycle(c, 1).plant_time_us == 500
        bad = _write(c, "lockstep_period_us", 5)
        assert bad.isError() and bad.exception_code == 3
        assert _read(c, "lockstep_period_us") == 500
    finally:
        c.close()


def test_modbus_exceptions_never_crash(lockstep) -> None:
    c = _client(lockstep.port)
    try:
        end = max(s.end for s in MAP if s.unit_id == R.RIG_UNIT_ID)
        rr = c.read_holding_registers(end - 1, count=2, device_id=1)
        assert rr.isError() and rr.exception_code == 2
        rr = c.write_register(MAP["status"].address, 1, device_id=1)  # read-only
        assert rr.isError() and rr.exception_code == 2
        rr = c.read_holding_registers(0, count=1, device_id=42)  # no such unit
        assert rr.isError() and rr.exception_code == 0x0B
        rr = c.read_input_registers(0, count=1, device_id=1)  # FC4 is not served
        assert rr.isError() and rr.exception_code == 1
    finally:
        c.close()
    with socket.create_connection(("127.0.0.1", lockstep.port), timeout=2) as s:
        s.sendall(struct.pack(">HHHBBHH", 7, 0, 6, 1, 3, 16, 200))  # FC3 count 200 > 125
        assert s.recv(64) == struct.pack(">HHHBBB", 7, 0, 3, 1, 0x83, 3)
        s.sendall(struct.pack(">HHHBBHB", 8, 0, 5, 1, 3, 16, 0))  # FC3 PDU one byte short
        assert s.recv(64)[7:] == bytes((0x83, 3))
        s.sendall(struct.pack(">HHHBBHH", 9, 5, 6, 1, 3, 16, 1))  # protocol id 5: dropped
        assert s.recv(64) == b""
    c = _client(lockstep.port)  # the server lives on
    try:
        assert _read(c, "map_version") == R.MAP_VERSION
    finally:
        c.close()


def test_several_clients_one_master_and_reconnect(lockstep) -> None:
    """The first client to command is the master: a second one may read, but its command
    writes get exception 06 (device busy) and change nothing; once the master closes, the
    place is free."""
    a, b = _client(lockstep.port), _client(lockstep.port)
    try:
        _cycle(a, 1)
        _, words = R.pack_command(R.Command(True, 2, (2.0, 0, 0, 0), False), MAP)[WSPAN.unit_id]
        rr = b.readwrite_registers(read_address=RSPAN.address, read_count=RSPAN.count,
                                   write_address=WSPAN.address, values=words,
                                   device_id=WSPAN.unit_id)
        assert rr.isError() and rr.exception_code == 6, rr
        assert _read(b, "sample_counter") == 1  # reads stay open
        assert lockstep.arbiter.refused == 1
        assert _cycle(a, 3).sample_counter == 2
    finally:
        a.close()
    _until(lambda: lockstep.arbiter.master is None)
    b.close()
    c = _client(lockstep.port)
    try:
        assert _cycle(c, 4).sample_counter == 3
    finally:
        c.close()


def test_overcurrent_latches_and_resets(lockstep) -> None:
    c = _client(lockstep.port)
    try:
        inp = _cycle(c, 1, (2.5, 0.0, 0.0, 0.0))
        assert inp.faults & R.FaultBits.OVER_CURRENT and inp.current_a == (0.0,) * 4
        assert _cycle(c, 2, (1.0, 0.0, 0.0, 0.0)).faults & R.FaultBits.OVER_CURRENT  # latched
        ok = _cycle(c, 3, (1.0, 0.0, 0.0, 0.0), reset=True)
        assert ok.faults == 0 and ok.current_a[0] == 1.0
    finally:
        c.close()


def test_fault_injection_over_the_test_unit(lockstep) -> None:
    c = _client(lockstep.port)
    try:
        _cycle(c, 1, (1.0,) * 4)
        assert not _write(c, "inject_estop", 1).isError()
        inp = _cycle(c, 2, (1.0,) * 4)
        assert inp.faults & R.FaultBits.ESTOP and inp.status & R.StatusBits.ESTOP_INPUT
        assert inp.current_a == (0.0,) * 4
        assert _cycle(c, 3, (1.0,) * 4, reset=True).faults & R.FaultBits.ESTOP  # still pressed
        _write(c, "inject_estop", 0)
        _cycle(c, 4, (1.0,) * 4)
        assert _cycle(c, 5, (1.0,) * 4, reset=True).faults == 0
        _write(c, "inject_amplifier_fault", 1)
        assert _cycle(c, 6).faults & R.FaultBits.AMPLIFIER
        _write(c, "inject_amplifier_fault", 0)
        _cycle(c, 7)
        _cycle(c, 8, reset=True)
        _write(c, "inject_freeze_encoders", 0b0001)
        frozen = [_cycle(c, hb).encoder_counts for hb in range(9, 300)]
        assert len({f[0] for f in frozen}) == 1 and len({f[3] for f in frozen}) > 1
    finally:
        c.close()


def test_frozen_sample_and_nonfinite_force_over_the_test_unit(lockstep) -> None:
    import math

    c = _client(lockstep.port)
    try:
        before = _cycle(c, 1)
        assert not _write(c, "inject_freeze_sample", 1).isError()
        frozen = [_cycle(c, hb) for hb in range(2, 40)]
        # the whole image repeats (counter, time, encoders, echo) while the plant runs on
        assert {f.sample_counter for f in frozen} == {before.sample_counter}
        assert {f.plant_time_us for f in frozen} == {before.plant_time_us}
        assert {f.encoder_counts for f in frozen} == {before.encoder_counts}
        assert {f.heartbeat_echo for f in frozen} == {before.heartbeat_echo}
        assert lockstep.call(lambda rig: rig.state.t_s) == pytest.approx(0.039)
        assert _read(c, "inject_freeze_sample") == 1
        _write(c, "inject_freeze_sample", 0)
        live = _cycle(c, 40)
        assert (live.sample_counter, live.heartbeat_echo) == (40, 40)
        # non-finite force readings, per channel, as float32 payloads
        for code, check in ((1, math.isnan), (2, lambda v: v == math.inf),
                            (3, lambda v: v == -math.inf)):
            _write(c, "inject_force_x_nonfinite", code)
            inp = _cycle(c, 40 + code)
            assert check(inp.force_n[0]) and math.isfinite(inp.force_n[1]), (code, inp.force_n)
            assert inp.sample_counter == 40 + code  # the rest of the image still refreshes
        _write(c, "inject_force_x_nonfinite", 0)
        _write(c, "inject_force_y_nonfinite", 1)
        inp = _cycle(c, 44)
        assert math.isfinite(inp.force_n[0]) and math.isnan(inp.force_n[1])
        f = MAP["force_y_n"]
        rr = c.read_holding_registers(f.address, count=2, device_id=f.unit_id)
        assert rr.registers == [0x7FC0, 0x0000]  # a quiet NaN
        _write(c, "inject_force_y_nonfinite", 0)
        assert all(math.isfinite(v) for v in _cycle(c, 45).force_n)
    finally:
        c.close()
    # the Python side: same registers, validated keys and values
    lockstep.inject(freeze_sample=True, force_x_nonfinite="-inf")
    assert lockstep.call(lambda rig: (rig.freeze_sample, rig.force_nonfinite)) == (True, (3, 0))
    lockstep.inject(freeze_sample=False, force_x_nonfinite=None)
    assert lockstep.call(lambda rig: (rig.freeze_sample, rig.force_nonfinite)) == (False, (0, 0))
    with pytest.raises(ValueError, match="force_y_nonfinite must be"):
        lockstep.inject(force_y_nonfinite="huge")
    with pytest.raises(ValueError, match="unknown fault 'nan'"):
        lockstep.inject(nan=True)


def test_reply_delay_and_dropped_connection(lockstep) -> None:
    c = _client(lockstep.port, timeout=0.2)
    try:
        lockstep.inject(reply_delay_s=1.0)
        with pytest.raises(ModbusIOException):
            c.read_holding_registers(0, count=1, device_id=1)
    finally:
        c.close()
    lockstep.inject(reply_delay_s=0.0)
    c = _client(lockstep.port)
    try:
        assert _read(c, "map_version") == R.MAP_VERSION
    finally:
        c.close()
    read_frame = struct.pack(">HHHBBHH", 1, 0, 6, 1, 3, 0, 1)
    with (socket.create_connection(("127.0.0.1", lockstep.port), timeout=10) as s,
          socket.create_connection(("127.0.0.1", lockstep.port), timeout=10) as other):
        for sock in (s, other):  # one answered request each: both are known to the server
            sock.sendall(read_frame)
            assert len(sock.recv(64)) == 11
        # write 1 to inject_drop_connections: the reply still arrives, then every client is cut
        sig = MAP["inject_drop_connections"]
        s.sendall(struct.pack(">HHHBBHH", 2, 0, 6, sig.unit_id, 6, sig.address, 1))
        assert len(s.recv(64)) == 12
        assert s.recv(64) == b""
        assert other.recv(64) == b""
    c = _client(lockstep.port)  # reconnecting works
    try:
        assert _read(c, "map_version") == R.MAP_VERSION
    finally:
        c.close()


def test_realtime_watchdog_releases_and_latches() -> None:
    with run_emulator_in_thread(mode="realtime", script=WALL_DOC, watchdog_timeout_ms=20) as emu:
        c = _client(emu.port)
        try:
            inp = _cycle(c, 1, (1.0,) * 4)
            assert (
                inp.status & R.StatusBits.WATCHDOG_ARMED and not inp.status & R.StatusBits.LOCKSTEP
            )
            # no further command: the watchdog trips and the brakes are released
            tripped = _until(
                lambda: (i := _cycle(c, 1, (1.0,) * 4)).faults & R.FaultBits.WATCHDOG and i
            )
            assert tripped.current_a == (0.0,) * 4
            t1 = tripped.plant_time_us
            _until(lambda: _cycle(c, 1).plant_time_us != t1)  # the plant follows the wall clock
            hb = 2
            inp = _cycle(c, hb, (1.0,) * 4, reset=True)
            assert not inp.faults & R.FaultBits.WATCHDOG
            # a client that stalls past the late threshold: the plant catches the backlog up in
            # coarser steps, counted in late_steps (a loaded host only makes the stall longer)
            late = inp.late_steps
            time.sleep(4 * RigOptions().late_threshold_s)
            assert _cycle(c, hb + 1).late_steps > late
        finally:
            c.close()


def test_split_map_serves_three_units() -> None:
    with run_emulator_in_thread(mode="lockstep", script=WALL_DOC, regmap=R.SPLIT_MAP) as emu:
        c = _client(emu.port)
        try:
            (w,) = R.SPLIT_MAP.command_spans()
            _, words = R.pack_command(R.Command(True, 1), R.SPLIT_MAP)[w.unit_id]
            assert not c.write_registers(w.address, words, device_id=w.unit_id).isError()
            blocks = {}
            for sp in R.SPLIT_MAP.input_spans():
                rr = c.read_holding_registers(sp.address, count=sp.count, device_id=sp.unit_id)
                blocks[sp.unit_id] = (sp.address, rr.registers)
            inp = R.unpack_inputs(blocks, R.SPLIT_MAP)
            assert inp.sample_counter == 1 and inp.encoder_counts != (0, 0, 0, 0)
        finally:
            c.close()


def test_separate_process_with_network_injection(tmp_path: Path) -> None:
    script = tmp_path / "wall.json"
    script.write_text(json.dumps(WALL_DOC))
    with spawn_emulator_process(mode="lockstep", script=str(script), test_unit=True) as emu:
        c = _client(emu.port)
        try:
            assert _cycle(c, 1).faults == 0
            emu.inject(estop=True)
            assert _cycle(c, 2).faults & R.FaultBits.ESTOP
            emu.inject(estop=False, force_x_nonfinite="inf")
            assert _cycle(c, 3).force_n[0] == float("inf")
            emu.inject(freeze_sample=True)
            a, b = _cycle(c, 4), _cycle(c, 5)
            assert a.sample_counter == b.sample_counter
        finally:
            c.close()


def test_cli_prints_where_it_listens() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "brakebench", "emulator", "--port", "0", "--mode", "lockstep"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        assert "listening on 127.0.0.1:" in line
        port = int(line.split("127.0.0.1:")[1].split()[0])
        c = _client(port)
        assert _read(c, "map_version") == R.MAP_VERSION
        c.close()
    finally:
        proc.terminate()
        proc.wait(10)
        proc.stdout.close()


def test_cli_bad_input_is_one_line_and_exit_2(capsys) -> None:
    from brakebench.cli import main

    assert main(["emulator", "--design", "nope"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("brakebench: error:")
    assert main(["emulator", "--port", "70000"]) == 2
    assert "--port" in capsys.readouterr().err


@pytest.mark.parametrize("regmap", [R.DEFAULT_MAP, R.SPLIT_MAP], ids=lambda m: m.name)
def test_fast_input_packer_matches_the_map(regmap) -> None:
    from brakebench.emulator.image import InputPacker
    from brakebench.emulator.inputs import INPUT_NAMES

    packer = InputPacker(regmap, INPUT_NAMES)
    assert packer.ok
    vals = [
        0x1F,
        0x5,
        65535,
        2**32 - 1,
        123,
        2**31 + 5,
        -2.5,
        1e-3,
        -(2**31),
        2**31 - 1,
        0,
        -7,
        0.0,
        1.234,
        2.0,
        65.535,
    ]
    fast = {u: [0] * 80 for u in regmap.unit_ids}
    slow = {u: [0] * 80 for u in regmap.unit_ids}
    packer.pack_into(fast, vals)
    regmap.encode_into(slow, dict(zip(INPUT_NAMES, vals, strict=True)))
    assert fast == slow


def test_lockstep_runs_are_bit_identical_over_modbus() -> None:
    doc = dict(WALL_DOC, fidelity={"level": "rigid", "sensor_noise": True, "brake_lag": True})

    def log(seed: int) -> list[list[int]]:
        with run_emulator_in_thread(mode="lockstep", script=doc, seed=seed) as emu:
            c = _client(emu.port)
            try:
                out = []
                for hb in range(1, 150):
                    cur = (0.3, 0.1, 0.0, 0.2) if hb % 50 < 25 else (0.0,) * 4
                    _, words = R.pack_command(R.Command(True, hb, cur), MAP)[1]
                    rr = c.readwrite_registers(
                        read_address=RSPAN.address,
                        read_count=RSPAN.count,
                        write_address=WSPAN.address,
                        values=words,
                        device_id=1,
                    )
                    out.append(list(rr.registers))
                return out
            finally:
                c.close()

    a, b, other = log(5), log(5), log(6)
    assert a == b
    assert a != other  # the seed reaches the force-sensor noise
