"""ModbusDevice against the emulator over real loopback TCP (lockstep, in-thread server)."""

from __future__ import annotations

import math

import pytest
from brakebench.control.design import load_design
from brakebench.device.modbus import ModbusDevice, parse_rig_url
from brakebench.device.profile import ProfileError, load_profile
from brakebench.device.protocol import (
    BrakeCommand,
    DeviceDisconnected,
    DeviceException,
    DeviceTimeout,
)
from brakebench.device.registers import SPLIT_MAP, FaultBits
from brakebench.emulator.server import run_emulator_in_thread
from support.loop import wait_until

DESIGN = load_design("after")
PROFILE = load_profile(None, DESIGN.limits)
SCRIPT = {"hand": {"start_m": [0.28, 0.12], "segments": [
    {"kind": "line", "to_m": [0.25, 0.05], "speed_m_per_s": 0.1}]}, "fidelity": "kinematic"}


def _cmd(hb, cur=(0.0, 0.0, 0.0, 0.0), **kw):
    return BrakeCommand(cur, hb, **kw)


@pytest.fixture()
def emu():
    with run_emulator_in_thread(design="after", mode="lockstep", script=SCRIPT) as e:
        yield e


def test_fc23_exchange_advances_lockstep_and_unwraps(emu):
    dev = ModbusDevice("127.0.0.1", emu.port, PROFILE, timeout_s=2.0)
    dev.connect()
    try:
        assert dev.fc23 and dev.info()["transactions_per_cycle"] == 1
        f0 = dev.read()
        frames = [dev.exchange(_cmd(hb)) for hb in range(1, 51)]
        assert [f.counter - f0.counter for f in frames] == list(range(1, 51))
        assert math.isclose(frames[-1].t_s - f0.t_s, 0.050, abs_tol=1e-9)
        assert frames[-1].heartbeat_echo == 50
        # a repeated heartbeat is not a new command: the plant does not advance (stale)
        again = dev.exchange(_cmd(50))
        assert again.counter == frames[-1].counter
        # the handle follows the kinematic script: the angles move, consistently with the rig
        assert frames[-1].theta_b_rad != f0.theta_b_rad
        assert frames[-1].faults == 0
    finally:
        dev.close()


def test_split_map_uses_several_transactions():
    with run_emulator_in_thread(design="after", mode="lockstep", script=SCRIPT,
                                regmap=SPLIT_MAP) as e:
        prof = load_profile({"register_map": "split"}, DESIGN.limits)
        dev = ModbusDevice("127.0.0.1", e.port, prof, timeout_s=2.0)
        dev.connect()
        try:
            assert not dev.fc23 and dev.info()["transactions_per_cycle"] == 4
            f1 = dev.exchange(_cmd(1, (0.1, 0.2, 0.3, 0.4)))
            f2 = dev.exchange(_cmd(2, (0.1, 0.2, 0.3, 0.4)))
            assert f2.counter == f1.counter + 1
            assert f2.current_a == pytest.approx((0.1, 0.2, 0.3, 0.4), abs=1e-3)
        finally:
            dev.close()


def test_faults_over_the_wire(emu):
    dev = ModbusDevice("127.0.0.1", emu.port, PROFILE, timeout_s=0.05)
    dev.connect()
    try:
        dev.exchange(_cmd(1))
        emu.inject(amplifier_fault=True)
        f = dev.exchange(_cmd(2))
        assert f.faults & FaultBits.AMPLIFIER
        emu.inject(amplifier_fault=False, estop=True)
        assert dev.exchange(_cmd(3)).faults & FaultBits.ESTOP
        emu.inject(estop=False)
        dev.exchange(_cmd(4, fault_reset=True))
        assert dev.exchange(_cmd(5)).faults == 0
        # over-current: a command above the amplifier limit latches OVER_CURRENT (from a
        # client of its own, once the first one has let go: one commanding master at a time)
        dev.close()
        assert wait_until(lambda: emu.arbiter.master is None)
        raw = ModbusDevice("127.0.0.1", emu.port, load_profile({"current_max_a": 100.0}),
                           timeout_s=0.05)
        raw.connect()
        assert raw.exchange(_cmd(6, (5.0, 0, 0, 0))).faults & FaultBits.OVER_CURRENT
        raw.close()
        assert wait_until(lambda: emu.arbiter.master is None)
        dev.connect()
        # reply delay beyond the timeout: DeviceTimeout, and the socket is dropped
        emu.inject(reply_delay_s=0.2)
        with pytest.raises(DeviceTimeout, match="no reply"):
            dev.exchange(_cmd(7))
        with pytest.raises(DeviceDisconnected):
            dev.exchange(_cmd(8))
        emu.inject(reply_delay_s=0.0)
        dev.connect()
        dev.exchange(_cmd(9))
        emu.inject(drop_connections=True)
        with pytest.raises((DeviceDisconnected, DeviceTimeout)):
            for hb in range(10, 20):
                dev.exchange(_cmd(hb))
    finally:
        dev.close()


def test_modbus_exception_names_unit_and_address(emu):
    prof = load_profile({"unit_ids": {"1": 7}}, DESIGN.limits)  # no unit 7 on the emulator
    dev = ModbusDevice("127.0.0.1", emu.port, prof, timeout_s=0.5)
    with pytest.raises(DeviceException, match="unit 7"):
        dev.connect()
    dev.close()


def test_lost_connection_and_refused():
    with run_emulator_in_thread(design="after", mode="lockstep", script=SCRIPT) as e:
        port = e.port
        dev = ModbusDevice("127.0.0.1", port, PROFILE, timeout_s=0.2)
        dev.connect()
        dev.exchange(_cmd(1))
    with pytest.raises((DeviceDisconnected, DeviceTimeout)):
        dev.exchange(_cmd(2))
    with pytest.raises(DeviceDisconnected, match="refused"):
        dev.connect()


def test_profile_validation_and_urls(tmp_path):
    with pytest.raises(ProfileError, match="register_map"):
        load_profile({"register_map": "weird"})
    with pytest.raises(ProfileError, match="encoder_sign"):
        load_profile({"encoder_sign": [1, 1, 2, 1]})
    with pytest.raises(ProfileError, match="timeout_s"):
        load_profile({"timeout_s": 0})
    with pytest.raises(ProfileError, match="cannot read"):
        load_profile(str(tmp_path / "missing.json"))
    p = load_profile({"torque_max_nm": 5.0, "current_max_a": 1.0,
                      "torque_constant_nm_per_a": [2, 2, 2, 2]})
    assert p.effective_torque_max_nm == (2.0, 2.0, 2.0, 2.0)
    assert p.current_for(10.0, 0) == 1.0
    assert parse_rig_url("modbus://127.0.0.1:5020") == ("127.0.0.1", 5020)
    with pytest.raises(ValueError, match="rig"):
        parse_rig_url("modbus://nohost")


@pytest.mark.parametrize("io_wait", ["block", "poll"])
def test_io_wait_modes_keep_timeout_and_disconnect_semantics(emu, io_wait):
    import time

    from brakebench.device.modbus import PollingTcpClient

    prof = load_profile({"io_wait": io_wait}, DESIGN.limits)
    dev = ModbusDevice("127.0.0.1", emu.port, prof, timeout_s=0.1)
    dev.connect()
    try:
        assert isinstance(dev._client, PollingTcpClient) is (io_wait == "poll")
        assert dev.info()["io_wait"] == io_wait
        frames = [dev.exchange(_cmd(hb, (0.1, 0.0, 0.2, 0.0))) for hb in range(1, 21)]
        assert [f.counter for f in frames] == list(range(frames[0].counter,
                                                         frames[0].counter + 20))
        assert frames[-1].heartbeat_echo == 20
        assert frames[-1].current_a == pytest.approx((0.1, 0.0, 0.2, 0.0), abs=1e-3)
        # a reply later than the spin but within timeout_s still arrives (poll: via select)
        emu.inject(reply_delay_s=0.02)
        assert dev.exchange(_cmd(21, (0.3, 0.0, 0.0, 0.0))).heartbeat_echo == 21
        # no reply within timeout_s: DeviceTimeout, never earlier than the timeout
        emu.inject(reply_delay_s=0.5)
        t0 = time.monotonic()
        with pytest.raises(DeviceTimeout, match="no reply within 100 ms"):
            dev.exchange(_cmd(121))
        assert time.monotonic() - t0 >= 0.1
        with pytest.raises(DeviceDisconnected, match="not connected"):  # the socket was dropped
            dev.exchange(_cmd(122))
        emu.inject(reply_delay_s=0.0)
        dev.connect()
        assert dev.exchange(_cmd(23)).heartbeat_echo == 23
        # the peer closes the connection: DeviceDisconnected (not a timeout); a client of its
        # own, once the first has let go (one commanding master at a time)
        dev.close()
        assert wait_until(lambda: emu.arbiter.master is None)
        slow = ModbusDevice("127.0.0.1", emu.port, prof, timeout_s=2.0)
        slow.connect()
        try:
            slow.exchange(_cmd(24))
            emu.inject(drop_connections=True)
            with pytest.raises(DeviceDisconnected):
                for hb in range(25, 100):
                    slow.exchange(_cmd(hb))
                    time.sleep(0.005)
        finally:
            slow.close()
    finally:
        dev.close()


def test_io_wait_is_validated():
    with pytest.raises(ProfileError, match=r"io_wait: must be one of \['block', 'poll'\]"):
        load_profile({"io_wait": "spin"})
    assert load_profile(None).io_wait == "block"
    assert load_profile({"io_wait": "poll"}).to_dict()["io_wait"] == "poll"


def test_a_reply_timeout_says_what_the_emulator_process_was_doing(tmp_path):
    """The bench gives its device a peer describer: a timeout names the emulator's state,
    scheduling, wait channel and its CPU and run-queue wait since the last status poll."""
    from brakebench.emulator.server import spawn_emulator_process

    from brakebench.realtime.accounting import PeerWatch

    with spawn_emulator_process(design="after", mode="realtime", test_unit=True) as emu:
        pid = emu.proc.pid
        peer = PeerWatch(pid)
        dev = ModbusDevice("127.0.0.1", emu.port, PROFILE, timeout_s=0.05)
        dev.describe_peer = lambda: "emulator " + peer.describe()
        dev.connect()
        try:
            dev.exchange(_cmd(1))
            emu.inject(reply_delay_s=0.3)
            with pytest.raises(DeviceTimeout) as err:
                dev.exchange(_cmd(2))
            msg = str(err.value)
            assert "no reply within 50 ms" in msg
            assert f"(peer emulator pid {pid}: " in msg
            assert "SCHED_OTHER on CPU" in msg and "wait channel" in msg
            assert "for a CPU" in msg  # run-queue wait since the PeerWatch's mark
        finally:
            dev.close()
    assert peer.describe() == f"pid {pid}: gone"
