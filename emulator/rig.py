"""The emulated rig behind the registers: plant + amplifier + sensors + fault injection.

:class:`EmulatedRig` answers register reads and writes (addresses and encodings only from
:mod:`brakebench.device.registers`, the words in a :class:`~.image.RegisterImage`) and
advances the plant (:class:`~.clock.Clock`): in ``lockstep`` by one control period per valid
command, in ``realtime`` on demand, each request first integrating the plant up to its arrival
time. Its parts: the plant's time (:mod:`.clock`), the input image (:mod:`.inputs`), fault
injection (:mod:`.injection`) and the cycle's FC23 in fewer calls (:mod:`.lane`). It is
single-threaded (the server calls it from its event loop) and takes the time as an argument.
"""

from __future__ import annotations

import random
from dataclasses import dataclass

from brakebench.control.design import Design
from brakebench.control.model.enums import EMULATOR_MODES as MODES
from brakebench.control.model.limits import (  # the ranges: re-exported (profilerig, build)
    LOCKSTEP_PERIOD_RANGE_US,
    WATCHDOG_RANGE_MS,
    default_plant_step_s,
    plant_step_s,
)
from brakebench.device import registers as R

from .amplifier import Amplifier
from .clock import CATCHUP_STEP_S, Clock
from .errors import (  # noqa: F401 - the codes: re-exported for the rig's callers
    GATEWAY_TARGET,
    ILLEGAL_ADDRESS,
    ILLEGAL_FUNCTION,
    ILLEGAL_VALUE,
    ModbusError,
)
from .image import RegisterImage
from .injection import INJECT_REGISTERS, Injection, injection_values  # noqa: F401 - re-exported
from .inputs import INPUT_NAMES, Inputs
from .lane import Fc23Paths
from .plant import Plant, PlantConfig
from .scene import Scene

__all__ = ["CATCHUP_STEP_S", "INPUT_NAMES", "EmulatedRig", "ModbusError", "RigOptions",
           "injection_values"]

_CMD_NAMES = tuple(f"brake{i}_current_cmd_a" for i in R.BRAKES)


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
        plant_step_s(self.plant_step_s, self.mode)  # in range, or None (the mode's default)
        lo, hi = LOCKSTEP_PERIOD_RANGE_US
        if not lo <= self.lockstep_period_us <= hi:
            raise ValueError(f"lockstep_period_us: must be in [{lo}, {hi}] us")
        lo, hi = WATCHDOG_RANGE_MS
        if not lo <= self.watchdog_timeout_ms <= hi:
            raise ValueError(f"watchdog_timeout_ms: must be in [{lo}, {hi}] ms")

    @property
    def step_s(self) -> float:
        step = self.plant_step_s
        return step if step is not None else default_plant_step_s(self.mode)


class EmulatedRig(Clock, Inputs, Injection, Fc23Paths):
    """``amp``: the amplifier model that drives the plant (one :class:`~.amplifier.Amplifier`
    for the four brakes, its watchdog as the options say; see :meth:`drive_with`)."""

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
        self.rng = random.Random(scene.seed)
        self.lockstep = self.options.mode == "lockstep"
        self.amp = Amplifier(
            design.limits.brake_current_max_a,
            self.options.watchdog_timeout_ms / 1000.0,
            watchdog=(not self.lockstep) or self.options.lockstep_watchdog,
        )
        self.lockstep_period_us = self.options.lockstep_period_us
        self._init_clock(now_s)
        self.registers = RegisterImage(self.regmap, INPUT_NAMES, self.options.test_unit,
                                       _CMD_NAMES)
        #: the words of every unit (``registers.words``)
        self.image = self.registers.words
        self._init_injection()
        self._init_inputs()
        self._init_fc23()
        self.registers.write_values({
            "map_version": R.MAP_VERSION,
            "lockstep_period_us": self.lockstep_period_us,
            "watchdog_timeout_ms": self.options.watchdog_timeout_ms,
            "encoder_counts_per_rev": design.limits.encoder_counts_per_rev,
        })

    def drive_with(self, amp) -> None:
        """Drive the plant by the amplifier model ``amp`` instead (the interface of
        :class:`~.amplifier.Amplifier` the clock and the inputs use: ``output_a``, ``tick``,
        ``watchdog_due_s``, ``watchdog_timeout_s``, ``report`` (status word, faults,
        heartbeat echo) and the fault inputs), e.g. one amplifier per brake. On a
        map without the cycle's FC23 lane (the lane runs :class:`~.amplifier.Amplifier`'s
        kernels)."""
        if self.fc23_lane is not None:
            raise ValueError("drive_with: the map has the FC23 lane, which runs the native "
                             "amplifier")
        self.amp = amp
        self._dirty = True

    @property
    def _cmd_fast(self):
        """The command block as one span (:attr:`.image.RegisterImage.command_span`)."""
        return self.registers.command_span

    @property
    def _packer(self):
        return self.registers.packer

    def _value(self, name: str):
        return self.registers.value(name)

    # -- Modbus-facing API -------------------------------------------------------------------
    def read(self, unit: int, address: int, count: int, now_s: float) -> list[int]:
        img = self.registers.check_read(unit, address, count)
        # The server has run on_request(now_s) first: in realtime the plant is at now_s (to
        # within one plant step). Watchdog first, so a trip is in this reply.
        self.amp.tick(now_s)
        if self._dirty:
            self._refresh_inputs()
        elif self._pending is not None:
            self._pack_inputs(self._pending)
        return img[address : address + count]

    def write(self, unit: int, address: int, words, now_s: float) -> None:
        regs = self.registers
        n = len(words)
        fast = regs.command_span
        if fast is not None and fast[0] == (unit, address, n):
            # the whole command block, nothing else: writable, no config, no injection
            self.image[unit][address : address + n] = words
            self._command_block(words, now_s)
            self._dirty = True
            return
        img = regs.check_write(unit, address, n)
        touched = {(unit, a) for a in range(address, address + n)}
        old = img[address : address + n]
        img[address : address + n] = words
        if not touched.isdisjoint(regs.config):  # the config only changes here
            try:
                self._check_config()
            except ModbusError:
                img[address : address + n] = old
                raise
        if touched & regs.test:
            self.apply_injection()
        if touched & regs.command:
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
        fast = self.registers.command_span
        if fast is not None:
            (unit, address, n) = fast[0]
            self._command_block(self.image[unit][address : address + n], now_s)
            return
        cur = tuple(self._value(n) for n in _CMD_NAMES)
        res = self.amp.command(self._value("command"), self._value("heartbeat"), cur, now_s)
        if res.valid and self.lockstep:
            self.step_period()

    def _command_block(self, words, now_s: float) -> None:
        _, decode, i_cmd, i_hb, pick = self.registers.command_span
        v = decode(words)
        res = self.amp.command(v[i_cmd], v[i_hb], pick(v), now_s)
        if res.valid and self.lockstep:
            self.step_period()
