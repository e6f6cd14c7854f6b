"""Fault injection: the test unit's registers and what they make the rig do.

:func:`injection_values` turns the keywords of :meth:`Injection.inject` into the test unit's
register values (a process that injects over Modbus writes those). :class:`Injection` is the
rig's part that holds the injected state (the fault inputs go to the amplifier); the rig
(:mod:`.rig`) mixes it in and reads it where a request is served.
"""

from __future__ import annotations

from brakebench.device import registers as R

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


class Injection:
    """The injected faults of a rig (mixed into :class:`~brakebench.emulator.rig.EmulatedRig`,
    which has ``registers`` and ``amp``): set by writes to the test unit (``apply_injection``)
    or by :meth:`inject`."""

    def _init_injection(self) -> None:
        self.reply_delay_s = 0.0
        self.drop_requested = False
        self.frozen_mask = 0
        self.freeze_sample = False
        self.force_nonfinite = (0, 0)  # codes of NONFINITE_F32 for Fx, Fy (0 = off)
        #: non-zero: every request to a unit other than the test unit gets this exception
        self.exception_code = 0
        #: non-zero: only requests to this unit get it (one device of the rig refusing)
        self.exception_unit = 0

    def apply_injection(self) -> None:
        """The injected state from the test unit's registers."""
        regs = self.registers
        value = regs.value
        self.reply_delay_s = value("inject_reply_delay_ms") / 1000.0
        if value("inject_drop_connections"):
            self.drop_requested = True
            regs.write_values({"inject_drop_connections": 0})
        self.frozen_mask = value("inject_freeze_encoders") & 0xF
        self.amp.amplifier_fault_input = bool(value("inject_amplifier_fault"))
        self.amp.estop_input = bool(value("inject_estop"))
        m = regs.regmap
        if "inject_freeze_sample" in m:
            self.freeze_sample = bool(value("inject_freeze_sample"))
            self.force_nonfinite = tuple(
                c if c in R.NONFINITE_F32 else 0
                for c in (value("inject_force_x_nonfinite"), value("inject_force_y_nonfinite")))
        if "inject_exception_code" in m:
            self.exception_code = value("inject_exception_code") & 0xFF
        if "inject_exception_unit" in m:
            self.exception_unit = value("inject_exception_unit") & 0xFF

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
        self.registers.write_values(injection_values(kw))
        self.apply_injection()
        self._dirty = True

    @property
    def injecting(self) -> bool:
        """A fault injection that changes what a request does or reads is active."""
        return bool(self.exception_code or self.freeze_sample or self.frozen_mask
                    or self.force_nonfinite != (0, 0) or self.reply_delay_s
                    or self.drop_requested)
