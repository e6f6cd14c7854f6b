"""The rig over Modbus TCP (pymodbus sync client): one FC23 per cycle where the map allows.

* Contiguous image (``DEFAULT_MAP``: commands and inputs on one unit): one FC23 per cycle —
  write the command block, read the input block, in one round trip (the spec executes the
  write before the read). Split maps (``SPLIT_MAP``): one FC16 per command span, then one FC3
  per input span.
* Short timeout (the profile's ``timeout_s``, a few ms), ``retries=0``: a late reply is a
  fault, not a reason to stall the loop (pymodbus' defaults block for 12 s). A timeout or a
  transport error closes the socket, so no late reply can be mistaken for the next one;
  reconnecting is the caller's business, outside the hot path (the loop does it while
  faulted).
* Register words go through the span codec (:mod:`brakebench.device.spancodec`) and the
  cycle's FC23 through :mod:`brakebench.device.framecodec`: one call each way, the formulas of
  :mod:`brakebench.device.kernels.codec`.
* Encoder counts (int32, wrapping) are unwrapped into multi-turn angles with
  ``counts_delta``; plant time (uint32 µs) with ``u32_delta``. Both restart on ``connect``.
* ``io_wait`` (profile): ``"block"`` is pymodbus' own receive (``select(2)`` with the
  timeout); ``"poll"`` uses :class:`PollingTcpClient`, which polls the non-blocking socket
  until the reply arrives or the timeout passes. pymodbus still frames the reply and matches
  the transaction; a timeout is the same ``DeviceTimeout``, a peer that closes the same
  ``DeviceDisconnected``.
* The cycle's FC23 goes over :class:`brakebench.device.fc23.Fc23Link` (the same frames,
  packed and checked with one ``struct`` call each, ~5x less CPU than pymodbus' client) when
  ``cycle_transport="compiled"`` (the default) and ``io_wait`` is ``block``; pymodbus serves
  the configuration, split maps and single reads and writes.
* ``master_key`` (16 hex digits; default: the environment's ``BRAKEBENCH_RIG_KEY``): written
  first on every connection the device opens (one FC16 of the four ``master_key`` words), so
  a rig that names its master by key (the emulator the bench starts) takes this client's
  commands on each of them - a reconnect included - and nobody else's.
* The clients are not thread-safe: one owner thread (the loop's).
"""

from __future__ import annotations

import math
import os
import struct
from collections.abc import Callable

import numpy as np
from pymodbus.client import ModbusTcpClient
from pymodbus.exceptions import ConnectionException, ModbusException, ModbusIOException

from brakebench import jit

from . import codec, framecodec
from .fc23 import Fc23Link
from .kernels import codec as _kernels
from .pollclient import (  # noqa: F401 - POLL_SPIN_S, PollingTcpClient: re-exported
    CLIENTS,
    POLL_SPIN_S,
    PollingTcpClient,
    parse_rig_url,
)
from .profile import DeviceProfile
from .protocol import (
    BrakeCommand,
    DeviceDisconnected,
    DeviceError,
    DeviceException,
    DeviceTimeout,
    SensorFrame,
)
from .registers import (
    Command,
    RegisterMapError,
    pack_command,
    unpack_inputs,
)

TWO_PI = 2.0 * math.pi
#: the environment variable with the rig's master key (also the emulator's)
KEY_ENV = "BRAKEBENCH_RIG_KEY"
_new = tuple.__new__  # a NamedTuple from a tuple without its __new__'s argument handling
#: the codec's formulas on Python numbers, for the per-cycle Python path
_k = jit.interpreted(_kernels)
_clamp, _count_step, _time_step, _angle = _k.clamp, _k.count_step, _k.time_step, _k.angle


def _refuse_nonfinite(cur) -> None:
    """Raise ``RegisterMapError`` naming the first brake whose current is NaN or ±inf (a
    command is refused, never clamped to the limit)."""
    for i, c in enumerate(cur):
        if not math.isfinite(c):
            raise RegisterMapError(f"brake{i + 1}_current_cmd_a: need a finite number, "
                                   f"got {c!r}")



class ModbusDevice:
    #: encode and decode the cycle's FC23 with the compiled device.framecodec where it can (a
    #: subclass whose frames also unwrap elsewhere keeps the Python path, whose state is its
    #: own)
    compiled_codec = True

    def __init__(self, host: str, port: int, profile: DeviceProfile | None = None,
                 timeout_s: float | None = None, cycle_transport: str = "compiled",
                 master_key: str | None = None):
        if cycle_transport not in ("compiled", "pymodbus"):
            raise ValueError(f"cycle_transport: must be compiled or pymodbus, "
                             f"got {cycle_transport!r}")
        if master_key is None:
            master_key = os.environ.get(KEY_ENV) or None
        self._key = None
        if master_key is not None:
            try:
                self._key = list(struct.unpack(">4H", bytes.fromhex(master_key)))
            except (ValueError, struct.error):
                raise ValueError("master_key: must be 16 hex digits") from None
        self.cycle_transport = cycle_transport
        self.host, self.port = host, int(port)
        self.profile = profile or DeviceProfile()
        self.timeout_s = timeout_s if timeout_s is not None else self.profile.timeout_s
        self.regmap = self.profile.regmap()
        self._cmd_spans = self.regmap.command_spans()
        self._in_spans = self.regmap.input_spans()
        self.fc23 = (len(self._cmd_spans) == 1 and len(self._in_spans) == 1
                     and self._cmd_spans[0].unit_id == self._in_spans[0].unit_id)
        self._client: ModbusTcpClient | None = None
        self._link: Fc23Link | None = None
        self._scale = TWO_PI / self.profile.encoder_counts_per_rev
        # Compiled whole-block codecs (device.spancodec.SpanCodec): one struct call per block.
        lay = self.regmap._cmd_layout
        self._cmd_codec = lay[0][2] if lay is not None and len(lay) == 1 else None
        self._cmd_pick = lay[0][3] if self._cmd_codec is not None else None
        dec = self.regmap.input_decoder()
        self._in_dec = dec if dec is not None and dec.single is not None else None
        #: the cycle's FC23 as bytes both ways (exchange): one span each, canonical inputs
        self._bytes_path = (self._cmd_codec is not None and self._in_dec is not None
                            and self.regmap._in_exact)
        #: the bytes path compiled (device.framecodec), where numba is installed
        self._jit = None
        if self._bytes_path and self.compiled_codec and framecodec.available():
            self._jit = framecodec.DeviceCodec(self._cmd_codec, self._in_dec.single,
                                               self.profile, self._scale)
            self._cmd_body = np.zeros(2 * self._cmd_codec.span.count, dtype=np.uint8)
        #: the link whose request buffer the compiled path writes into (_bind)
        self._bound: object = None
        self._req_body = None
        self._reply_src: object = None  #: the reply buffer ``_reply`` views
        self._reply = None
        ks = self.regmap.block("session")
        self._key_at = (ks[0].unit_id, ks[0].address) if ks else None
        if self._key is not None and self._key_at is None:
            raise ValueError(f"master_key: the register map {self.regmap.name!r} has no "
                             "master_key registers")
        self._reset_unwrap()
        #: called when a reply times out; its text is added to the DeviceTimeout message (the
        #: bench process says what its emulator was doing)
        self.describe_peer: Callable[[], str] | None = None
        #: True while the peer (a local emulator) is runnable: a reply timeout then waits the
        #: compiled link's grace first (device/fc23.py)
        self.peer_runnable: Callable[[], bool] | None = None
        self._late_replies_closed = 0

    @classmethod
    def from_url(cls, url: str, profile: DeviceProfile | None = None,
                 timeout_s: float | None = None) -> ModbusDevice:
        host, port = parse_rig_url(url)
        return cls(host, port, profile, timeout_s)

    def _reset_unwrap(self) -> None:
        if self._jit is not None:
            self._jit.reset()
        self._counts_raw: tuple[int, ...] | None = None
        self._counts_acc = [0, 0, 0, 0]
        self._time_raw: int | None = None
        self._time_us = 0

    # ------------------------------------------------------------------ Device protocol
    def info(self) -> dict:
        return {"kind": "modbus", "url": f"modbus://{self.host}:{self.port}",
                "register_map": self.regmap.name, "fc23": self.fc23,
                "transactions_per_cycle": 1 if self.fc23 else
                len(self._cmd_spans) + len(self._in_spans),
                "timeout_s": self.timeout_s, "io_wait": self.profile.io_wait,
                "watchdog_timeout_ms": self.profile.watchdog_timeout_ms,
                "cycle_transport": "compiled" if self._link is not None else "pymodbus",
                "late_replies": self._late_replies_closed + (
                    self._link.late_replies if self._link is not None else 0),
                "profile": self.profile.name}

    def _open(self, timeout_s: float, io_wait: str = "block") -> ModbusTcpClient:
        c = CLIENTS[io_wait](self.host, port=self.port, timeout=timeout_s, retries=0,
                             reconnect_delay=0)
        if not c.connect():
            c.close()
            raise DeviceDisconnected(f"modbus://{self.host}:{self.port}: connection refused")
        if self._key is not None:
            unit, addr = self._key_at
            try:
                self._call(c.write_registers, unit, addr, address=addr, values=self._key,
                           device_id=unit)
            except DeviceError as exc:
                c.close()
                raise type(exc)(f"master key refused: {exc}") from None
        return c

    def connect(self, setup_timeout_s: float = 1.0) -> None:
        """Open the link. Configuration (watchdog, encoder resolution check) goes over a
        short-lived connection with a patient timeout; the cycle connection gets the short one.
        """
        self.close()
        if self._jit is not None:  # before any connection: a compile must not hold one open
            self._jit.prepare()
        else:
            codec.prepare()
        c = self._open(max(setup_timeout_s, self.timeout_s))
        self._client = c
        try:
            self._configure(c)
        finally:
            self._client = None
            c.close()
        if self.fc23 and self.cycle_transport == "compiled" and self.profile.io_wait == "block":
            cmd, inp = self._cmd_spans[0], self._in_spans[0]
            link = Fc23Link(self.host, self.port, cmd.unit_id, inp.address, inp.count,
                            cmd.address, cmd.count, self.timeout_s)
            link.peer_runnable = self.peer_runnable
            link.connect()
            if self._key is not None:
                link.present_key(*self._key_at, self._key, max(self.timeout_s, 1.0))
            self._link = link
        else:
            self._client = self._open(self.timeout_s, self.profile.io_wait)
        self._reset_unwrap()

    def _configure(self, c: ModbusTcpClient) -> None:
        if "watchdog_timeout_ms" in self.regmap:
            s = self.regmap["watchdog_timeout_ms"]
            words = self.regmap.encode({"watchdog_timeout_ms": self.profile.watchdog_timeout_ms})
            self._call(c.write_registers, s.unit_id, s.address,
                       address=s.address, values=[words[(s.unit_id, s.address)]],
                       device_id=s.unit_id)
        if "encoder_counts_per_rev" in self.regmap:
            s = self.regmap["encoder_counts_per_rev"]
            rr = self._call(c.read_holding_registers, s.unit_id, s.address, address=s.address,
                            count=s.words, device_id=s.unit_id)
            rig_cpr = self.regmap.decode(s.unit_id, s.address, rr.registers)[s.name]
            if rig_cpr and rig_cpr != self.profile.encoder_counts_per_rev:
                raise DeviceError(
                    "encoder_counts_per_rev: the profile says"
                    f" {self.profile.encoder_counts_per_rev}"
                    f" but the rig reports {rig_cpr} (unit {s.unit_id} @{s.address})")

    def close(self) -> None:
        link, self._link = self._link, None
        if link is not None:
            self._late_replies_closed += link.late_replies
            link.close()
        c, self._client = self._client, None
        if c is not None:
            try:
                c.close()
            except Exception:  # noqa: BLE001 - closing a broken socket must not raise
                pass

    def _call(self, fn, unit: int, address: int, /, **kw):
        try:
            rr = fn(**kw)
        except ModbusIOException as exc:
            self.close()
            raise DeviceTimeout(f"unit {unit} @{address}: no reply within "
                                f"{self.timeout_s * 1e3:g} ms ({exc})") from None
        except ConnectionException as exc:
            self.close()
            raise DeviceDisconnected(f"unit {unit} @{address}: connection lost ({exc})") from None
        except ModbusException as exc:
            self.close()
            raise DeviceError(f"unit {unit} @{address}: {exc}") from None
        except OSError as exc:
            self.close()
            raise DeviceDisconnected(f"unit {unit} @{address}: {exc}") from None
        if rr.isError():
            code = getattr(rr, "exception_code", "?")
            raise DeviceException(f"unit {unit} @{address}: Modbus exception {code}")
        return rr

    def _client_or_raise(self) -> ModbusTcpClient:
        if self._client is None:
            if self._link is None:
                raise DeviceDisconnected(f"modbus://{self.host}:{self.port}: not connected")
            self._client = self._open(self.timeout_s, self.profile.io_wait)  # single requests
        return self._client

    def _command_vector(self, cmd: BrakeCommand) -> tuple:
        """The command block's values of ``cmd`` (clamped, in the codec's order). A current
        that is not finite (NaN, ±inf) is refused (``RegisterMapError`` naming the brake),
        never clamped to the limit."""
        m = self.profile.current_max_a
        c0, c1, c2, c3 = cmd.current_a
        f0, f1, f2, f3 = float(c0), float(c1), float(c2), float(c3)
        if f0 * 0.0 + f1 * 0.0 + f2 * 0.0 + f3 * 0.0 != 0.0:  # NaN for a NaN or ±inf
            _refuse_nonfinite((f0, f1, f2, f3))
        return self._cmd_pick(((1 if cmd.enable else 0) | (2 if cmd.fault_reset else 0),
                               int(cmd.heartbeat) & 0xFFFF, _clamp(f0, m[0]), _clamp(f1, m[1]),
                               _clamp(f2, m[2]), _clamp(f3, m[3])))

    def _command_words(self, cmd: BrakeCommand):
        p = self.profile
        cur = cmd.current_a
        codec = self._cmd_codec
        if codec is not None and len(cur) == 4:
            sp = codec.span
            if self._jit is not None:  # the cycle's compiled encoder, where it takes them
                c0, c1, c2, c3 = cur
                body = self._cmd_body
                try:
                    code = self._jit.encode((1 if cmd.enable else 0) | (
                        2 if cmd.fault_reset else 0), cmd.heartbeat, c0, c1, c2, c3, body)
                except (TypeError, ValueError, OverflowError):  # not numbers numba takes
                    code = 1
                if code == 0:
                    return {sp.unit_id: (sp.address, list(codec._words.unpack(body)))}
            return {sp.unit_id: (sp.address, codec.encode(self._command_vector(cmd)))}
        cur = tuple(float(c) for c in cur)
        _refuse_nonfinite(cur)
        cur = tuple(_clamp(c, p.current_max_a[i]) for i, c in enumerate(cur))
        return pack_command(Command(enable=cmd.enable, heartbeat=cmd.heartbeat, current_a=cur,
                                    fault_reset=cmd.fault_reset), self.regmap)

    def write(self, cmd: BrakeCommand) -> None:
        c = self._client_or_raise()
        for unit, (start, words) in self._command_words(cmd).items():
            self._call(c.write_registers, unit, start, address=start, values=words,
                       device_id=unit)

    def release(self, cmd: BrakeCommand) -> str | None:
        """Write ``cmd`` (the loop's zero currents, ENABLE off) to every unit of the command
        block at once, through whatever still works, before the caller closes anything: the
        open connection (a failed transaction on another unit - an exception, a value that
        does not decode - leaves it usable); where no connection is left (a timeout or a lost
        connection closed it), one new connection with the profile's timeout. A unit that
        refuses does not stop the write to the others. Returns None when every unit took it,
        else why not (the rig's watchdog then releases what could not be reached)."""
        fresh = None
        try:
            if self._client is None and self._link is None:
                c = fresh = self._open(self.timeout_s)
            else:
                c = self._client_or_raise()
        except DeviceError as exc:
            return f"release not written: {exc}"
        failed = []
        try:
            for unit, (start, words) in self._command_words(cmd).items():
                try:
                    self._call(c.write_registers, unit, start, address=start, values=words,
                               device_id=unit)
                except DeviceException as exc:  # this unit refused; the connection is fine
                    failed.append(str(exc))
                except DeviceError as exc:  # the connection went: nothing more goes through
                    failed.append(str(exc))
                    break
        finally:
            if fresh is not None:
                fresh.close()
        return f"release not written: {'; '.join(failed)}" if failed else None

    def read(self) -> SensorFrame:
        c = self._client_or_raise()
        blocks = {}
        for sp in self._in_spans:
            rr = self._call(c.read_holding_registers, sp.unit_id, sp.address,
                            address=sp.address, count=sp.count, device_id=sp.unit_id)
            blocks[sp.unit_id] = (sp.address, rr.registers)
        if self._jit is not None:  # one span: every frame unwraps in the compiled state
            return self._frame_words(rr.registers)
        return self._frame(blocks)

    def exchange(self, cmd: BrakeCommand) -> SensorFrame:
        if not self.fc23:
            self.write(cmd)
            return self.read()
        link = self._link
        if link is not None:
            # the cycle's path: the command encoded to bytes, the reply decoded from them
            fast = self._bytes_path and len(cmd.current_a) == 4
            jit = self._jit
            try:
                if fast and jit is not None:
                    if link is not self._bound:
                        self._bind(link)
                    c0, c1, c2, c3 = cmd.current_a
                    try:
                        code = jit.encode((1 if cmd.enable else 0) | (2 if cmd.fault_reset else 0),
                                          cmd.heartbeat, c0, c1, c2, c3, self._req_body)
                    except (TypeError, ValueError, OverflowError):  # not numbers numba takes
                        code = 1
                    if code == 0:
                        buf = link.transact_request()
                    else:  # a value the compiled encoder refuses: Python's codec says why
                        buf = link.transact_bytes(self._cmd_codec.encode_bytes(
                            self._command_vector(cmd)))
                elif fast:
                    buf = link.transact_bytes(self._cmd_codec.encode_bytes(
                        self._command_vector(cmd)))
                else:
                    ((unit, (start, words)),) = self._command_words(cmd).items()
                    regs = link.transact(words)
            except DeviceTimeout as exc:
                self.close()
                if self.describe_peer is not None:
                    raise DeviceTimeout(f"{exc} (peer {self.describe_peer()})") from None
                raise
            except DeviceError:
                if not link.connected:
                    self.close()
                raise
            if fast and jit is not None:
                if buf is not self._reply_src:  # a link that reads every reply into one buffer
                    self._reply_src, self._reply = buf, np.frombuffer(buf, dtype=np.uint8)
                return _new(SensorFrame, jit.decode(self._reply, 9))
            if fast:
                try:
                    v = self._in_dec.decode_single_bytes(buf, 9)
                except RegisterMapError as exc:
                    raise DeviceError(f"cannot decode the input image: {exc}") from None
                return self._frame_from(v[0], v[1], v[2], v[3], v[4], (v[5], v[6], v[7], v[8]),
                                        (v[9], v[10]), (v[11], v[12], v[13], v[14]))
            if self._in_dec is not None:
                return self._frame_words(regs)
            return self._frame({unit: (self._in_spans[0].address, regs)})
        ((unit, (start, words)),) = self._command_words(cmd).items()
        sp = self._in_spans[0]
        c = self._client_or_raise()
        rr = self._call(c.readwrite_registers, unit, sp.address, read_address=sp.address,
                        read_count=sp.count, write_address=start, values=words, device_id=unit)
        if self._in_dec is not None:
            return self._frame_words(rr.registers)
        return self._frame({unit: (sp.address, rr.registers)})

    def _bind(self, link) -> None:
        """The compiled path's view of ``link``'s request, from its words' bytes on."""
        self._req_body = np.frombuffer(link.request, dtype=np.uint8)[link.body_offset:]
        self._bound = link

    # ------------------------------------------------------------------ decoding
    def _frame(self, blocks) -> SensorFrame:
        try:
            inp = unpack_inputs(blocks, self.regmap)
        except ValueError as exc:
            raise DeviceError(f"cannot decode the input image: {exc}") from None
        return self._frame_from(inp.status, inp.faults, inp.heartbeat_echo, inp.sample_counter,
                                inp.plant_time_us, inp.encoder_counts, inp.force_n,
                                inp.current_a)

    def _frame_words(self, words) -> SensorFrame:
        """One-span maps: the input span's words (as read) -> SensorFrame, one struct call."""
        if self._jit is not None:
            try:
                b = bytearray(self._in_dec.single._words.pack(*words))
            except (struct.error, TypeError):
                b = None  # not words: the Python decoder below says so
            if b is not None:
                return _new(SensorFrame, self._jit.decode(np.frombuffer(b, dtype=np.uint8), 0))
        if not self.regmap._in_exact:  # a map the canonical vector does not cover
            return self._frame({self._in_dec.single.span.unit_id:
                                (self._in_dec.single.span.address, words)})
        try:
            v = self._in_dec.decode_single(words)
        except RegisterMapError as exc:
            raise DeviceError(f"cannot decode the input image: {exc}") from None
        # v is the device.spancodec.IN_CANON vector
        return self._frame_from(v[0], v[1], v[2], v[3], v[4], (v[5], v[6], v[7], v[8]),
                                (v[9], v[10]), (v[11], v[12], v[13], v[14]))

    def _frame_from(self, status, faults, heartbeat_echo, counter, time_raw, raw, force,
                    current_a) -> SensorFrame:
        p = self.profile
        if self._counts_raw is None:
            self._counts_acc = acc = list(raw)
        else:
            acc = self._counts_acc
            prev = self._counts_raw
            for i in range(4):
                acc[i] = _count_step(acc[i], prev[i], raw[i])
        self._counts_raw = raw
        if self._time_raw is None:
            self._time_us = time_raw
        else:
            self._time_us = _time_step(self._time_us, self._time_raw, time_raw)
        self._time_raw = time_raw
        sc, sg, off = self._scale, p.encoder_sign, p.encoder_offset_rad
        theta = (_angle(sg[0], acc[0], sc, off[0]), _angle(sg[1], acc[1], sc, off[1]),
                 _angle(sg[2], acc[2], sc, off[2]), _angle(sg[3], acc[3], sc, off[3]))
        fs = p.force_scale
        # theta_b_rad, force_n, status, faults, counter, t_s, heartbeat_echo, current_a
        return SensorFrame(theta, (force[0] * fs[0], force[1] * fs[1]), int(status), int(faults),
                           counter, self._time_us * 1e-6, heartbeat_echo, current_a)
