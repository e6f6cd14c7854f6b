"""A fault on ONE device releases the brakes at once, through what still works.

The split map puts the amplifier (commands, status, currents) on unit 1, the encoder card on
unit 2 and the force sensor on unit 3, all on one connection. The emulator's
``exception_unit`` makes only the force sensor answer Modbus exception 04, as one device of a
real rig would. The loop must write zero currents and ENABLE off to the amplifier in the same
cycle as the failed read, before it closes the link, and then latch the fault with the reason.
Every request the emulator serves is logged with the loop's cycle count at that moment
(a wrapper around :func:`brakebench.emulator.modbus_tcp.handle_pdu`, the emulator's own code
path; pymodbus is not touched).

Also here: non-finite and out-of-limit current commands are refused (the device's Python and
compiled codecs, the loop's command path), never clamped to the limit.
"""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import pytest
from brakebench.control.cycle import CycleConfig, compute_cycle
from brakebench.control.design import load_design
from brakebench.control.experiment import parse_experiment
from brakebench.control.loop import ControlLoop, LoopConfig, State
from brakebench.control.passive import ControlParams
from brakebench.device import framecodec
from brakebench.device import registers as R
from brakebench.device.modbus import ModbusDevice
from brakebench.device.profile import load_profile
from brakebench.device.protocol import BrakeCommand
from brakebench.emulator import modbus_tcp
from brakebench.emulator.server import run_emulator_in_thread
from support.loop import wait_until

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "wall_following.json"
DESIGN = load_design("after")


def _loop(port: int, profile, compute=None, timeout_s: float = 2.0) -> ControlLoop:
    dev = ModbusDevice("127.0.0.1", port, profile, timeout_s=timeout_s)
    cyc = CycleConfig(DESIGN, "coercive",
                      ControlParams(tau_max_nm=profile.effective_torque_max_nm),
                      profile.torque_constant_nm_per_a, profile.current_max_a)
    loop = ControlLoop(dev, cyc, LoopConfig(mode="lockstep", realtime=False,
                                            reconnect_interval_s=0.5), compute=compute)
    loop.start()
    if not wait_until(lambda: loop._fresh_cycles > 5, 30.0):  # noqa: SLF001
        loop.stop()
        raise AssertionError(f"no fresh samples from the emulator: {loop.fault}")
    return loop


class _RequestLog:
    """Every request the emulator serves: (loop cycle, unit, PDU, reply PDU, applied current
    after it), recorded on the emulator's thread while ``on``."""

    def __init__(self, monkeypatch):
        self.rows: list[tuple] = []
        self.on = False
        self.loop: ControlLoop | None = None
        inner = modbus_tcp.handle_pdu

        def handle(rig, unit, pdu, now_s):
            resp = inner(rig, unit, pdu, now_s)
            if self.on:
                self.rows.append((self.loop.cycles, unit, bytes(pdu), resp, rig.amp.output_a))
            return resp

        monkeypatch.setattr(modbus_tcp, "handle_pdu", handle)

    def attach(self, emu) -> None:
        """Also log the cycle's own FC23 on a one-unit map (the emulator's fast lane,
        :meth:`EmulatedRig.fc23_cycle`, which does not pass through ``handle_pdu``)."""

        def wrap(rig):
            inner = rig.fc23_cycle

            def fc23_cycle(pdu, now_s):
                resp = inner(pdu, now_s)
                if self.on:
                    self.rows.append((self.loop.cycles, rig.fc23_lane[0], bytes(pdu), resp,
                                      rig.amp.output_a))
                return resp

            rig.fc23_cycle = fc23_cycle

        emu.call(wrap)


def _command_write(pdu: bytes, cmd: R.Span):
    """(command bits, currents [A]) of an FC16 or FC23 that writes the whole command block,
    else None."""
    if pdu[0] == 16:
        (addr, count), at = struct.unpack_from(">HH", pdu, 1), 6
    elif pdu[0] == 23:
        (addr, count), at = struct.unpack_from(">HH", pdu, 5), 10
    else:
        return None
    if (addr, count) != (cmd.address, cmd.count):
        return None
    words = struct.unpack_from(f">{count}H", pdu, at)
    return words[0], tuple(w * 0.001 for w in words[2:6])


def test_an_exception_from_the_force_sensor_alone_releases_the_amplifier_in_that_cycle(
        monkeypatch):
    doc = json.loads(EXAMPLE.read_text())
    doc["hand"]["segments"][2]["duration_s"] = 30.0  # still pressing when the fault comes
    exp = parse_experiment(doc)
    prof = load_profile({"register_map": "split"}, DESIGN.limits)
    (cmd_span,) = prof.regmap().command_spans()
    force_unit = prof.regmap()["force_x_n"].unit_id
    amp_unit = cmd_span.unit_id
    assert (amp_unit, force_unit) == (1, 3)
    log = _RequestLog(monkeypatch)
    with run_emulator_in_thread(design="after", mode="lockstep", script=doc,
                                regmap=R.SPLIT_MAP) as emu:
        loop = log.loop = _loop(emu.port, prof)
        try:
            loop.request("start", "x1", exp)
            assert wait_until(lambda: max(emu.call(lambda r: r.amp.output_a)) > 0.0, 30.0), \
                loop.fault
            log.on = True
            emu.inject(exception_code=4, exception_unit=force_unit)
            assert wait_until(lambda: loop.state is State.FAULTED, 30.0)
            assert "Modbus exception 4" in loop.fault and f"unit {force_unit}" in loop.fault, \
                loop.fault
            # released by now (at the latest by the reconnect's first command)
            assert wait_until(lambda: emu.call(lambda r: r.amp.output_a) == (0.0,) * 4, 30.0)
            log.on = False
            rows = list(log.rows)
        finally:
            loop.stop()
    # the other units answered throughout: only the force sensor refused
    assert all(resp[0] & 0x80 == 0 for _, unit, _, resp, _ in rows if unit != force_unit)
    i = next(k for k, r in enumerate(rows) if r[1] == force_unit and r[3][0] & 0x80)
    fault_cycle = rows[i][0]
    writes = [(r[0], _command_write(r[2], cmd_span), r[4]) for r in rows[i + 1:]
              if r[1] == amp_unit and _command_write(r[2], cmd_span) is not None]
    assert writes, "no command reached the amplifier after the fault"
    cycle, (bits, cur), applied = writes[0]
    # the first command after the failed read releases: zero currents, ENABLE off ...
    assert cur == (0.0,) * 4 and not bits & R.CommandBits.ENABLE, (bits, cur)
    assert applied == (0.0,) * 4
    # ... in the very cycle whose read failed, not after a reconnect
    assert cycle == fault_cycle, (cycle, fault_cycle)


def test_a_timeout_releases_through_a_new_connection_in_that_cycle(monkeypatch):
    """The one-unit map's FC23 times out (every reply held back): the connection that timed
    out cannot carry another request, so the zero command goes over one new connection, in the
    same cycle, before the loop latches the fault."""
    doc = json.loads(EXAMPLE.read_text())
    doc["hand"]["segments"][2]["duration_s"] = 30.0
    exp = parse_experiment(doc)
    prof = load_profile(None, DESIGN.limits)
    (cmd_span,) = prof.regmap().command_spans()
    log = _RequestLog(monkeypatch)
    with run_emulator_in_thread(design="after", mode="lockstep", script=doc) as emu:
        log.attach(emu)
        loop = log.loop = _loop(emu.port, prof, timeout_s=0.2)
        try:
            loop.request("start", "x1", exp)
            assert wait_until(lambda: max(emu.call(lambda r: r.amp.output_a)) > 0.0, 30.0), \
                loop.fault
            log.on = True
            emu.inject(reply_delay_s=1.0)
            assert wait_until(lambda: loop.state is State.FAULTED, 30.0)
            assert loop.fault.startswith("timeout: "), loop.fault
            assert wait_until(lambda: emu.call(lambda r: r.amp.output_a) == (0.0,) * 4, 30.0)
            log.on = False
            rows = list(log.rows)
        finally:
            emu.inject(reply_delay_s=0.0)
            loop.stop()
    sent = [(r[0], _command_write(r[2], cmd_span), r[4]) for r in rows
            if _command_write(r[2], cmd_span) is not None]
    k = next(i for i, (_, (_, cur), _) in enumerate(sent) if cur == (0.0,) * 4)
    assert k >= 1, sent  # a command with current went out, its reply timed out ...
    (c_fault, _, _), (c_rel, (bits, _), applied) = sent[k - 1], sent[k]
    assert not bits & R.CommandBits.ENABLE and applied == (0.0,) * 4
    assert c_rel == c_fault, (c_rel, c_fault)  # ... and the release went in that cycle


def test_the_per_unit_exception_is_a_test_unit_register():
    """``inject_exception_unit`` over Modbus: only that unit refuses; 0 puts it back to all."""
    from pymodbus.client import ModbusTcpClient

    with run_emulator_in_thread(design="after", mode="lockstep", regmap=R.SPLIT_MAP,
                                test_unit=True) as emu:
        c = ModbusTcpClient("127.0.0.1", port=emu.port, timeout=2, retries=0)
        assert c.connect()
        try:
            sig = {s.name: s for s in R.SPLIT_MAP.block("test")}
            for name, value in (("inject_exception_unit", 2), ("inject_exception_code", 4)):
                rr = c.write_register(sig[name].address, value, device_id=R.TEST_UNIT_ID)
                assert not rr.isError(), rr
            for unit, refused in ((1, False), (2, True), (3, False)):
                rr = c.read_holding_registers(0, count=2, device_id=unit)
                assert rr.isError() == refused, (unit, rr)
                if refused:
                    assert rr.exception_code == 4
            rr = c.write_register(sig["inject_exception_unit"].address, 0,
                                  device_id=R.TEST_UNIT_ID)
            assert not rr.isError(), rr
            for unit in (1, 2, 3):
                rr = c.read_holding_registers(0, count=2, device_id=unit)
                assert rr.isError() and rr.exception_code == 4, (unit, rr)
        finally:
            c.close()
        with pytest.raises(ValueError, match="exception_unit"):
            emu.inject(exception_unit=R.TEST_UNIT_ID)


# -- non-finite and out-of-limit current commands --------------------------------------------

BAD_CURRENTS = (math.inf, -math.inf, math.nan)


@pytest.mark.parametrize("map_name", ["default", "split"])
@pytest.mark.parametrize("bad", BAD_CURRENTS, ids=("+inf", "-inf", "nan"))
def test_the_python_codec_refuses_a_non_finite_current(map_name, bad):
    prof = load_profile({"register_map": map_name}, DESIGN.limits)
    dev = ModbusDevice("127.0.0.1", 1, prof)
    dev._jit = None  # the Python path
    cmd = BrakeCommand((0.1, bad, 0.2, 0.3), 7)
    with pytest.raises(R.RegisterMapError, match="brake2_current_cmd_a: need a finite number"):
        dev._command_words(cmd)
    dev._cmd_codec = None  # the generic, per-signal path
    with pytest.raises(R.RegisterMapError, match="brake2_current_cmd_a: need a finite number"):
        dev._command_words(cmd)


@pytest.mark.skipif(not framecodec.available(), reason="numba is not installed")
@pytest.mark.parametrize("bad", BAD_CURRENTS, ids=("+inf", "-inf", "nan"))
def test_the_compiled_codec_refuses_a_non_finite_current(bad):
    dev = ModbusDevice("127.0.0.1", 1, load_profile(None, DESIGN.limits))
    assert dev._jit is not None
    body = dev._jit  # the compiled encoder writes the request's words into a byte buffer
    buf = __import__("numpy").zeros(2 * dev._cmd_codec.span.count, dtype="uint8")
    assert body.encode(1, 5, 0.1, 0.1, 0.1, 0.1, buf) == 0  # a finite command encodes
    assert body.encode(1, 5, 0.1, 0.1, bad, 0.1, buf) == 1  # refused: Python says why
    # the limit itself still clamps a finite current above it (the amplifier's own limit)
    assert body.encode(1, 5, 0.1, 0.1, 1e6, 0.1, buf) == 0


def _fixed_current(value: float, brake: int = 2, torque: bool = False):
    """A plugged-in cycle: the real computation, with one brake's current replaced (or its
    torque, and the current the clamp ``|τ|/K_t`` to the limit makes of it: the limit)."""

    def compute(*args):
        r = compute_cycle(*args)
        cur = list(r.current_a)
        if torque:
            tau = list(r.decision.tau_nm)
            tau[brake] = value
            cur[brake] = args[0].current_max_a[brake]
            return r._replace(current_a=tuple(cur),
                              decision=r.decision._replace(tau_nm=tuple(tau)))
        cur[brake] = value
        return r._replace(current_a=tuple(cur))

    return compute


@pytest.mark.parametrize("value,torque,words", [
    (math.inf, False, "non-finite current command on brake 3"),
    (math.nan, False, "non-finite current command on brake 3"),
    (5.0, False, "current command 5 A on brake 3 outside"),
    (math.inf, True, "non-finite torque command on brake 3"),
    (math.nan, True, "non-finite torque command on brake 3")],
    ids=("+inf", "nan", "above-limit", "torque+inf", "torque-nan"))
def test_the_loop_refuses_a_bad_current_command_naming_the_brake(monkeypatch, value, torque,
                                                                 words):
    prof = load_profile(None, DESIGN.limits)
    (cmd_span,) = prof.regmap().command_spans()
    log = _RequestLog(monkeypatch)
    with run_emulator_in_thread(design="after", mode="lockstep") as emu:
        log.attach(emu)
        loop = log.loop = _loop(emu.port, prof, compute=_fixed_current(value, torque=torque))
        log.on = True
        try:
            loop.request("arm")  # armed: the computed currents are commanded from now on
            assert wait_until(lambda: loop.state is State.FAULTED, 30.0)
            assert words in loop.fault, loop.fault
            log.on = False
        finally:
            loop.stop()
    sent = [w for w in (_command_write(r[2], cmd_span) for r in log.rows) if w is not None]
    assert sent
    # brake 3's bad current never went out, not even clamped to the limit
    assert all(cur[2] < prof.current_max_a[2] for _, cur in sent), sent


# -- a refused start says why ----------------------------------------------------------------

def _refusing_rig():
    """An emulator whose every unit answers Modbus exception 04 from the start: the bench's
    connect fails and latches a fault."""
    emu = run_emulator_in_thread(design="after", mode="realtime")
    emu.__enter__()
    emu.inject(exception_code=4)
    return emu


def _faulted(bench) -> dict:
    assert wait_until(lambda: bench.status()["state"] == "faulted", 60.0), bench.status()
    return bench.status()


def test_bench_client_start_against_a_faulted_bench_names_the_fault(tmp_path):
    from brakebench.runtime.client import BenchClient, BenchError

    emu = _refusing_rig()
    try:
        with BenchClient.spawn(rig=f"modbus://127.0.0.1:{emu.port}", data_dir=tmp_path,
                               realtime=False) as bench:
            fault = _faulted(bench)["fault"]
            assert "Modbus exception 4" in fault, fault
            with pytest.raises(BenchError) as err:
                bench.start_experiment("x1", json.loads(EXAMPLE.read_text()))
            msg = str(err.value)
            assert msg.startswith("start_experiment: not allowed in state faulted"), msg
            assert f"(fault: {fault}" in msg, (msg, fault)
    finally:
        emu.__exit__(None, None, None)


def test_brakebench_run_against_a_faulted_bench_prints_the_fault(tmp_path):
    import subprocess
    import sys

    emu = _refusing_rig()
    try:
        r = subprocess.run([sys.executable, "-m", "brakebench", "run", str(EXAMPLE), "--rig",
                            f"modbus://127.0.0.1:{emu.port}", "--data-dir", str(tmp_path)],
                           capture_output=True, text=True, timeout=300)
    finally:
        emu.__exit__(None, None, None)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 1, (r.returncode, r.stderr)
    assert lines and lines[-1].startswith(
        "brakebench: error: start_experiment: not allowed in state faulted (fault: "), r.stderr
    assert "Modbus exception 4" in lines[-1], lines[-1]
    assert "Traceback" not in r.stderr


def test_the_service_409_for_a_start_while_faulted_names_the_fault(tmp_path):
    """The service checks before it asks the bench (service/runner.py): run-now and the
    queue's start answer 409 naming the latched reason (a stand-in bench, faulted)."""
    from support.fakebench import FakeBench
    from support.service import controller, running_service

    reason = "timeout: unit 3 @0: no reply within 5 ms"

    def factory(cfg):
        b = FakeBench(cfg.data_dir)
        b.state, b.fault = "faulted", reason
        return b

    with running_service(tmp_path, factory) as (base, _app):
        c = controller(base)
        eid = c.post("/api/experiments", json={"name": "short", "controller": "coercive",
                                               "duration_s": 0.4}).json()["id"]
        for r in (c.post(f"/api/experiments/{eid}/run"), c.post("/api/queue/start")):
            assert r.status_code == 409, r.text
            assert reason in r.json()["detail"], r.text
