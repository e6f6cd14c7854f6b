"""The compiled FC23 link sends exactly pymodbus' frames and accepts only the matching reply."""

from __future__ import annotations

import socket
import time

import pytest
from brakebench.device.fc23 import Fc23Link
from brakebench.device.protocol import (
    DeviceDisconnected,
    DeviceError,
    DeviceException,
    DeviceTimeout,
)
from hypothesis import given, settings
from hypothesis import strategies as st
from pymodbus.framer import FramerSocket
from pymodbus.pdu import DecodePDU
from pymodbus.pdu.register_message import (
    ReadWriteMultipleRegistersRequest,
    ReadWriteMultipleRegistersResponse,
)

word = st.integers(0, 0xFFFF)


def _link(read_count=25, write_count=6, unit=1, timeout_s=0.5):
    link = Fc23Link("127.0.0.1", 1, unit, 16, read_count, 0, write_count, timeout_s)
    a, b = socket.socketpair()
    a.settimeout(timeout_s)
    link._sock = a
    return link, b


def _reply(tid: int, regs, unit=1) -> bytes:
    r = ReadWriteMultipleRegistersResponse(registers=list(regs), dev_id=unit, transaction_id=tid)
    return FramerSocket(DecodePDU(True)).buildFrame(r)


@settings(max_examples=60)
@given(tid=word, unit=st.integers(1, 247), raddr=word, waddr=word,
       rcount=st.integers(1, 125), words=st.lists(word, min_size=1, max_size=121))
def test_request_frame_is_pymodbus_framers(tid, unit, raddr, waddr, rcount, words):
    link = Fc23Link("h", 1, unit, raddr, rcount, waddr, len(words), 0.01)
    req = ReadWriteMultipleRegistersRequest(read_address=raddr, read_count=rcount,
                                            write_address=waddr, write_registers=words,
                                            dev_id=unit, transaction_id=tid)
    assert link.request_frame(tid, words) == FramerSocket(DecodePDU(False)).buildFrame(req)


@settings(max_examples=30)
@given(regs=st.lists(word, min_size=25, max_size=25), words=st.lists(word, min_size=6,
                                                                     max_size=6))
def test_transaction_sends_the_frame_and_decodes_pymodbus_reply(regs, words):
    link, peer = _link()
    try:
        peer.sendall(_reply(1, regs))  # the reply may be waiting before the request is read
        assert link.transact(words) == tuple(regs)
        sent = peer.recv(4096)
        assert sent == link.request_frame(1, words)
    finally:
        link.close()
        peer.close()


def test_reply_in_pieces_is_reassembled():
    link, peer = _link()
    try:
        frame = _reply(1, range(25))
        peer.sendall(frame[:5])
        import threading

        t = threading.Timer(0.05, lambda: peer.sendall(frame[5:]))
        t.start()
        assert link.transact([0] * 6) == tuple(range(25))
        t.join()
    finally:
        link.close()
        peer.close()


def test_exception_reply_keeps_the_link():
    link, peer = _link()
    try:
        peer.sendall(bytes.fromhex("000100000003019704"))  # tid 1, unit 1, FC23|0x80, code 4
        with pytest.raises(DeviceException, match="Modbus exception 4"):
            link.transact([0] * 6)
        assert link.connected
        peer.sendall(_reply(2, range(25)))
        assert link.transact([0] * 6) == tuple(range(25))
    finally:
        link.close()
        peer.close()


@pytest.mark.parametrize("frame", [
    _reply(7, range(25)),  # another transaction's reply (a late one)
    _reply(1, range(25), unit=2),  # another unit
    _reply(1, range(24)),  # the wrong byte count
])
def test_a_reply_that_does_not_match_closes_the_link(frame):
    link, peer = _link()
    try:
        peer.sendall(frame)
        with pytest.raises(DeviceError, match="unexpected reply"):
            link.transact([0] * 6)
        assert not link.connected
    finally:
        link.close()
        peer.close()


def test_timeout_and_a_closed_peer():
    link, peer = _link(timeout_s=0.05)
    with pytest.raises(DeviceTimeout, match="no reply within 50 ms"):
        link.transact([0] * 6)
    assert not link.connected
    with pytest.raises(DeviceDisconnected):
        link.transact([0] * 6)
    peer.close()
    link, peer = _link()
    peer.close()
    with pytest.raises(DeviceDisconnected):
        link.transact([0] * 6)
    assert not link.connected


def test_counts_are_validated():
    with pytest.raises(ValueError, match="FC23"):
        Fc23Link("h", 1, 1, 0, 126, 0, 1, 0.01)


def test_modbus_device_gives_the_same_frames_over_both_cycle_transports():
    """Against two identical lockstep emulators: the compiled link and pymodbus' client."""
    from brakebench.device.modbus import ModbusDevice
    from brakebench.device.protocol import BrakeCommand
    from brakebench.emulator.server import run_emulator_in_thread

    doc = {"name": "t", "duration_s": 1.0,
           "hand": {"start_m": [0.3, 0.05], "segments": [
               {"kind": "line", "to_m": [0.33, 0.05], "speed_m_per_s": 0.1}]}}
    frames = {}
    for transport in ("compiled", "pymodbus"):
        with run_emulator_in_thread(design="after", mode="lockstep", script=doc) as emu:
            dev = ModbusDevice("127.0.0.1", emu.port, cycle_transport=transport)
            dev.connect()
            try:
                assert dev.info()["cycle_transport"] == transport
                frames[transport] = [dev.exchange(BrakeCommand((0.2, 0.0, 0.1, 0.0), hb))
                                     for hb in range(1, 200)]
            finally:
                dev.close()
    assert frames["compiled"] == frames["pymodbus"]


def test_a_timeout_noticed_late_waits_a_grace_for_the_reply():
    """The waiting thread noticed its timeout late (the clock says 30 ms went by for a 20 ms
    timeout: nobody was running), so the peer gets the grace: a reply in it is a late reply,
    not a lost link. A timeout noticed on time still closes the link, grace or not.

    The reply is sent from inside the link's check of the clock after its timeout, so it
    cannot arrive before the timeout however the host schedules the threads."""
    link, peer = _link(timeout_s=0.02)
    real = link._clock
    calls = []
    reply_in_grace = [True]

    def clock():
        calls.append(1)
        if len(calls) == 2:  # the check after the timeout: the peer answers now
            if reply_in_grace[0]:
                peer.sendall(_reply(1, range(25)))
            return real() + 0.03
        return real()

    link._clock = clock
    try:
        assert link.transact([0] * 6) == tuple(range(25))
        assert link.late_replies == 1 and link.connected
        # the next timeout is noticed on time: no grace, the link is closed
        link._clock = real
        _times_out_without_grace(link)
    finally:
        link.close()
        peer.close()
    # noticed late, but nothing comes in the grace either: a timeout all the same
    def late_and_silent(link):
        calls.clear()
        reply_in_grace[0] = False
        link._clock = clock

    _no_reply_in_the_grace(late_and_silent)


def _times_out_without_grace(link) -> None:
    """After one late reply taken in the grace: a timeout with no grace closes the link."""
    with pytest.raises(DeviceTimeout, match="no reply within 20 ms"):
        link.transact([0] * 6)
    assert not link.connected and link.late_replies == 1


def _no_reply_in_the_grace(prepare) -> None:
    """A link that ``prepare(link)`` gives the grace, and no reply in it: a timeout all the
    same, and the link is closed."""
    link, peer = _link(timeout_s=0.02)
    prepare(link)
    try:
        with pytest.raises(DeviceTimeout):
            link.transact([0] * 6)
        assert link.late_replies == 0 and not link.connected
    finally:
        link.close()
        peer.close()


def test_a_timeout_while_the_peer_is_runnable_waits_the_grace():
    """A local emulator in state R when the timeout comes (noticed on time) has the request and
    wants a CPU: the link waits the grace for its reply; a peer that is not runnable gets
    none. The reply is sent from inside the check, so it cannot come before the timeout."""
    link, peer = _link(timeout_s=0.02)
    asked = []

    def runnable_and_answers():
        asked.append(1)
        peer.sendall(_reply(1, range(25)))
        return True

    link.peer_runnable = runnable_and_answers
    try:
        assert link.transact([0] * 6) == tuple(range(25))
        assert asked == [1] and link.late_replies == 1 and link.connected
        link.peer_runnable = lambda: False  # asleep or gone: the timeout stands
        _times_out_without_grace(link)
    finally:
        link.close()
        peer.close()
    # runnable, but nothing comes in the grace either
    _no_reply_in_the_grace(lambda link: setattr(link, "peer_runnable", lambda: True))


def test_peer_watch_says_whether_the_peer_is_runnable():
    import subprocess
    import sys

    from brakebench.realtime.accounting import PeerWatch

    spin = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        time.sleep(0.5)
        assert PeerWatch(spin.pid).runnable()
        assert not PeerWatch(sleeper.pid).runnable()
    finally:
        for p in (spin, sleeper):
            p.kill()
            p.wait(10)
    assert not PeerWatch(spin.pid).runnable()  # reaped: gone
