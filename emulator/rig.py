"""The emulated rig behind the registers: plant + amplifier + sensors + fault injection.

:class:`EmulatedRig` answers register reads and writes (addresses and encodings only from
:mod:`brakebench.device.registers`) and advances the plant: in ``lockstep`` by one control period
per valid command, in ``realtime`` on demand: each request first integrates the plant up to its
arrival time (:meth:`EmulatedRig.on_request`) in the fixed plant step, so the reply carries the
state at that instant and nothing runs between requests. It is single-threaded (the server calls
it from its event loop) and takes the time as an argument.
"""

from __future__ import annotations

import math
import operator
import random
import struct
from dataclasses import dataclass

import numpy as np
from brakebench.control.design import Design
from brakebench.device import registers as R
from brakebench.jit import compile_notice, stderr_say

from . import jitreply, sensors
from .amplifier import Amplifier
from .plant import Plant, PlantCommand, PlantConfig, PlantState
from .scene import Scene

MODES = ("realtime", "lockstep")
_ENC_NAMES = tuple(f"encoder{i}_counts" for i in R.BRAKES)
_CUR_NAMES = tuple(f"brake{i}_current_a" for i in R.BRAKES)
_CMD_NAMES = tuple(f"brake{i}_current_cmd_a" for i in R.BRAKES)
_INPUT_NAMES = (
    "status",
    "faults",
    "heartbeat_echo",
    "late_steps",
    "sample_counter",
    "plant_time_us",
    "force_x_n",
    "force_y_n",
    *_ENC_NAMES,
    *_CUR_NAMES,
)
LOCKSTEP_PERIOD_RANGE_US = (10, 1_000_000)
_DRAW = object()  # _input_values: draw the force sensor's noise
#: Realtime: largest plant step used to catch up a backlog beyond ``late_threshold_s``.
CATCHUP_STEP_S = 1e-3
#: the comms watchdog's allowed timeout: longer would let the brakes stay on for that long after
#: their master stopped (a foreign client could hold them for a minute)
WATCHDOG_RANGE_MS = (5, 1000)


class ModbusError(Exception):
    """A request the rig refuses; ``code`` is the Modbus exception code."""

    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code = code


ILLEGAL_FUNCTION, ILLEGAL_ADDRESS, ILLEGAL_VALUE, GATEWAY_TARGET = 1, 2, 3, 0x0B


class _InputImage:
    """Writes the input signals into the register images with one compiled codec call per
    input span (``brakebench.device.spancodec.SpanCodec``; the same words as ``encode_into``, which
    the test suite checks). Spans whose gaps hold registers of another block are left to
    ``encode_into``."""

    def __init__(self, regmap: R.RegisterMap, names: tuple[str, ...]):
        self.names = names
        self.spans = []
        self.ok = True
        covered: list[str] = []
        for sp in regmap.input_spans():
            for a in range(sp.address, sp.address + sp.count):
                o = regmap.owner(sp.unit_id, a)
                if o is not None and regmap[o].block != "input":
                    self.ok = False
            codec = regmap.span_codec(sp, "input")
            covered += codec.names
            if not set(codec.names) <= set(names):
                self.ok = False
                continue
            pick = operator.itemgetter(*(names.index(n) for n in codec.names))
            self.spans.append((sp.unit_id, sp.address, sp.address + sp.count, codec.encode, pick))
        self.ok = self.ok and sorted(covered) == sorted(names)

    def pack_into(self, images, values) -> None:
        for u, start, end, encode, pick in self.spans:
            images[u][start:end] = encode(pick(values))


INJECT_REGISTERS = {
    "reply_delay_s": "inject_reply_delay_ms",
    "drop_connections": "inject_drop_connections",
    "freeze_encoders": "inject_freeze_encoders",
    "amplifier_fault": "inject_amplifier_fault",
    "estop": "inject_estop",
    "freeze_sample": "inject_freeze_sample",
    "force_x_nonfinite": "inject_force_x_nonfinite",
    "force_y_nonfinite": "inject_force_y_nonfinite",
    "exception_code": "inject_exception_code",
    "exception_unit": "inject_exception_unit",
}
_NONFINITE_CODES = {"nan": 1, "inf": 2, "+inf": 2, "-inf": 3}


def injection_values(kw) -> dict[str, int]:
    """Fault-injection keywords -> {test-unit register name: value}. Raises ValueError."""
    vals: dict[str, int] = {}
    for key, v in kw.items():
        if key not in INJECT_REGISTERS:
            raise ValueError(
                f"inject: unknown fault {key!r}; allowed {', '.join(INJECT_REGISTERS)}")
        if key == "reply_delay_s":
            x = float(v)
            if not 0.0 <= x <= 65.535:
                raise ValueError(f"inject: reply_delay_s must be in [0, 65.535] s, got {v!r}")
            code = round(x * 1000)
        elif key == "freeze_encoders":
            code = v if isinstance(v, int) else sum(1 << (b - 1) for b in v)
            if not 0 <= code <= 0xF:
                raise ValueError(f"inject: freeze_encoders must be a mask 0..15 or brakes 1..4, "
                                 f"got {v!r}")
        elif key.endswith("_nonfinite"):
            if isinstance(v, str):
                if v.lower() not in _NONFINITE_CODES:
                    raise ValueError(f"inject: {key} must be one of nan, inf, -inf (or off), "
                                     f"got {v!r}")
                code = _NONFINITE_CODES[v.lower()]
            elif not v:
                code = 0
            elif isinstance(v, int) and v in R.NONFINITE_F32:
                code = v
            else:
                raise ValueError(f"inject: {key} must be nan, inf, -inf, 1..3 or off, got {v!r}")
        elif key == "exception_code":
            code = int(v)
            if not 0 <= code <= 255 or code != v:
                raise ValueError(f"inject: exception_code must be an integer 0..255 (0 = off), "
                                 f"got {v!r}")
        elif key == "exception_unit":
            code = int(v)
            if not 0 <= code <= 255 or code != v or code == R.TEST_UNIT_ID:
                raise ValueError(f"inject: exception_unit must be a unit id 1..255 other than "
                                 f"the test unit's {R.TEST_UNIT_ID} (0 = every unit), "
                                 f"got {v!r}")
        else:
            code = int(bool(v))
        vals[INJECT_REGISTERS[key]] = code
    return vals


@dataclass(frozen=True, slots=True)
class RigOptions:
    mode: str = "lockstep"
    plant_step_s: float | None = None  # None: 0.25 ms realtime, 1 ms lockstep
    lockstep_period_us: int = 1000
    watchdog_timeout_ms: int = 50
    lockstep_watchdog: bool = False  # lockstep: watchdog off unless asked (wall clock)
    #: realtime: a backlog (time since the last request) beyond this is caught up in coarser
    #: steps of up to CATCHUP_STEP_S, counted in ``late_steps``: a stalled client must not make
    #: the next reply wait for thousands of fine steps. Requests arrive every 1-10 ms.
    late_threshold_s: float = 0.05
    regmap: R.RegisterMap = R.DEFAULT_MAP
    #: serve the fault-injection unit over Modbus (off: it answers exception 0B, like an
    #: unknown unit; :meth:`EmulatedRig.inject` works either way)
    test_unit: bool = False

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode: must be one of {list(MODES)}, got {self.mode!r}")
        if self.plant_step_s is not None and not 1e-7 <= self.plant_step_s <= 0.01:
            raise ValueError(f"plant_step_s: must be in [1e-7, 0.01] s, got {self.plant_step_s!r}")
        lo, hi = LOCKSTEP_PERIOD_RANGE_US
        if not lo <= self.lockstep_period_us <= hi:
            raise ValueError(f"lockstep_period_us: must be in [{lo}, {hi}] us")
        lo, hi = WATCHDOG_RANGE_MS
        if not lo <= self.watchdog_timeout_ms <= hi:
            raise ValueError(f"watchdog_timeout_ms: must be in [{lo}, {hi}] ms")

    @property
    def step_s(self) -> float:
        if self.plant_step_s is not None:
            return self.plant_step_s
        return 2.5e-4 if self.mode == "realtime" else 1e-3


class EmulatedRig:
    def __init__(
        self,
        design: Design,
        scene: Scene | None = None,
        options: RigOptions | None = None,
        plant_config: PlantConfig | None = None,
        now_s: float = 0.0,
    ):
        scene = scene or Scene()
        self.options = options or RigOptions()
        self.regmap = self.options.regmap
        cfg = plant_config or PlantConfig(fidelity=scene.fidelity)
        self.plant = Plant(design, scene.hand, cfg)
        #: the compiled engine's arrays hold a newer state than ``_state`` (see ``state``)
        self._stale = False
        #: the compiled catch-up's sensor values are those of the present state
        self._sense_ok = False
        self.state = self.plant.initial_state()
        self.rng = random.Random(scene.seed)
        self.lockstep = self.options.mode == "lockstep"
        self.amp = Amplifier(
            design.limits.brake_current_max_a,
            self.options.watchdog_timeout_ms / 1000.0,
            watchdog=(not self.lockstep) or self.options.lockstep_watchdog,
        )
        self.lockstep_period_us = self.options.lockstep_period_us
        self.sample_counter = 0
        self.late_steps = 0
        #: plant steps run (both modes): a test reads it to check that no plant work happens
        #: between requests
        self.plant_steps = 0
        self.t0_wall_s = now_s
        self._observed = False  # realtime: no request yet (see advance_to)
        # register images, one list of words per unit, sized to the last signal's end
        self.image: dict[int, list[int]] = {
            u: [0] * max(s.end for s in self.regmap if s.unit_id == u) for u in self.regmap.unit_ids
        }
        self._writable = {
            (s.unit_id, a)
            for s in self.regmap
            if s.access is not R.Access.R and s.block != "session"  # the key: modbus_tcp's
            for a in range(s.address, s.end)
        }
        #: the test unit's id when it is off (``RigOptions.test_unit``), else None
        self._hidden_unit = None if self.options.test_unit else R.TEST_UNIT_ID
        self._cmd_addrs = {
            (s.unit_id, a) for s in self.regmap.block("command") for a in range(s.address, s.end)
        }
        self._test_addrs = {
            (s.unit_id, a) for s in self.regmap.block("test") for a in range(s.address, s.end)
        }
        self._config_names = [s.name for s in self.regmap.block("config")]
        self._config_addrs = {
            (s.unit_id, a) for s in self.regmap.block("config") for a in range(s.address, s.end)
        }
        self.reply_delay_s = 0.0
        self.drop_requested = False
        self.frozen_mask = 0
        self._frozen_counts: tuple[int, ...] | list[int] = (0, 0, 0, 0)
        self.freeze_sample = False
        self.force_nonfinite = (0, 0)  # codes of NONFINITE_F32 for Fx, Fy (0 = off)
        #: non-zero: every request to a unit other than the test unit gets this exception
        self.exception_code = 0
        #: non-zero: only requests to this unit get it (one device of the rig refusing)
        self.exception_unit = 0
        self._dirty = True
        self._sensed_kin = self._sensed_counts = self._sensed_torque = self._sensed_cur = None
        #: input values handed out by exchange_values and not yet in the image
        self._pending: list | None = None
        self._packer = _InputImage(self.regmap, _INPUT_NAMES)
        # The command block as one span (one FC23/FC16 per cycle writes exactly it).
        cmd = self.regmap.command_spans()
        self._cmd_fast = None
        if len(cmd) == 1:
            sp = cmd[0]
            codec = self.regmap.span_codec(sp, "command")
            addrs = {(sp.unit_id, a) for a in range(sp.address, sp.address + sp.count)}
            if (set(_CMD_NAMES) | {"command", "heartbeat"} <= set(codec.names)
                    and addrs <= self._writable and addrs.isdisjoint(self._config_addrs)
                    and addrs.isdisjoint(self._test_addrs)):
                self._cmd_fast = ((sp.unit_id, sp.address, sp.count), codec.decode,
                                  codec.index("command"), codec.index("heartbeat"),
                                  operator.itemgetter(*(codec.index(n) for n in _CMD_NAMES)))
        #: (unit, the FC23's bytes 1-9, its length) of the cycle's own FC23 -- write exactly
        #: the command block, read exactly the input image -- that :meth:`fc23_cycle` serves;
        #: None when the map does not lay them out as one span each
        self.fc23_lane: tuple[int, bytes, int] | None = None
        #: the compiled lane (:meth:`_lane_function`): the entry point from the command on
        #: (:meth:`_lane_compiled`), its arrays, the plant's config, counts per rev, and the
        #: whole lane's entry point and plant arrays (:meth:`_lane_whole`; None when
        #: ``advance_to`` may take its at-rest shortcut); None without numba, a compiled
        #: catch-up or a map the lane decodes
        self._lane_jit = None
        self._lane_lag = bool(self.plant.lag)
        if self._cmd_fast is not None and self._packer.ok and len(self._packer.spans) == 1:
            (cu, ca, cn) = self._cmd_fast[0]
            iu, start, end, _, _ = self._packer.spans[0]
            if iu == cu:
                self.fc23_lane = (cu, struct.pack(">HHHHB", start, end - start, ca, cn, 2 * cn),
                                  10 + 2 * cn)
                self._lane_words = struct.Struct(f">{cn}H")
                self._lane_reply = struct.Struct(f">BB{end - start}H")
                self._lane_head = bytes((23, 2 * (end - start)))
                cmd_sp = self.regmap.command_spans()[0]
                (in_sp,) = (sp for sp in self.regmap.input_spans()
                            if (sp.unit_id, sp.address, sp.address + sp.count) == (iu, start, end))
                self._lane_decode = self.regmap.span_codec(cmd_sp, "command").decode_bytes
                in_codec = self.regmap.span_codec(in_sp, "input")
                self._lane_encode = in_codec.encode_bytes
                self._lane_in_words = struct.Struct(f">{end - start}H")
                if jitreply.available() and self.plant.can_catch_up:
                    self._lane_jit = self._lane_function(in_codec, self.regmap.span_codec(
                        cmd_sp, "command"))
        self._write_values(
            {
                "map_version": R.MAP_VERSION,
                "lockstep_period_us": self.lockstep_period_us,
                "watchdog_timeout_ms": self.options.watchdog_timeout_ms,
                "encoder_counts_per_rev": design.limits.encoder_counts_per_rev,
            }
        )

    def _lane_function(self, in_codec, cmd_codec) -> tuple | None:
        """The compiled lane (:func:`.jitreply.exchange`, :func:`.jitreply.lane`) for these
        codecs: (the two entry points, their arrays, the plant's config, counts per rev), or
        None for a map it does not decode."""
        cmd = jitreply.command_layout(cmd_codec)
        if cmd is None:
            return None
        rows, scales, nbytes = jitreply.layout(in_codec, _INPUT_NAMES)
        cmax = np.array(self.amp.current_max_a, dtype=np.float64)
        #: sense, command tables, current limits, input tables, values, counts, reply, amp
        arrays = (self.plant.sense_array(), *cmd, cmax, rows, scales,
                  np.zeros(jitreply.N_VALUES), np.zeros(4, dtype=np.int64),
                  np.zeros(nbytes, dtype=np.uint8), np.zeros(jitreply.N_AMP))
        cpr = float(self.plant.design.limits.encoder_counts_per_rev)
        pdu = bytes(self.fc23_lane[2])
        args = (pdu, 10, arrays[1], arrays[2], 0.0, 0, 0, -1, False, 0.0, False, False, True,
                0.05, cmax, False, arrays[0], cpr, 0, 0, 0.0, 0.0, False, 0.0, 0.0, 0.0,
                *arrays[4:])
        with compile_notice("the reply", (jitreply.exchange,), 2, stderr_say("emulator")):
            jitreply.exchange(*args)  # compiles (or loads numba's cache) the overload once, here
        whole = None
        plant = self.plant
        if plant.hand is not None or plant.lag:  # advance_to never takes its at-rest shortcut
            keep = np.empty(jitreply.N_KEEP)
            largs = (*plant.catch_up_arrays(), keep, -math.inf, self.options.late_threshold_s,
                     self.options.step_s, CATCHUP_STEP_S, 0.0, bool(plant.lag), pdu, 10,
                     arrays[1], arrays[2], 0.0, 0, 0, 0.0, 0.0, 0.0, 0.0, -1, False, 0.0, False,
                     False, True, 0.05, cmax, False, cpr, 0, 0, 0.0, 0.0, False, 0.0, 0.0, 0.0,
                     *arrays[4:])
            with compile_notice("the reply lane", (jitreply.lane,), 2, stderr_say("emulator")):
                jitreply.lane(*largs)  # compiled here too (a wall of -inf: no plant step)
            whole = (jitreply.entry_point(jitreply.lane, largs), largs[:8])
        return (jitreply.entry_point(jitreply.exchange, args), arrays, self.plant.config, cpr,
                whole)

    @property
    def state(self) -> PlantState:
        """The plant's state now. After a compiled catch-up (``advance_to``) it is built from
        the compiled engine's arrays when first asked for, not on every request."""
        if self._stale:
            self._state = self.plant.state_from_out(self._state)
            self._stale = False
        return self._state

    @state.setter
    def state(self, s: PlantState) -> None:
        self._state = s
        self._stale = False
        self._sense_ok = False

    # -- register image ---------------------------------------------------------------------
    def _write_values(self, values) -> None:
        self.regmap.encode_into(self.image, values)

    def _value(self, name: str):
        return self.regmap.read_value(name, self.image[self.regmap[name].unit_id])

    def _input_values(self, noise=_DRAW) -> list:
        """The input signals of the present state (``_INPUT_NAMES`` order), as the image
        holds them before encoding (encoder counts wrapped, currents capped). ``noise``: the
        force sensor's noise, already drawn for this reading (:func:`.sensors.force_noise`)."""
        if self._sense_ok:  # what the compiled catch-up read off its arrays
            b0, b1, b2, b3, hfx, hfy, i0, i1, i2, i3, t_s = self.plant.sensed()
            cpr = self.plant.design.limits.encoder_counts_per_rev
            counts = sensors.counts_of(cpr, b0, b1, b2, b3)
            if noise is _DRAW:
                fx, fy = sensors.force_of(self.plant.config, hfx, hfy, self.rng)
            else:
                fx, fy = sensors.force_with(self.plant.config, hfx, hfy, noise)
            cur = (i0, i1, i2, i3)
            self._sensed_kin = self._sensed_torque = None
        else:
            st = self.state
            t_s = st.t_s
            if st.kin is not self._sensed_kin:  # the encoders only change with the pose
                self._sensed_kin = st.kin
                self._sensed_counts = sensors.encoder_counts(self.plant, st)
            counts = self._sensed_counts
            if noise is _DRAW:
                fx, fy = sensors.force_reading(self.plant, st, self.rng)
            else:
                fx, fy = sensors.force_with(self.plant.config, *st.hand_force_n, noise)
            if st.torque_nm != self._sensed_torque:
                self._sensed_torque = st.torque_nm
                self._sensed_cur = sensors.brake_currents_a(self.plant, st)
            cur = self._sensed_cur
        mask = self.frozen_mask
        if mask:
            counts = list(counts)
            for i in range(4):
                if mask >> i & 1:
                    counts[i] = self._frozen_counts[i]
        self._frozen_counts = counts
        c0, c1, c2, c3 = counts
        return [
            self.amp.status_int(self.lockstep),
            self.amp._faults,
            self.amp.last_heartbeat or 0,
            self.late_steps % 2**32,
            self.sample_counter % 2**32,
            round(t_s * 1e6) % 2**32,
            fx if math.isfinite(fx) else 0.0,
            fy if math.isfinite(fy) else 0.0,
            ((c0 + 2**31) % 2**32) - 2**31, ((c1 + 2**31) % 2**32) - 2**31,
            ((c2 + 2**31) % 2**32) - 2**31, ((c3 + 2**31) % 2**32) - 2**31,
            min(cur[0], 65.535), min(cur[1], 65.535), min(cur[2], 65.535), min(cur[3], 65.535),
        ]

    def _pack_inputs(self, vals) -> None:
        self._pending = None
        if vals.__class__ is bytes:  # a reply of _lane_compiled: its words are the image's
            iu, start, end, _, _ = self._packer.spans[0]
            self.image[iu][start:end] = self._lane_in_words.unpack_from(vals, 2)
            return
        if self._packer.ok:
            self._packer.pack_into(self.image, vals)
        else:
            self._write_values(dict(zip(_INPUT_NAMES, vals, strict=True)))

    def _refresh_inputs(self) -> None:
        if self.freeze_sample:
            # injected: the image stops refreshing (an encoder card / ADC that hangs); the
            # plant and the amplifier go on, the client sees the same sample again and again
            if self._pending is not None:  # the last sample handed out without the image
                self._pack_inputs(self._pending)
            self._dirty = False
            return
        self._pack_inputs(self._input_values())
        if self.force_nonfinite != (0, 0):
            for name, code in zip(("force_x_n", "force_y_n"), self.force_nonfinite, strict=True):
                if code:
                    sig = self.regmap[name]
                    self.image[sig.unit_id][sig.address : sig.end] = R.float32_words_unchecked(
                        sig, R.NONFINITE_F32[code])
        self._dirty = False

    @property
    def injecting(self) -> bool:
        """A fault injection that changes what a request does or reads is active."""
        return bool(self.exception_code or self.freeze_sample or self.frozen_mask
                    or self.force_nonfinite != (0, 0) or self.reply_delay_s
                    or self.drop_requested)

    def exchange_values(self, words, bits: int, heartbeat: int, current_a, now_s: float
                        ) -> list | None:
        """An FC23 on the command block (``_cmd_fast``) with its values already decoded
        (``bits``, ``heartbeat``, ``current_a``: what decoding ``words`` gives): the same
        steps as :func:`brakebench.emulator.modbus_tcp.handle_pdu` (request, write, lockstep
        period, read), returning the input values of the reply before encoding instead of
        the words. The image gets them only when a register read needs them (``_pending``).
        None: an injection started during the period; read the reply's words
        (:meth:`read`)."""
        self.on_request(now_s)
        (unit, address, n) = self._cmd_fast[0]
        self.image[unit][address : address + n] = words
        res = self.amp.command(bits, heartbeat, current_a, now_s)
        if res.valid and self.lockstep:
            self._step_period()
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
        if (lj is not None and lj[4] is not None and self._observed and not self.lockstep
                and (self._stale or self.plant.holds(self._state))):
            return self._lane_whole(pdu, now_s)
        return self._fc23_python(pdu, now_s, _DRAW)

    def _fc23_python(self, pdu: bytes, now_s: float, noise) -> bytes:
        """:meth:`fc23_cycle` call by call (``noise``: the force sensor's, already drawn, or
        ``_DRAW``)."""
        self.on_request(now_s)
        (unit, address, n), _, i_cmd, i_hb, pick = self._cmd_fast
        self.image[unit][address : address + n] = self._lane_words.unpack_from(pdu, 10)
        iu, start, end, _, pk = self._packer.spans[0]
        if (self._sense_ok and self._lane_jit is not None and not self.lockstep
                and noise is _DRAW):
            return self._lane_compiled(pdu, now_s, pk)
        v = self._lane_decode(pdu, 10)
        if self.amp.command(v[i_cmd], v[i_hb], pick(v), now_s).valid and self.lockstep:
            self._step_period()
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
        command, the amplifier and the reply in one call (:func:`.jitreply.exchange`); the
        reply from Python, with the same noise, for a value that call does not encode."""
        fn, a, cfg, cpr, _ = self._lane_jit
        amp = self.amp
        noise = sensors.force_noise(cfg, self.rng)
        gx, gy = (0.0, 0.0) if noise is None else noise
        hb = amp.last_heartbeat
        code = fn(pdu, 10, a[1], a[2], now_s, amp._faults, amp.bits, -1 if hb is None else hb,
                  amp.armed, amp.last_valid_s, amp.estop_input, amp.amplifier_fault_input,
                  amp.watchdog_enabled, amp.watchdog_timeout_s, a[3], self.lockstep, a[0], cpr,
                  self.late_steps % 4294967296, self.sample_counter % 4294967296,
                  cfg.force_bias_n[0], cfg.force_bias_n[1], noise is not None, gx, gy,
                  cfg.force_resolution_n, a[4], a[5], a[6], a[7], a[8], a[9])
        return self._lane_done(code, a, noise, pk)

    def _lane_done(self, code: int, a: tuple, noise, pk) -> bytes:
        """The amplifier's state from the compiled lane's array, and its reply (``code`` 0)
        or the Python reply from the same noise (1)."""
        f, bits, c0, c1, c2, c3, hb, armed, last_valid = a[9].tolist()
        amp = self.amp
        amp._faults, amp.bits, amp.current_cmd_a = int(f), int(bits), (c0, c1, c2, c3)
        amp.last_heartbeat, amp.armed, amp.last_valid_s = int(hb), armed != 0.0, last_valid
        self._dirty = False
        self._sensed_kin = self._sensed_torque = None
        if code:
            vals = self._pending = self._input_values(noise)
            return self._lane_head + self._lane_encode(pk(vals))
        self._frozen_counts = a[7].tolist()
        reply = self._pending = self._lane_head + a[8].tobytes()
        return reply

    def _lane_whole(self, pdu: bytes, now_s: float) -> bytes:
        """:meth:`fc23_cycle` in realtime with the compiled catch-up, in one call
        (:func:`.jitreply.lane`): the catch-up, the command, the amplifier and the reply. A
        request that call leaves alone (a failed step; a watchdog trip that changes the
        torque outside a step) is served in Python from the start, with the noise drawn."""
        fn, a, cfg, cpr, (lane, arr) = self._lane_jit
        amp = self.amp
        plant = self.plant
        noise = sensors.force_noise(cfg, self.rng)
        gx, gy = (0.0, 0.0) if noise is None else noise
        hb = amp.last_heartbeat
        c0, c1, c2, c3 = amp.current_cmd_a
        t0 = self.t0_wall_s
        opts = self.options
        code = lane(arr[0], arr[1], arr[2], arr[3], arr[4], arr[5], arr[6], arr[7], now_s - t0,
                    opts.late_threshold_s, opts.step_s, CATCHUP_STEP_S, t0, self._lane_lag, pdu,
                    10, a[1], a[2], now_s, amp._faults, amp.bits, c0, c1, c2, c3,
                    -1 if hb is None else hb, amp.armed, amp.last_valid_s, amp.estop_input,
                    amp.amplifier_fault_input, amp.watchdog_enabled, amp.watchdog_timeout_s,
                    a[3], False, cpr, self.late_steps % 4294967296,
                    self.sample_counter % 4294967296, cfg.force_bias_n[0], cfg.force_bias_n[1],
                    noise is not None, gx, gy, cfg.force_resolution_n, a[4], a[5], a[6], a[7],
                    a[8], a[9])
        if code >= 2:
            return self._fc23_python(pdu, now_s, noise)
        res = arr[6]
        k = int(res[0])
        if k:
            self._stale = True
            plant.forget_returned()
            self.sample_counter += k
            self.late_steps += int(res[1])
            self.plant_steps += k
        self._sense_ok = True
        (unit, address, n) = self._cmd_fast[0]
        self.image[unit][address : address + n] = self._lane_words.unpack_from(pdu, 10)
        return self._lane_done(code, a, noise, self._packer.spans[0][4])

    # -- Modbus-facing API -------------------------------------------------------------------
    def read(self, unit: int, address: int, count: int, now_s: float) -> list[int]:
        img = self.image.get(unit)
        if img is None or unit == self._hidden_unit:
            raise ModbusError(GATEWAY_TARGET, f"no unit {unit}")
        if address + count > len(img):
            raise ModbusError(ILLEGAL_ADDRESS, f"unit {unit}: {address}+{count} past {len(img)}")
        # The server has run on_request(now_s) first: in realtime the plant is at now_s (to
        # within one plant step). Watchdog first, so a trip is in this reply.
        self.amp.tick(now_s)
        if self._dirty:
            self._refresh_inputs()
        elif self._pending is not None:
            self._pack_inputs(self._pending)
        return img[address : address + count]

    def write(self, unit: int, address: int, words, now_s: float) -> None:
        img = self.image.get(unit)
        if img is None or unit == self._hidden_unit:
            raise ModbusError(GATEWAY_TARGET, f"no unit {unit}")
        n = len(words)
        fast = self._cmd_fast
        if fast is not None and fast[0] == (unit, address, n):
            # the whole command block, nothing else: writable, no config, no injection
            img[address : address + n] = words
            self._command_block(words, now_s)
            self._dirty = True
            return
        if address + n > len(img) or any(
            (unit, a) not in self._writable for a in range(address, address + n)
        ):
            raise ModbusError(ILLEGAL_ADDRESS, f"unit {unit}: {address}+{n} not writable")
        touched = {(unit, a) for a in range(address, address + n)}
        old = img[address : address + n]
        img[address : address + n] = words
        if not touched.isdisjoint(self._config_addrs):  # the config only changes here
            try:
                self._check_config()
            except ModbusError:
                img[address : address + n] = old
                raise
        if touched & self._test_addrs:
            self._apply_injection()
        if touched & self._cmd_addrs:
            self._command(now_s)
        self._dirty = True

    def _check_config(self) -> None:
        period = self._value("lockstep_period_us")
        lo, hi = LOCKSTEP_PERIOD_RANGE_US
        if not lo <= period <= hi:
            raise ModbusError(ILLEGAL_VALUE, f"lockstep_period_us must be in [{lo}, {hi}]")
        wd = self._value("watchdog_timeout_ms")
        lo, hi = WATCHDOG_RANGE_MS
        if not lo <= wd <= hi:
            raise ModbusError(ILLEGAL_VALUE, f"watchdog_timeout_ms must be in [{lo}, {hi}]")
        self.lockstep_period_us = int(period)
        self.amp.watchdog_timeout_s = wd / 1000.0

    def _command(self, now_s: float) -> None:
        fast = self._cmd_fast
        if fast is not None:
            (unit, address, n) = fast[0]
            self._command_block(self.image[unit][address : address + n], now_s)
            return
        cur = tuple(self._value(n) for n in _CMD_NAMES)
        res = self.amp.command(self._value("command"), self._value("heartbeat"), cur, now_s)
        if res.valid and self.lockstep:
            self._step_period()

    def _command_block(self, words, now_s: float) -> None:
        _, decode, i_cmd, i_hb, pick = self._cmd_fast
        v = decode(words)
        res = self.amp.command(v[i_cmd], v[i_hb], pick(v), now_s)
        if res.valid and self.lockstep:
            self._step_period()

    def _apply_injection(self) -> None:
        self.reply_delay_s = self._value("inject_reply_delay_ms") / 1000.0
        if self._value("inject_drop_connections"):
            self.drop_requested = True
            self._write_values({"inject_drop_connections": 0})
        self.frozen_mask = self._value("inject_freeze_encoders") & 0xF
        self.amp.amplifier_fault_input = bool(self._value("inject_amplifier_fault"))
        self.amp.estop_input = bool(self._value("inject_estop"))
        if "inject_freeze_sample" in self.regmap:
            self.freeze_sample = bool(self._value("inject_freeze_sample"))
            self.force_nonfinite = tuple(
                c if c in R.NONFINITE_F32 else 0
                for c in (self._value("inject_force_x_nonfinite"),
                          self._value("inject_force_y_nonfinite")))
        if "inject_exception_code" in self.regmap:
            self.exception_code = self._value("inject_exception_code") & 0xFF
        if "inject_exception_unit" in self.regmap:
            self.exception_unit = self._value("inject_exception_unit") & 0xFF

    def inject(self, **kw) -> None:
        """Python-side fault injection; same effect as writing the test-unit registers.

        Keys: reply_delay_s, drop_connections (bool), freeze_encoders (mask or iterable of
        brake numbers 1..4), amplifier_fault (bool), estop (bool), freeze_sample (bool: the
        input image stops refreshing), force_x_nonfinite / force_y_nonfinite ("nan", "inf",
        "-inf", or a false value for off; also the register codes 0..3), exception_code
        (0..255: every request to the process units is answered with that Modbus exception and
        not executed; 0 = off), exception_unit (a unit id: only that unit answers the exception;
        0 = every unit).
        """
        vals = injection_values(kw)
        self._write_values(vals)
        self._apply_injection()
        self._dirty = True

    # -- time ---------------------------------------------------------------------------------
    def on_request(self, now_s: float) -> None:
        """Before a request is served: realtime integrates the plant up to ``now_s``; both modes
        update the watchdog and the fault inputs."""
        if self.lockstep:
            self.amp.tick(now_s)
        else:
            self.advance_to(now_s)

    def tick(self, now_s: float) -> None:
        """Watchdog and fault inputs; in realtime also advance the plant to ``now_s``."""
        self.on_request(now_s)

    def _plant_step(self, dt: float) -> None:
        self.state = self.plant.step(self.state, PlantCommand(self.amp.output_a), dt)

    def _tick_released(self, now_s: float) -> None:
        """The watchdog and fault inputs at ``now_s``; a trip that releases the brakes after the
        last step shows at once in the brake torque (and so the measured currents) when the
        plant models no brake lag, as it would in the next step."""
        amp = self.amp
        before = amp.output_a
        amp.tick(now_s)
        out = amp.output_a
        if out != before and not self.plant.lag:
            self.state = self.state._replace(torque_nm=self.plant.torque_capacity(out))
            self._dirty = True

    def _realtime_step(self, dt: float) -> None:
        cmd = PlantCommand(self.amp.output_a)
        self.state = self.plant.rest_step(self.state, cmd, dt) or self.plant.step(
            self.state, cmd, dt)

    def _resting_without_hand(self) -> bool:
        """A plant with no hand at rest: ``advance_to``'s at-rest shortcut applies."""
        if self.plant.hand is not None or self.plant.lag:
            return False
        v = self.state.v
        return v[0] == 0.0 and v[1] == 0.0

    def _catch_up_compiled(self, t0: float, wall: float, trip_at: float, dt: float,
                           late_after: float) -> tuple[int, float, bool]:
        """``advance_to``'s loop as compiled calls (:meth:`Plant.catch_up`): the same steps,
        step sizes, watchdog trip and counters. Returns (steps run, the trip time left, done);
        not done: a step failed, the Python loop goes on from the state reached."""
        plant, amp = self.plant, self.amp
        consistent = self._stale or plant.holds(self._state)
        if not consistent:
            plant.load(self._state)
        ran = 0
        while True:
            res = plant.catch_up(amp.output_a, wall, trip_at, late_after, dt, CATCHUP_STEP_S)
            if res[3] != 0.0:
                self._sense_ok = False
                return ran, trip_at, False
            k = int(res[0])
            if k:
                self._stale = consistent = True
                ran += k
                self.sample_counter += k
                self.late_steps += int(res[1])
            if res[2] == 0.0:
                self._sense_ok = consistent
                return ran, trip_at, True
            amp.tick(t0 + plant.sensed()[10])  # at the step's start, as the Python loop
            trip_at = math.inf

    def _step_period(self) -> None:
        period = self.lockstep_period_us * 1e-6
        n = max(1, math.ceil(period / self.options.step_s - 1e-9))
        dt = period / n
        if n > 1 and self.plant.engine == "compiled":
            # the compiled engine runs the n steps of one command in one call (Plant.advance)
            self.state = self.plant.advance(self.state, PlantCommand(self.amp.output_a), dt, n)
        else:
            for _ in range(n):
                self._plant_step(dt)
        self.plant_steps += n
        self.sample_counter += 1
        self._dirty = True

    def advance_to(self, now_s: float, max_steps: int | None = None) -> int:
        """Realtime: advance plant time toward wall time ``now_s`` (at most ``max_steps`` steps),
        then update the watchdog and fault inputs at ``now_s``.

        In steps of ``step_s``. The amplifier's output only changes on commands (which arrive
        with requests, after this catch-up) and when the watchdog trips: a trip that falls
        inside the interval is applied at the first step that starts after it, so the steps
        after it run with the brakes released, as if a clock had ticked the watchdog. A
        backlog beyond ``late_threshold_s`` (a client that stalled or stopped) is caught up in
        coarser steps of up to ``CATCHUP_STEP_S`` -- the implicit integrator is stable at any
        step -- counted in ``late_steps``.
        """
        dt = self.options.step_s
        if not self._observed:
            # the plant's time starts with its first request: the seconds between building the
            # rig and the first client (process start, the client's connect) are not a backlog
            self._observed = True
            self.t0_wall_s = now_s - self.state.t_s
        t0 = self.t0_wall_s
        wall = now_s - t0
        late_after = self.options.late_threshold_s
        amp = self.amp
        trip_at = amp.watchdog_due_s() - t0
        ran = 0
        plant = self.plant
        if plant.can_catch_up and max_steps is None and not self._resting_without_hand():
            ran, trip_at, done = self._catch_up_compiled(t0, wall, trip_at, dt, late_after)
            if done:
                self._tick_released(now_s)
                if ran:
                    self._dirty = True
                    self.plant_steps += ran
                return ran
        s = self.state
        if (plant.hand is None and not plant.lag and s.v[0] == 0.0 and s.v[1] == 0.0
                and trip_at > wall and wall - s.t_s <= late_after and max_steps is None):
            # at rest with nothing pushing (see Plant.rest_step) and a constant amplifier
            # output: every step only advances time; the same additions, one new state
            t, n = s.t_s, 0
            while t + dt <= wall + 1e-9:
                t += dt
                n += 1
            if n:
                self.state = PlantState(t, s.q, (0.0, 0.0), s.assembly, s.kin,
                                        plant.torque_capacity(amp.output_a), (0.0, 0.0),
                                        (0.0, 0.0, 0.0, 0.0), s.limit_hits, s.steps + n, s.bend,
                                        s.m)
                self.sample_counter += n
                self.plant_steps += n
                self._dirty = True
            self._tick_released(now_s)
            return n
        batch = plant.engine == "compiled"
        while self.state.t_s + dt <= wall + 1e-9 and (max_steps is None or ran < max_steps):
            t = self.state.t_s
            if t > trip_at:
                amp.tick(t0 + t)
                trip_at = math.inf
            behind = wall - t
            if batch and behind <= late_after:
                # the fine steps up to the wall, the watchdog trip or max_steps in one call: the
                # same steps, start times and command as one at a time
                k, tt = 1, t + dt
                while (tt + dt <= wall + 1e-9 and tt <= trip_at
                       and (max_steps is None or ran + k < max_steps)):
                    tt += dt
                    k += 1
                self.state = plant.advance(self.state, PlantCommand(amp.output_a), dt, k)
                self.sample_counter += k
                ran += k
                continue
            h = dt if behind <= late_after else min(max(dt, behind - late_after), CATCHUP_STEP_S)
            self._realtime_step(h)
            if wall - self.state.t_s > late_after:
                self.late_steps += 1
            self.sample_counter += 1
            ran += 1
        self._tick_released(now_s)
        if ran:
            self._dirty = True
            self.plant_steps += ran
        return ran
