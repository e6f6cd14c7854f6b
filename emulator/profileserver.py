"""Serving a profile's devices over Modbus TCP (``--profile FILE``; :mod:`.profilerig` says what
the devices answer): one listener per distinct port of the profile, the watchdog's timer, a
handle for tests that serves from a thread of this process, and the command line's server."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from dataclasses import dataclass

from .eventloop import WatchdogTimer
from .modbus_tcp import _MBAP, ModbusServerProtocol
from .profiledevices import ProfileDevice, device_line
from .profilerig import Hold, ProfileRig, build_profile_rig
from .threaded import ServerThread


class ProfileProtocol(ModbusServerProtocol):
    """The project's Modbus TCP framing (:class:`ModbusServerProtocol`: connection cap, flow
    control) for one listener of a profile: units to devices, requests to
    :meth:`ProfileRig.handle`; no master arbitration (a vendor device has none) and no test
    unit. A held lockstep read holds that connection's later requests back, as a device that
    has not answered yet would."""

    def __init__(self, prig: ProfileRig, units: dict[int, ProfileDevice], registry: set,
                 clock: Callable[[], float], on_request: Callable[[], None],
                 max_connections: int):
        super().__init__(prig.rig, registry, clock, on_request, None, max_connections)
        self.prig = prig
        self.units = units
        self._held = False

    def _answer(self, tid: int, unit: int, pdu: bytes, now: float) -> bool:
        """The device's answer (framing and flow control are the base protocol's); a held
        lockstep read holds this connection's later requests until it is answered."""
        dev = self.units.get(unit)
        resp = self.prig.handle(dev, unit, pdu, now)
        if resp.__class__ is Hold:
            self._held = True
            self.prig.hold(resp, dev, lambda r, tid=tid, unit=unit: self._resume(tid, unit, r))
            return False
        self._send(tid, unit, resp)
        return self.transport is not None

    def _send(self, tid: int, unit: int, resp: bytes) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.write(_MBAP.pack(tid, 0, len(resp) + 1, unit) + resp)
        if self.on_request is not None:
            self.on_request()

    def _resume(self, tid: int, unit: int, resp: bytes) -> None:
        self._held = False
        self._send(tid, unit, resp)
        self._continue()


@dataclass(frozen=True, slots=True)
class Listener:
    """One bound port and the devices (by unit) it serves."""

    host: str
    port: int
    devices: tuple[str, ...]


class ProfileServer:
    """A profile's listeners on one asyncio loop: one per distinct host:port of the profile
    (devices sharing one are told apart by unit id), bound on ``host`` at the profile's ports
    or at free ports. The one timer is the watchdog's, as in :class:`EmulatorServer`."""

    def __init__(self, prig: ProfileRig, max_connections: int = 64):
        self.prig = prig
        self.max_connections = max_connections
        self.connections: set[ModbusServerProtocol] = set()
        self.servers: list[asyncio.base_events.Server] = []
        self.listeners: list[Listener] = []
        #: device name -> (host, port) it is served on
        self.addresses: dict[str, tuple[str, int]] = {}
        self._watchdog = WatchdogTimer(lambda: self.prig.bank.watchdog_due_s(),
                                       lambda now: self.prig.tick(now))

    async def start(self, host: str = "127.0.0.1", free_ports: bool = False) -> None:
        loop = asyncio.get_running_loop()
        groups: dict[tuple[str, int], dict[int, ProfileDevice]] = {}
        for spec in self.prig.layout.devices:
            groups.setdefault((spec.host, spec.port), {})[spec.unit] = \
                self.prig.devices[spec.name]
        for (_, port), units in groups.items():
            srv = await loop.create_server(
                lambda units=units: ProfileProtocol(self.prig, units, self.connections,
                                                    time.monotonic, self._after_request,
                                                    self.max_connections),
                host, 0 if free_ports else port, reuse_address=True, backlog=128)
            self.servers.append(srv)
            h, p = srv.sockets[0].getsockname()[:2]
            self.listeners.append(Listener(h, p, tuple(d.name for d in units.values())))
            for d in units.values():
                self.addresses[d.name] = (h, p)

    def _after_request(self) -> None:
        self._watchdog.kick()

    async def close(self) -> None:
        self._watchdog.cancel()
        for c in list(self.connections):
            c.close()
        for s in self.servers:
            s.close()
            await s.wait_closed()




class ProfileHandle(ServerThread):
    """A profile served from a daemon thread of this process (tests):
    ``addresses`` {device: (host, port)}, ``call(fn)`` on the server's thread, ``inject``."""

    def __init__(self, prig: ProfileRig, host: str = "127.0.0.1", free_ports: bool = True,
                 event_loop: str = "auto", max_connections: int = 64):
        self.prig = prig
        server = ProfileServer(prig, max_connections)

        async def start() -> ProfileServer:
            await server.start(host, free_ports)
            return server

        super().__init__(start, prig, event_loop, name="brakebench-profile-emu")
        self.addresses = dict(server.addresses)

    def inject(self, device: str | None = None, **kw) -> None:
        self.call(lambda p: p.inject(device, **kw))


def run_profile_in_thread(profile, host: str = "127.0.0.1", free_ports: bool = True,
                          event_loop: str = "auto", **kw) -> ProfileHandle:
    return ProfileHandle(build_profile_rig(profile, **kw), host, free_ports, event_loop)


async def serve_profile(prig: ProfileRig, args, sched, loop_name: Callable) -> None:
    """``brakebench emulator --profile``'s server until SIGINT/SIGTERM: one line per device
    (:func:`device_line`), then the ``listening on`` line of the first port; with
    ``--ready-json``, one :class:`brakebench.emulator.ready.EmulatorReady` line instead."""
    import signal

    srv = ProfileServer(prig, args.max_connections)
    await srv.start(args.host, args.free_ports)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    rig = prig.rig
    first = srv.listeners[0]
    if getattr(args, "ready_json", False):
        from .ready import EmulatorReady

        print(EmulatorReady(
            host=first.host, port=first.port, mode=rig.options.mode,
            fidelity=rig.plant.config.fidelity.level, plant_engine=rig.plant.engine,
            event_loop=loop_name(loop), design=rig.plant.design.name,
            priority=sched.priority, refused=sched.refused, profile=prig.layout.name,
            devices={s.name: tuple(srv.addresses[s.name]) for s in prig.layout.devices},
        ).to_line(), flush=True)
    else:
        for spec in prig.layout.devices:
            h, p = srv.addresses[spec.name]
            print(device_line(spec.name, spec.unit, h, p), flush=True)
        print(
            f"brakebench emulator: listening on {first.host}:{first.port} "
            f"(mode {rig.options.mode}, "
            f"profile {prig.layout.name}, {len(prig.devices)} devices on {len(srv.listeners)} "
            f"ports, fidelity {rig.plant.config.fidelity.level}, plant engine {rig.plant.engine}, "
            f"event loop {loop_name(loop)}, design {rig.plant.design.name}, test unit off, "
            f"master key off, priority {sched.priority}"
            + (f", refused: {sched.refused}" if sched.refused else "") + ")",
            flush=True,
        )
    await stop.wait()
    sched.release()
    await srv.close()

