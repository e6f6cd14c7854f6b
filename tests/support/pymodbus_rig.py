"""A rig of Modbus devices that brakebench did not write: pymodbus' own async TCP server.

:class:`PymodbusRig` reads a profile with ``devices`` and ``signals``, gives every port of it a
free one on 127.0.0.1 (devices that shared a port still share one), and serves each port with a
``pymodbus.server.ModbusTcpServer`` in one background asyncio thread. Each device is a
``pymodbus.simulator.SimDevice`` with separate holding and input register blocks covering its
signals' addresses (zeros). Its ``action`` hook (pymodbus calls it on every access with the
function code) is what the tests use to:

* record every request a device sees: ``rig.requests[device]`` holds (function code, address,
  count, values written or None); FC23 appears as the function code 23;
* put values in the datastore (``rig.set(signal, value)``, encoded with the signal's own type,
  orders and scale by :func:`brakebench.device.codec.encode_value`) and read back what the
  client wrote (``rig.get(signal)``);
* answer exception 01 to a function code the device does not list, as a device without it;
* where a device has brakebench's ``heartbeat``: echo each one written into its
  ``heartbeat_echo`` and count ``sample_counter`` up (the native map as a pymodbus device);
* make one device fail: ``rig.fail[device] = 4`` answers every request with exception 4, and
  ``rig.stop_port(port)`` stops one port's server.

Usage::

    with PymodbusRig("examples/profiles/vendor_split.json") as rig:
        rig.profile_path  # the profile, with the free ports, written to a temporary file
"""

from __future__ import annotations

import asyncio
import json
import socket
import tempfile
import threading
from pathlib import Path

from brakebench.device.codec import decode_value, encode_value
from brakebench.device.profile import load_profile
from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

#: the table each function code addresses
FC_TABLE = {1: "coil", 5: "coil", 15: "coil", 2: "discrete", 3: "holding", 6: "holding",
            16: "holding", 23: "holding", 4: "input"}


def free_ports(n: int) -> list[int]:
    socks = []
    try:
        for _ in range(n):
            s = socket.socket()
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def with_free_ports(doc: dict) -> dict:
    """A copy of a profile document whose ports are free ones (shared ports stay shared)."""
    doc = json.loads(json.dumps(doc))
    old = sorted({d["port"] for d in doc["devices"]})
    new = dict(zip(old, free_ports(len(old)), strict=True))
    for d in doc["devices"]:
        d["port"] = new[d["port"]]
        d["host"] = "127.0.0.1"
    return doc


def low_first(doc: dict) -> dict:
    """A copy of a profile document with every 32/64-bit signal in low-word-first order."""
    doc = json.loads(json.dumps(doc))
    for s in doc["signals"]:
        if s.get("type") in ("int32", "uint32", "float32", "float64"):
            s["word_order"] = "low_first"
    return doc


class PymodbusRig:
    def __init__(self, profile: str | Path | dict, *, tmpdir: str | Path | None = None):
        doc = json.loads(Path(profile).read_text()) if not isinstance(profile, dict) else profile
        self.doc = with_free_ports(doc)
        self._tmp = None
        if tmpdir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="brakebench-pymodbus-rig-")
            tmpdir = self._tmp.name
        self.profile_path = Path(tmpdir) / "profile.json"
        self.profile_path.write_text(json.dumps(self.doc, indent=1))
        self.profile = load_profile(self.profile_path)
        self.layout = self.profile.layout()
        self.regmap = self.layout.regmap
        self.devices = {d.name: d for d in self.layout.devices}
        #: device -> [(function code, address, count, values or None)]
        self.requests: dict[str, list] = {n: [] for n in self.devices}
        #: device -> an exception code every request gets (tests set it)
        self.fail: dict[str, int] = {}
        #: echo heartbeats and count samples (see the module docstring); False: a stuck echo
        self.echo = True
        self._regs: dict[tuple[str, str], tuple[int, list[int]]] = {}
        self._pending: dict[tuple[str, str], dict[int, int]] = {}
        self._lock = threading.RLock()
        self._servers: dict[int, ModbusTcpServer] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ datastore
    def _blocks(self, device: str):
        sigs = [s for s in self.regmap if s.device == device]
        out = {}
        for table in ("holding", "input"):
            ss = [s for s in sigs if s.table.value == table]
            if ss:
                lo, hi = min(s.address for s in ss), max(s.end for s in ss)
                out[table] = [SimData(lo, count=hi - lo, values=0,
                                      datatype=DataType.REGISTERS)]
            else:
                out[table] = [SimData(0, count=1, values=0, datatype=DataType.REGISTERS)]
        bit = [SimData(0, count=16, values=False, datatype=DataType.BITS)]
        # (coils, discrete inputs, holding registers, input registers)
        return (list(bit), list(bit), out["holding"], out["input"])

    def _action(self, device: str):
        functions = self.devices[device].functions
        m = self.regmap
        mine = {s.name: s for s in m if s.device == device}
        hb = mine.get("heartbeat")
        echo = mine.get("heartbeat_echo")
        counter = mine.get("sample_counter")

        def on_heartbeat(address, set_values):
            """A rig with brakebench's heartbeat: echo it and count a new sample on each
            write that carries one (what the native map's rig does, minus the plant)."""
            off = hb.address - address
            if not 0 <= off < len(set_values):
                return
            for s, v in ((echo, set_values[off]),
                         (counter, None if counter is None else
                          (decode_value(counter, self.words(counter.name)) + 1) % 2**32)):
                if s is not None and s.table.value == "holding":
                    start, regs = self._regs[(device, "holding")]
                    for i, w in enumerate(encode_value(s, v)):
                        regs[s.address + i - start] = w

        async def action(function_code, start_address, address, count, registers, set_values):
            with self._lock:
                self.requests[device].append(
                    (function_code, address, count,
                     None if set_values is None else list(set_values)))
                table = FC_TABLE.get(function_code)
                if table is not None:
                    key = (device, table)
                    self._regs[key] = (start_address, registers)
                    for a, w in self._pending.pop(key, {}).items():
                        registers[a - start_address] = w
                if (hb is not None and set_values is not None and table == "holding"
                        and self.echo):
                    on_heartbeat(address, set_values)
                code = self.fail.get(device)
            if code:
                return ExcCodes(code)
            if function_code not in functions:
                return ExcCodes.ILLEGAL_FUNCTION
            return None

        return action

    def set(self, name: str, value) -> None:
        """Put ``value`` (engineering units) into the signal's registers."""
        self.set_words(name, encode_value(self.regmap[name], value))

    def set_words(self, name: str, words: list[int]) -> None:
        """Put raw register words into the signal's registers (from its address on)."""
        s = self.regmap[name]
        with self._lock:
            key = (s.device, s.table.value)
            got = self._regs.get(key)
            if got is not None:
                start, regs = got
                for i, w in enumerate(words):
                    regs[s.address + i - start] = w
            else:
                p = self._pending.setdefault(key, {})
                for i, w in enumerate(words):
                    p[s.address + i] = w

    def words(self, name: str) -> list[int]:
        s = self.regmap[name]
        with self._lock:
            key = (s.device, s.table.value)
            pend = self._pending.get(key, {})
            got = self._regs.get(key)
            out = []
            for a in range(s.address, s.end):
                if a in pend:
                    out.append(pend[a])
                elif got is not None:
                    out.append(got[1][a - got[0]])
                else:
                    out.append(0)
            return out

    def get(self, name: str):
        """The signal's value in the datastore now (what the client last wrote)."""
        return decode_value(self.regmap[name], self.words(name))

    def rest_at_start_pose(self, design: str = "after") -> None:
        """Encoder counts of the handle at rest at the emulator's start pose (what the fake
        rig reports), through the profile's counts/rev, signs and offsets: a rig that can arm."""
        import math

        from brakebench.control.design import load_design
        from brakebench.runtime.fakerig import fake_frame_fn

        theta = fake_frame_fn(load_design(design))(0, None).theta_b_rad
        p = self.profile
        for i, th in enumerate(theta):
            counts = (th - p.encoder_offset_rad[i]) / p.encoder_sign[i]
            self.set(f"encoder{i + 1}_counts",
                     round(counts * p.encoder_counts_per_rev / (2 * math.pi)))

    def functions_seen(self) -> set[int]:
        with self._lock:
            return {r[0] for reqs in self.requests.values() for r in reqs}

    # ------------------------------------------------------------------ servers
    def start(self) -> PymodbusRig:
        ready = threading.Event()
        errors: list[BaseException] = []

        async def main():
            try:
                by_port: dict[int, list] = {}
                for name, d in self.devices.items():
                    by_port.setdefault(d.port, []).append(
                        SimDevice(d.unit, simdata=self._blocks(name),
                                  action=self._action(name)))
                for port, devs in by_port.items():
                    srv = ModbusTcpServer(devs, address=("127.0.0.1", port))
                    await srv.serve_forever(background=True)
                    self._servers[port] = srv
            except BaseException as exc:  # noqa: BLE001 - reported to start()'s caller
                errors.append(exc)
            finally:
                ready.set()

        self._loop = asyncio.new_event_loop()

        loop = self._loop

        def run():
            asyncio.set_event_loop(loop)
            loop.create_task(main())
            try:
                loop.run_forever()
            finally:
                loop.run_until_complete(loop.shutdown_asyncgens())
                loop.close()

        self._thread = threading.Thread(target=run, name="pymodbus-rig", daemon=True)
        self._thread.start()
        if not ready.wait(20) or errors:
            self.stop()
            raise RuntimeError(f"pymodbus rig did not start: {errors!r}")
        return self

    def stop_port(self, port: int) -> None:
        """Stop the server of one port (its devices stop answering; connections close)."""
        srv = self._servers.pop(port, None)
        if srv is not None and self._loop is not None:
            asyncio.run_coroutine_threadsafe(srv.shutdown(), self._loop).result(10)

    def stop(self) -> None:
        for port in list(self._servers):
            try:
                self.stop_port(port)
            except Exception:  # noqa: BLE001 - stopping what is left
                pass
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._loop.stop)
            if self._thread is not None:
                self._thread.join(10)
            self._loop = None
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> PymodbusRig:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def main(argv: list[str] | None = None) -> int:
    """``python -m tests.support.pymodbus_rig PROFILE [--low-first]``: serve the profile's devices
    (free ports), print ``{"profile": PATH}`` (the profile with those ports) and serve until
    stdin closes. For bench/bench_profile_rig.py and trying ``brakebench probe`` by hand."""
    import argparse
    import sys

    ap = argparse.ArgumentParser(prog="python -m tests.support.pymodbus_rig")
    ap.add_argument("profile")
    ap.add_argument("--low-first", action="store_true")
    args = ap.parse_args(argv)
    doc = json.loads(Path(args.profile).read_text())
    with PymodbusRig(low_first(doc) if args.low_first else doc) as rig:
        print(json.dumps({"profile": str(rig.profile_path)}), flush=True)
        sys.stdin.read()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
