"""The pymodbus sync clients of a single-connection rig, and its URL.

``io_wait`` (profile): ``"block"`` is pymodbus' own receive (``select(2)`` with the timeout);
``"poll"`` uses :class:`PollingTcpClient`, which polls the non-blocking socket until the reply
arrives or the timeout passes. pymodbus still frames the reply and matches the transaction; a
timeout is the same ``DeviceTimeout``, a peer that closes the same ``DeviceDisconnected``.
"""

from __future__ import annotations

import select
import time
from urllib.parse import urlparse

from pymodbus.client import ModbusTcpClient

__all__ = ["CLIENTS", "POLL_SPIN_S", "PollingTcpClient", "parse_rig_url"]


def parse_rig_url(url: str) -> tuple[str, int]:
    """``modbus://HOST:PORT`` → (host, port). Raises ValueError naming the field."""
    u = urlparse(url)
    if u.scheme != "modbus" or not u.hostname or u.port is None:
        raise ValueError(f"rig: need modbus://HOST:PORT, got {url!r}")
    return u.hostname, u.port


#: ``io_wait="poll"``: spin at most this long per receive, then wait in ``select(2)``.
POLL_SPIN_S = 1e-3


class PollingTcpClient(ModbusTcpClient):
    """``ModbusTcpClient`` whose receive spins on the non-blocking socket instead of sleeping
    in ``select(2)``.

    Why: on a KVM guest whose idle vCPUs execute HLT (cpuidle driver ``none``), a thread that
    blocks for the ~0.3 ms of a round trip wakes onto a cold CPU, and the Python code right
    after the wake (decoding, the control cycle) runs ~3x slower; holding
    ``/dev/cpu_dma_latency`` at 0 does not help there. Polling keeps the vCPU busy.

    The spin is bounded by ``POLL_SPIN_S`` (1 ms, longer than the round trip's p99.9 on this
    VM): past it the client sleeps in ``select(2)`` for the rest of the timeout. A SCHED_FIFO
    loop that spun for the whole timeout could starve the very process it waits for when
    that one shares its CPU (seen: an emulator at a lower real-time priority on a 2-core
    machine with the other core busy), and a late reply is a lost cycle anyway.

    Only ``recv(None)`` changes, the call pymodbus' sync transaction manager makes: it returns
    the bytes available as soon as there are any, ``b""`` once ``timeout`` (the client's
    ``timeout``, as in the blocking version) has passed without data - pymodbus turns that
    into ``ModbusIOException`` - and a peer that closed the socket raises
    ``ConnectionException`` through pymodbus' own handler. Other sizes use the base class.
    """

    def recv(self, size: int | None) -> bytes:
        sock = self.socket
        if size is not None or sock is None:
            return super().recv(size)
        sock.setblocking(False)
        clock = time.monotonic
        start = clock()
        end = start + (self.comm_params.timeout_connect or 0)
        spin_end = min(end, start + POLL_SPIN_S)
        receive = sock.recv
        while True:
            try:
                data = receive(4096)
            except (BlockingIOError, InterruptedError):
                now = clock()
                if now >= spin_end:
                    if now >= end or not select.select([sock], [], [], end - now)[0]:
                        return b""
                continue
            if not data:
                return self._handle_abrupt_socket_close(size, [], clock() - start)
            return data


CLIENTS = {"block": ModbusTcpClient, "poll": PollingTcpClient}
