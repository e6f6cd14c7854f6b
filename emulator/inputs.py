"""The rig's input image: what its sensors read of the plant, as register values.

:class:`Inputs` is the part of :class:`~brakebench.emulator.rig.EmulatedRig` (mixed in) that
builds the input values (the sensor model, :mod:`brakebench.emulator.kernels.sensors`, run
interpreted) and puts them in the register image when a read needs them. The force sensor's
noise is drawn here, from the rig's ``random.Random`` (x first), so that the plant step stays
pure and a seed reproduces a run bit for bit (:func:`.sensors.force_noise`).
"""

from __future__ import annotations

from brakebench.jit import interpreted

from .sensors import brake_angles_rad, brake_currents_a, force_noise

_s = interpreted("brakebench.emulator.kernels.sensors")
_reading = _s.reading
#: the input signals, in the order of the values (:func:`.kernels.sensors.reading`)
INPUT_NAMES = _s.INPUT_NAMES
_DRAW = object()  # _input_values: draw the force sensor's noise


class Inputs:
    def _init_inputs(self) -> None:
        self._sensed_kin = self._sensed_angles = self._sensed_torque = self._sensed_cur = None
        #: input values handed out (a reply's) and not yet in the image
        self._pending: tuple | bytes | None = None
        self._frozen_counts: tuple[int, ...] = (0, 0, 0, 0)
        cfg = self.plant.config
        #: the sensors' constants as the sensor kernel takes them
        self._sensor = (self.plant.design.limits.encoder_counts_per_rev, cfg.force_bias_n[0],
                        cfg.force_bias_n[1], cfg.force_resolution_n)

    def _input_values(self, noise=_DRAW) -> tuple:
        """The input signals of the present state (:data:`INPUT_NAMES` order), as the image
        holds them before encoding (encoder counts wrapped, currents capped). ``noise``: the
        force sensor's noise, already drawn for this reading (:func:`force_noise`)."""
        plant = self.plant
        if self._sense_ok:  # what the compiled catch-up read off its arrays
            b0, b1, b2, b3, hfx, hfy, i0, i1, i2, i3, t_s = plant.sensed()
            b, cur = (b0, b1, b2, b3), (i0, i1, i2, i3)
            self._sensed_kin = self._sensed_torque = None
        else:
            st = self.state
            t_s = st.t_s
            if st.kin is not self._sensed_kin:  # the encoders only change with the pose
                self._sensed_kin = st.kin
                self._sensed_angles = brake_angles_rad(plant, st)
            b = self._sensed_angles
            hfx, hfy = st.hand_force_n
            if st.torque_nm != self._sensed_torque:
                self._sensed_torque = st.torque_nm
                self._sensed_cur = brake_currents_a(plant, st)
            cur = self._sensed_cur
        if noise is _DRAW:
            noise = force_noise(plant.config, self.rng)
        gx, gy = (0.0, 0.0) if noise is None else noise
        status, faults, echo = self.amp.report(self.lockstep)
        _, vals, self._frozen_counts = _reading(
            status, faults, echo, self.late_steps, self.sample_counter, t_s, hfx, hfy, b, cur,
            self._sensor, noise is not None, gx, gy, self.frozen_mask, self._frozen_counts)
        return vals

    def sample(self, last: tuple | None = None) -> tuple:
        """The input values now, or ``last`` when nothing changed since it was taken or the
        sample is frozen (injected)."""
        if last is None or (self._dirty and not self.freeze_sample):
            last = self._input_values()
            self._dirty = False
        return last

    def _pack_inputs(self, vals) -> None:
        self._pending = None
        if vals.__class__ is bytes:  # a compiled reply: its words are the image's
            iu, start, end, _, _ = self.registers.packer.spans[0]
            self.image[iu][start:end] = self._lane_in_words.unpack_from(vals, 2)
            return
        packer = self.registers.packer
        if packer.ok:
            packer.pack_into(self.image, vals)
        else:
            self.registers.pack_inputs(INPUT_NAMES, vals)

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
                    self.registers.put_nonfinite(name, code)
        self._dirty = False
