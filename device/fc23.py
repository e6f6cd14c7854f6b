"""The cycle's FC23 (read/write multiple registers) over a socket the device owns.

One control cycle is one FC23 transaction on a map whose command and input blocks sit on one
unit. pymodbus' sync client spends ~120 µs of CPU per transaction here (request and response
objects, the framer, the transaction manager); the same frame packed with one ``struct`` call
and the reply checked and unpacked with another costs ~25 µs (``bench/bench_device_fc23.py``).
The frames are exactly pymodbus' (``tests/integration/test_device_fc23.py`` compares them with its
``FramerSocket`` and PDU classes); pymodbus stays the implementation for everything else
(configuration, split maps, single reads and writes).

A reply is accepted only if it carries this request's transaction id, unit, function code and
byte count; anything else closes the socket (a TCP stream cannot be resynchronised), as does
a timeout, so a late reply is never taken for the next request's.

A timeout that the waiting thread itself noticed late -- the wait ended more than
:data:`LATE_WAKE_S` after it was due, so this thread (and, on a shared CPU, the emulator that
answers it) was not running: the host descheduled the virtual CPU, or it was held by higher
priorities -- first waits :data:`GRACE_S` more, and so does a timeout while the peer is known
to be runnable (:attr:`Fc23Link.peer_runnable`: the emulator on this host, in state R -- it
has the request and wants a CPU: the host took the virtual CPU away and gave it back to this
thread, the higher priority, first). The peer then gets the CPU it did not have,
and a reply that comes in that grace counts in :attr:`Fc23Link.late_replies` rather than as a
lost link. A peer that really is silent still times out after ``timeout_s`` plus at most the
grace.
"""

from __future__ import annotations

import socket
import struct
import time
from collections.abc import Callable

from .protocol import DeviceDisconnected, DeviceError, DeviceException, DeviceTimeout

#: a timeout noticed this much later than due was not the peer's silence alone (see above)
LATE_WAKE_S = 2e-3
GRACE_S = 5e-3

_MBAP = struct.Struct(">HHHB")
_EXC = struct.Struct(">HHHBBB")  # MBAP + function code | 0x80 + exception code


class Fc23Link:
    """FC23 transactions: write ``write_count`` registers at ``write_address``, then read
    ``read_count`` at ``read_address``, on ``unit``."""

    def __init__(self, host: str, port: int, unit: int, read_address: int, read_count: int,
                 write_address: int, write_count: int, timeout_s: float):
        if not 1 <= read_count <= 125 or not 1 <= write_count <= 121:
            raise ValueError("FC23: read 1..125 and write 1..121 registers")
        self.host, self.port, self.unit = host, port, unit
        self.read_address, self.write_address = read_address, write_address
        self.timeout_s = timeout_s
        self._sock: socket.socket | None = None
        self._tid = 0
        n = write_count
        # MBAP (tid, protocol 0, length, unit) + FC23 header + the words
        self._req = struct.Struct(f">HHHBBHHHHB{n}H")
        self._req_head = struct.Struct(">HHHBBHHHHB")  # _req without the words
        self._wbody = struct.Struct(f">{n}H")
        self._req_len = 1 + 10 + 2 * n  # unit + PDU
        self._head = (read_address, read_count, write_address, n, 2 * n)
        self._reply_len = 7 + 2 + 2 * read_count  # MBAP + fc, byte count + words
        self._reply_head = struct.Struct(">HHHBBB")
        self._words = struct.Struct(f">{read_count}H")
        self._buf = bytearray(self._reply_len)
        #: the request :meth:`transact_request` sends: the header, then the words' bytes
        self.request = bytearray(self._req_head.size + self._wbody.size)
        self._view = memoryview(self._buf)
        self._read_count = read_count
        self.late_replies = 0  #: replies that came in the grace after a timeout
        #: True while the peer is runnable (a local emulator); None: a peer we cannot see
        self.peer_runnable: Callable[[], bool] | None = None
        self._clock = time.perf_counter

    @property
    def connected(self) -> bool:
        return self._sock is not None

    def connect(self) -> None:
        self.close()
        try:
            s = socket.create_connection((self.host, self.port), timeout=max(self.timeout_s, 1.0))
        except OSError as exc:
            raise DeviceDisconnected(f"modbus://{self.host}:{self.port}: {exc}") from None
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        s.settimeout(self.timeout_s)
        self._sock = s

    def close(self) -> None:
        s, self._sock = self._sock, None
        if s is not None:
            try:
                s.close()
            except OSError:
                pass

    def present_key(self, unit: int, addr: int, key, timeout_s: float) -> None:
        """Write the master ``key`` (four words, at ``addr`` of ``unit``) on this link's own
        connection (one FC16, its reply checked, waiting up to ``timeout_s``), before its
        first FC23: the connection that must be the rig's master is this one."""
        sock = self._sock
        req = struct.pack(">HHHBBHHB4H", 0, 0, 15, unit, 16, addr, 4, 8, *key)
        where = f"unit {unit} @{addr}: master key"
        try:
            sock.settimeout(timeout_s)
            sock.sendall(req)
            rep = b""
            while len(rep) < 9:
                part = sock.recv(12 - len(rep))
                if not part:
                    raise ConnectionResetError("the peer closed the connection")
                rep += part
                if len(rep) >= 9 and rep[7] & 0x80:
                    break
            if rep[7] == 16 | 0x80:
                raise DeviceException(f"{where} refused: Modbus exception {rep[8]}")
            while len(rep) < 12:
                part = sock.recv(12 - len(rep))
                if not part:
                    raise ConnectionResetError("the peer closed the connection")
                rep += part
            if rep[7] != 16 or struct.unpack_from(">HH", rep, 8) != (addr, 4):
                raise DeviceError(f"{where}: unexpected reply {rep.hex()}")
        except TimeoutError:
            self.close()
            raise DeviceTimeout(f"{where}: no reply") from None
        except OSError as exc:
            self.close()
            raise DeviceDisconnected(f"{where}: connection lost ({exc})") from None
        except DeviceError:
            self.close()
            raise
        finally:
            if self._sock is not None:
                self._sock.settimeout(self.timeout_s)

    def request_frame(self, tid: int, words) -> bytes:
        """The request as sent (also what the tests compare with pymodbus' framer)."""
        return self._req.pack(tid, 0, self._req_len, self.unit, 23, *self._head, *words)

    def transact(self, words) -> tuple[int, ...]:
        """Send one FC23 with ``words``; the registers read. Raises DeviceError subclasses."""
        if not self.connected:
            raise DeviceDisconnected(f"modbus://{self.host}:{self.port}: not connected")
        return self._words.unpack_from(self.transact_bytes(self._wbody.pack(*words)), 9)

    def transact_bytes(self, body: bytes) -> bytearray:
        """:meth:`transact` with the words as their big-endian bytes (``body``: ``write_count``
        words); returns the reply's buffer, the registers read from offset 9 (overwritten by
        the next transaction)."""
        if self._sock is None:
            raise DeviceDisconnected(f"modbus://{self.host}:{self.port}: not connected")
        self._tid = tid = (self._tid + 1) & 0xFFFF
        return self._send(self._req_head.pack(tid, 0, self._req_len, self.unit, 23,
                                              *self._head) + body, tid)

    @property
    def body_offset(self) -> int:
        """Where the words start in :attr:`request`."""
        return self._req_head.size

    def transact_request(self) -> bytearray:
        """:meth:`transact_bytes` with the words already in :attr:`request` from
        :attr:`body_offset`; this writes the header before them."""
        if self._sock is None:
            raise DeviceDisconnected(f"modbus://{self.host}:{self.port}: not connected")
        self._tid = tid = (self._tid + 1) & 0xFFFF
        req = self.request
        self._req_head.pack_into(req, 0, tid, 0, self._req_len, self.unit, 23, *self._head)
        return self._send(req, tid)

    def _send(self, req, tid: int) -> bytearray:
        s = self._sock
        where = f"unit {self.unit} @{self.read_address}"
        try:
            t_sent = self._clock()
            s.sendall(req)
            try:
                got = self._recv_at_least(s, 9)
            except TimeoutError:
                if (self._clock() - t_sent <= self.timeout_s + LATE_WAKE_S
                        and not (self.peer_runnable is not None and self.peer_runnable())):
                    raise
                got = self._recv_in_grace(s)
            rtid, proto, length, unit, fc, count = self._reply_head.unpack_from(self._buf)
            if fc == 23 | 0x80:  # an exception reply: MBAP + 2 bytes
                if rtid != tid or length != 3:
                    raise DeviceError(f"{where}: malformed exception reply")
                raise DeviceException(f"{where}: Modbus exception {count}")
            if (rtid != tid or proto != 0 or unit != self.unit or fc != 23
                    or count != 2 * self._read_count or length != 3 + count):
                raise DeviceError(f"{where}: unexpected reply (transaction {rtid}/{tid}, "
                                  f"unit {unit}, function {fc}, {count} bytes)")
            if got < self._reply_len:
                self._recv_at_least(s, self._reply_len, got)
        except DeviceException:
            raise  # the link is fine: the rig refused this request
        except DeviceError:
            self.close()
            raise
        except TimeoutError:
            self.close()
            raise DeviceTimeout(f"{where}: no reply within {self.timeout_s * 1e3:g} ms") from None
        except OSError as exc:
            self.close()
            raise DeviceDisconnected(f"{where}: connection lost ({exc})") from None
        return self._buf

    def _recv_in_grace(self, s: socket.socket) -> int:
        s.settimeout(GRACE_S)
        try:
            got = self._recv_at_least(s, 9)
        finally:
            s.settimeout(self.timeout_s)
        self.late_replies += 1
        return got

    def _recv_at_least(self, s: socket.socket, n: int, got: int = 0) -> int:
        view = self._view
        while got < n:
            k = s.recv_into(view[got:], self._reply_len - got)
            if k == 0:
                raise ConnectionResetError("the peer closed the connection")
            got += k
        return got
