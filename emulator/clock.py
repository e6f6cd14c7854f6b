"""The rig's plant time: lockstep periods and the realtime catch-up to each request.

:class:`Clock` is the part of :class:`~brakebench.emulator.rig.EmulatedRig` that advances the
plant (mixed in; the rig has ``plant``, ``amp``, ``options`` and ``lockstep``): in
``lockstep`` by one control period per valid command (:meth:`Clock.step_period`), in
``realtime`` on demand: each request first integrates the plant up to its arrival time
(:meth:`Clock.on_request`) in the fixed plant step, so the reply carries the state at that
instant and nothing runs between requests. It keeps the plant's state, the sample, late-step
and plant-step counters, and whether the sensors' readings are stale (``_dirty``).
"""

from __future__ import annotations

import math

from .plant import PlantCommand, PlantState

#: Realtime: largest plant step used to catch up a backlog beyond ``late_threshold_s``.
CATCHUP_STEP_S = 1e-3


class Clock:
    def _init_clock(self, now_s: float) -> None:
        #: the compiled engine's arrays hold a newer state than ``_state`` (see ``state``)
        self._stale = False
        #: the compiled catch-up's sensor values are those of the present state
        self._sense_ok = False
        self.state = self.plant.initial_state()
        self.sample_counter = 0
        self.late_steps = 0
        #: plant steps run (both modes): a test reads it to check that no plant work happens
        #: between requests
        self.plant_steps = 0
        self.t0_wall_s = now_s
        self._observed = False  # realtime: no request yet (see advance_to)
        self._dirty = True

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

    def step_period(self) -> None:
        """Lockstep: the plant advances one control period (``lockstep_period_us``)."""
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
