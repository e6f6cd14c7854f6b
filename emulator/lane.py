"""The cycle's own FC23 (write exactly the command block, read exactly the input image) in
fewer calls than :func:`brakebench.emulator.modbus_tcp.handle_pdu` makes.

:class:`Fc23Paths` is the part of :class:`~brakebench.emulator.rig.EmulatedRig` (mixed in)
that serves it, by one of three paths with the same steps (request, write, lockstep period,
read) and the same reply:

* interpreted (:meth:`Fc23Paths.fc23_cycle` call by call): the amplifier and sensor kernels
  run interpreted, the words by the span codec;
* after a compiled catch-up, from the command on in one compiled call
  (:func:`brakebench.emulator.kernels.reply.exchange`);
* realtime with the compiled plant, the whole request in one compiled call
  (:func:`brakebench.emulator.kernels.reply.lane`).

:class:`CompiledLane` holds the compiled calls' tables and arrays for one rig's map and plant.
"""

from __future__ import annotations

import math
import struct

import numpy as np
from brakebench.device.kernels.codec import layout, where
from brakebench.device.signals import DType

from brakebench.jit import available, compile_notice, compiled, entry_point, stderr_say

from .amplifier import Amplifier
from .clock import CATCHUP_STEP_S
from .inputs import _DRAW, INPUT_NAMES
from .sensors import force_noise

_REPLY = "brakebench.emulator.kernels.reply"


def command_layout(codec, names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray] | None:
    """The decoder's tables for the command span's ``codec``: per value of ``names``, (byte
    offset in the span, dtype code, low word first) and its scale; None unless the codec holds
    exactly those values, the two words integers as they are and the currents floats (float32,
    or scaled), as the span codec's decoding gives them."""
    if sorted(codec.names) != sorted(names):
        return None
    sig = [codec.signals[codec.index(name)] for name in names]
    for name, s in zip(names, sig, strict=True):
        if (s.dtype is DType.FLOAT32 or s.scale != 1.0) != name.startswith("brake"):
            return None
    return (np.array([where(codec, s) for s in sig], dtype=np.int64),
            np.array([float(s.scale) for s in sig], dtype=np.float64))


class CompiledLane:
    """The compiled FC23 calls for a map's input and command spans (``in_codec``,
    ``cmd_codec``) and a plant with the compiled catch-up: :attr:`exchange` (from the command
    on) and :attr:`whole` (the catch-up too; None when the rig's catch-up may take its at-rest
    shortcut: no hand and no lag), each compiled (or loaded from the cache) here, on the types
    of every later call. ``ok`` False: the map's command span is not one the lane decodes."""

    def __init__(self, in_codec, cmd_codec, plant, amp: Amplifier, late_threshold_s: float,
                 step_s: float, pdu_len: int):
        K = compiled(_REPLY)
        cmd = command_layout(cmd_codec, K.CMD_NAMES)
        self.ok = cmd is not None
        self.whole = None
        if not self.ok:
            return
        rows, scales, nbytes = layout(in_codec, INPUT_NAMES)
        self.crow, self.cscale = cmd
        self.rows, self.scales = rows, scales
        self.vals = np.zeros(K.N_VALUES)
        self.buf = np.zeros(nbytes, dtype=np.uint8)
        self.sense = plant.sense_array()
        self.cfg = cfg = plant.config
        #: the sensors' constants as the sensor kernel takes them (compiled: floats)
        self.sensor = (float(plant.design.limits.encoder_counts_per_rev),
                       float(cfg.force_bias_n[0]), float(cfg.force_bias_n[1]),
                       float(cfg.force_resolution_n))
        self.lag = bool(plant.lag)
        pdu = bytes(pdu_len)
        a, c = amp.state, amp.inputs
        args = (pdu, 10, self.crow, self.cscale, 0.0, a, c, False, self.sense, self.sensor, 0,
                0, False, 0.0, 0.0, rows, scales, self.vals, self.buf)
        with compile_notice("the reply", (K.exchange,), 2, stderr_say("emulator")):
            K.exchange(*args)  # compiles (or loads the cache) the overload once, here
        self.exchange = entry_point(K.exchange, args)
        if plant.hand is not None or plant.lag:  # advance_to never takes its at-rest shortcut
            self.plant_arrays = plant.catch_up_arrays()
            _, S, _, out, _, _, _ = self.plant_arrays
            self.keep = np.empty(S.size + out.size)  # the plant's state and output
            largs = (*self.plant_arrays, self.keep, -math.inf, late_threshold_s, step_s,
                     CATCHUP_STEP_S, 0.0, self.lag, pdu, 10, self.crow, self.cscale, 0.0, a, c,
                     self.sensor, 0, 0, False, 0.0, 0.0, rows, scales, self.vals, self.buf)
            with compile_notice("the reply lane", (K.lane,), 1, stderr_say("emulator")):
                K.lane(*largs)  # compiled here too (a wall of -inf: no plant step)
            self.whole = entry_point(K.lane, largs)


class Fc23Paths:
    """The FC23 paths of a rig (mixed into :class:`~brakebench.emulator.rig.EmulatedRig`)."""

    def _init_fc23(self) -> None:
        #: (unit, the FC23's bytes 1-9, its length) of the cycle's own FC23 that
        #: :meth:`fc23_cycle` serves; None when the map does not lay the command block and the
        #: input image out as one span each on one unit
        self.fc23_lane: tuple[int, bytes, int] | None = None
        #: the compiled calls (:class:`CompiledLane`); None without numba, a compiled catch-up
        #: or a map the lane decodes
        self._lane_jit: CompiledLane | None = None
        regs = self.registers
        packer = regs.packer
        if regs.command_span is None or not packer.ok or len(packer.spans) != 1:
            return
        (cu, ca, cn) = regs.command_span[0]
        iu, start, end, _, _ = packer.spans[0]
        if iu != cu:
            return
        m = self.regmap
        self.fc23_lane = (cu, struct.pack(">HHHHB", start, end - start, ca, cn, 2 * cn),
                          10 + 2 * cn)
        self._lane_words = struct.Struct(f">{cn}H")
        self._lane_reply = struct.Struct(f">BB{end - start}H")
        self._lane_head = bytes((23, 2 * (end - start)))
        cmd_codec = m.span_codec(m.command_spans()[0], "command")
        (in_sp,) = (sp for sp in m.input_spans()
                    if (sp.unit_id, sp.address, sp.address + sp.count) == (iu, start, end))
        in_codec = m.span_codec(in_sp, "input")
        self._lane_decode = cmd_codec.decode_bytes
        self._lane_encode = in_codec.encode_bytes
        self._lane_in_words = struct.Struct(f">{end - start}H")
        if available() and self.plant.can_catch_up:
            lane = CompiledLane(in_codec, cmd_codec, self.plant, self.amp,
                                self.options.late_threshold_s, self.options.step_s,
                                self.fc23_lane[2])
            self._lane_jit = lane if lane.ok else None

    def exchange_values(self, words, bits: int, heartbeat: int, current_a, now_s: float
                        ) -> tuple | None:
        """An FC23 on the command block with its values already decoded (``bits``,
        ``heartbeat``, ``current_a``: what decoding ``words`` gives): the same steps as
        :func:`brakebench.emulator.modbus_tcp.handle_pdu` (request, write, lockstep period,
        read), returning the input values of the reply before encoding instead of the words.
        The image gets them only when a register read needs them (``_pending``). None: an
        injection started during the period; read the reply's words (:meth:`read`)."""
        self.on_request(now_s)
        (unit, address, n) = self.registers.command_span[0]
        self.image[unit][address : address + n] = words
        res = self.amp.command(bits, heartbeat, current_a, now_s)
        if res.valid and self.lockstep:
            self.step_period()
        self._dirty = True
        if self.injecting:
            return None
        self.amp.tick(now_s)
        vals = self._pending = self._input_values()
        self._dirty = False
        return vals

    def fc23_cycle(self, pdu: bytes, now_s: float) -> bytes:
        """The response PDU to the cycle's own FC23 (``pdu`` matches :attr:`fc23_lane`) while
        no injection is active (:attr:`injecting`): the steps of
        :func:`brakebench.emulator.modbus_tcp.handle_pdu` (request, write, lockstep period,
        read) and its reply, in fewer calls. The image gets the inputs when a register read
        needs them (``_pending``)."""
        lj = self._lane_jit
        if (lj is not None and lj.whole is not None and self._observed and not self.lockstep
                and (self._stale or self.plant.holds(self._state))):
            return self._lane_whole(pdu, now_s)
        return self._fc23_python(pdu, now_s, _DRAW)

    def _fc23_python(self, pdu: bytes, now_s: float, noise) -> bytes:
        """:meth:`fc23_cycle` call by call (``noise``: the force sensor's, already drawn, or
        ``_DRAW``)."""
        self.on_request(now_s)
        (unit, address, n), _, i_cmd, i_hb, pick = self.registers.command_span
        self.image[unit][address : address + n] = self._lane_words.unpack_from(pdu, 10)
        iu, start, end, _, pk = self.registers.packer.spans[0]
        if (self._sense_ok and self._lane_jit is not None and not self.lockstep
                and noise is _DRAW):
            return self._lane_compiled(pdu, now_s, pk)
        v = self._lane_decode(pdu, 10)
        if self.amp.command(v[i_cmd], v[i_hb], pick(v), now_s).valid and self.lockstep:
            self.step_period()
        if self.injecting:  # one started during the period: read as handle_pdu does
            self._dirty = True
            return self._lane_reply.pack(23, 2 * (end - start),
                                         *self.read(iu, start, end - start, now_s))
        self.amp.tick(now_s)  # as handle_pdu's read: latches a fault input set in the period
        self._dirty = False
        vals = self._pending = self._input_values(noise)
        return self._lane_head + self._lane_encode(pk(vals))

    def _lane_compiled(self, pdu: bytes, now_s: float, pk) -> bytes:
        """:meth:`fc23_cycle` from the command on, after a compiled catch-up in realtime: the
        command, the amplifier and the reply in one call; the reply interpreted, with the same
        noise, for a value that call does not compute."""
        lj = self._lane_jit
        cfg = lj.cfg
        amp = self.amp
        noise = force_noise(cfg, self.rng)
        gx, gy = (0.0, 0.0) if noise is None else noise
        code, a, counts = lj.exchange(
            pdu, 10, lj.crow, lj.cscale, now_s, amp.state, amp.inputs, self.lockstep, lj.sense,
            lj.sensor, self.late_steps, self.sample_counter, noise is not None, gx, gy, lj.rows,
            lj.scales, lj.vals, lj.buf)
        return self._lane_done(code, a, counts, noise, pk)

    def _lane_done(self, code: int, a: tuple, counts: tuple, noise, pk) -> bytes:
        """The amplifier's state from the compiled call, and its reply (``code`` 0) or the
        interpreted reply from the same noise (1)."""
        self.amp.load(a)
        self._dirty = False
        self._sensed_kin = self._sensed_torque = None
        if code:
            vals = self._pending = self._input_values(noise)
            return self._lane_head + self._lane_encode(pk(vals))
        self._frozen_counts = counts
        reply = self._pending = self._lane_head + self._lane_jit.buf.tobytes()
        return reply

    def _lane_whole(self, pdu: bytes, now_s: float) -> bytes:
        """:meth:`fc23_cycle` in realtime with the compiled catch-up, in one call: the
        catch-up, the command, the amplifier and the reply. A request that call leaves alone
        (a failed step; a watchdog trip that changes the torque outside a step) is served
        interpreted from the start, with the noise drawn."""
        lj = self._lane_jit
        cfg = lj.cfg
        amp = self.amp
        noise = force_noise(cfg, self.rng)
        gx, gy = (0.0, 0.0) if noise is None else noise
        t0 = self.t0_wall_s
        opts = self.options
        P, S, inp, out, pc, save, res = lj.plant_arrays
        code, a, counts = lj.whole(
            P, S, inp, out, pc, save, res, lj.keep, now_s - t0, opts.late_threshold_s,
            opts.step_s, CATCHUP_STEP_S, t0, lj.lag, pdu, 10, lj.crow, lj.cscale, now_s,
            amp.state, amp.inputs, lj.sensor, self.late_steps, self.sample_counter,
            noise is not None, gx, gy, lj.rows, lj.scales, lj.vals, lj.buf)
        if code >= 2:
            return self._fc23_python(pdu, now_s, noise)
        k = int(res[0])
        if k:
            self._stale = True
            self.plant.forget_returned()
            self.sample_counter += k
            self.late_steps += int(res[1])
            self.plant_steps += k
        self._sense_ok = True
        (unit, address, n) = self.registers.command_span[0]
        self.image[unit][address : address + n] = self._lane_words.unpack_from(pdu, 10)
        return self._lane_done(code, a, counts, noise, self.registers.packer.spans[0][4])
