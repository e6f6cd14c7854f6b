"""How the loop takes a request: queued by any thread, handled at the top of the next cycle.

:meth:`RequestHandling.submit` queues a typed request (:mod:`.requests`) and waits for its
answer; the loop thread (:meth:`RequestHandling._handle`) first passes every request through
the one limit check (:meth:`RequestHandling.check_request`: the stiffness of every wall and
shape it carries, the duration of an experiment), then calls the handler its type names
(:attr:`RequestHandling._HANDLERS`). A state change is an event of the state table
(``ControlLoop._go``); a refusal (:class:`LoopRefused`, an ``ExperimentError`` for a limit)
goes back to the requester and leaves the loop as it was.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import TYPE_CHECKING, Any

from brakebench.device.protocol import DeviceError

from ..errors import ExperimentError
from ..loopstate import LoopRefused, State, next_state
from ..model.limits import DURATION_RANGE_S
from ..model.validators import check_stiffness
from .requests import (
    Arm,
    Disarm,
    EStop,
    LoopRequest,
    RequestKind,
    Reset,
    SetController,
    SetScene,
    SetShapes,
    SetWalls,
    Start,
    Stop,
    SwapDevice,
    Ticket,
    make_request,
)

if TYPE_CHECKING:
    from collections import deque
    from collections.abc import Callable, Sequence

    from .config import LoopConfig

S = State
#: a handler's answer: the ticket is answered later (a reset, once the rig reads healthy)
_LATER = object()


class RequestHandling:
    """The request part of :class:`brakebench.control.loop.ControlLoop`."""

    cfg: LoopConfig
    state: State
    _requests: deque[Ticket]
    _HANDLERS: dict[type[LoopRequest], Callable[..., Any]]

    # ------------------------------------------------------------------ any thread
    def request(self, kind: LoopRequest | RequestKind | str, *args: Any,
                timeout_s: float = 5.0) -> Any:
        """Ask the loop for a transition or a change; returns once the loop has handled it.

        ``kind``: a request (:mod:`brakebench.control.loop.requests`), or its kind and its
        fields in order: arm, disarm, start (experiment_id, Experiment, numerics, exp_doc),
        stop, reset, estop, set_walls (tuple of Wall), set_shapes (tuple of shapes),
        set_scene (walls, shapes), controller (name), swap_device (device). Raises
        :class:`LoopRefused` if the state does not allow it, :class:`ExperimentError` (a
        ``ValueError`` naming the field) for a wall or shape above the loop's stiffness limit
        or a duration out of range (:meth:`check_request`).
        """
        if not self.alive:
            raise LoopRefused("the control loop is not running")
        if isinstance(kind, LoopRequest):
            if args:
                raise TypeError("request: a request object takes no further arguments")
            return self.submit(kind, timeout_s=timeout_s)
        try:
            req = make_request(kind, *args)
        except ValueError as exc:
            raise LoopRefused(str(exc)) from None
        except TypeError as exc:
            raise LoopRefused(f"{kind}: TypeError: {exc}") from None
        return self.submit(req, timeout_s=timeout_s)

    def submit(self, req: LoopRequest, timeout_s: float = 5.0) -> Any:
        """Hand ``req`` to the loop and wait for its answer (see :meth:`request`)."""
        if not self.alive:
            raise LoopRefused("the control loop is not running")
        name = req.kind.value
        r = Ticket(req)
        self._requests.append(r)
        self._wake.set()
        if not r.done.wait(timeout_s):
            if r.claim("cancelled"):  # not taken yet: it never will be
                raise LoopRefused(f"{name}: the loop did not answer within {timeout_s:g} s "
                                  "(not applied)")
            # the loop is handling it: what it decides stands, so wait for the answer
            # (a reset waits for the rig, bounded by the same time again)
            t_end = time.monotonic() + max(timeout_s, 5.0)
            while not r.done.wait(0.05):
                if not self.alive or (isinstance(req, Reset) and time.monotonic() > t_end):
                    raise LoopRefused(f"{name}: the loop did not answer within "
                                      f"{timeout_s:g} s")
        if r.error is not None:
            raise r.error
        return r.result

    def estop_nowait(self) -> None:
        """Queue an e-stop without waiting: the loop latches it at the top of its next cycle.

        Safe to call from a signal handler or any thread (a deque append is atomic), so an
        e-stop never waits behind another request that is still being served.
        """
        r = Ticket(EStop())
        self._estop_nowait = r
        self._requests.append(r)
        self._wake.set()

    def check_limits(self, walls: Sequence = (), shapes: Sequence = (),
                     walls_path: str = "walls", shapes_path: str = "shapes") -> None:
        """Refuse (:class:`ExperimentError` naming the field and the allowed range) a wall or
        shape stiffer than the loop's limit. Every scene change and start passes here in the
        loop thread; callers may check first (any thread: it reads only the configuration)."""
        kmax, src = self.wall_stiffness_max_n_per_m, self._kmax_source
        for path, prims in ((walls_path, walls), (shapes_path, shapes)):
            for i, p in enumerate(prims):
                check_stiffness(p.stiffness_n_per_m, kmax, f"{path}[{i}].stiffness_n_per_m", src)

    def check_request(self, req: LoopRequest) -> None:
        """The one limit check of a request, whatever its kind: the stiffness of every wall
        and shape it carries (:meth:`check_limits`) and the duration of an experiment, in
        (0, the longest an experiment may last]."""
        walls, shapes, duration_s = req.limited()
        if walls or shapes:
            self.check_limits(walls, shapes)
        if duration_s is not None:
            lo, hi = DURATION_RANGE_S
            if not lo < duration_s <= hi:  # NaN fails too
                raise ExperimentError("duration_s", f"must be in ({lo:g}, {hi:g}] s, "
                                      f"got {duration_s!r}")

    # ------------------------------------------------------------------ loop thread
    def _handle(self, r: Ticket) -> None:
        if not r.claim("taken"):
            return  # its waiter gave up (LoopRefused "not applied"): drop it
        req = r.request
        try:
            self.check_request(req)
            if self._HANDLERS[type(req)](self, req, r) is not _LATER:
                r.finish()
        except (LoopRefused, ExperimentError) as exc:  # a state or a limit: said as it is
            r.finish(error=exc)
        except Exception as exc:  # a bug must not kill the loop: refuse and keep going
            r.finish(error=LoopRefused(f"{r.name}: {type(exc).__name__}: {exc}"))

    def _on_estop(self, req: EStop, r: Ticket) -> None:
        self._latch("e-stop requested", "estop")

    def _on_set_walls(self, req: SetWalls, r: Ticket) -> None:
        self.walls = tuple(req.walls)

    def _on_set_scene(self, req: SetScene, r: Ticket) -> None:
        self.walls, self.shapes = tuple(req.walls), tuple(req.shapes)

    def _on_set_shapes(self, req: SetShapes, r: Ticket) -> None:
        self.shapes = tuple(req.shapes)

    def _on_reset(self, req: Reset, r: Ticket) -> object:
        if next_state(self.state, "reset") is None:
            raise LoopRefused(f"reset: nothing to reset in state {self.state.value}")
        if not self._link_ok:
            raise LoopRefused(f"reset: {self.reset_blocker()}")
        if self.run is not None:
            self._end_experiment("faulted", self.run.stop_reason)
        self._reset_pending = r
        self._reset_cycles = 0
        return _LATER  # answered a few cycles later, once the rig reads healthy (ControlLoop)

    def _arm_check(self, name: str) -> None:
        """From idle (or a start from armed): the rig must be fit to arm."""
        if self.state is S.IDLE or (name == "start" and self.state is S.ARMED):
            why = self._healthy(require_zero=self.state is S.IDLE)
            if why is not None:
                raise LoopRefused(f"{name}: {why}")

    def _on_arm(self, req: Arm, r: Ticket) -> None:
        self._arm_check("arm")
        self._go("arm")
        self._est.reset()

    def _on_start(self, req: Start, r: Ticket) -> None:
        self._arm_check("start")
        self._go("start")
        self._begin_experiment(req.experiment_id, req.experiment, req.numerics, req.exp_doc)
        self._est.reset()

    def _on_disarm(self, req: Disarm, r: Ticket) -> None:
        self._go("disarm")
        if self.state is S.STOPPING:
            self._stop_experiment("stopped", "disarmed")

    def _on_stop(self, req: Stop, r: Ticket) -> None:
        if next_state(self.state, "stop") is None:
            raise LoopRefused(f"stop: no experiment running (state {self.state.value})")
        self._go("stop")
        self._stop_experiment("stopped", "stopped by request")

    def _on_swap_device(self, req: SwapDevice, r: Ticket) -> None:
        if self.state not in (S.IDLE, S.FAULTED):
            raise LoopRefused(f"swap_device: not allowed in state {self.state.value}")
        try:
            self.device.close()
        except (DeviceError, OSError):
            pass
        self.device = req.device
        self._link_ok = False
        self._next_reconnect = 0.0
        self._last_counter = None
        self._fresh_cycles = 0
        self._stale_run = 0
        self._est.reset()

    def _on_set_controller(self, req: SetController, r: Ticket) -> None:
        self.cycle_cfg = replace(self.cycle_cfg, controller=req.controller)
        self._ctl_memory = None

    #: request type → its handler (self, request, ticket); a new kind without one is a
    #: KeyError, refused as an internal error
    _HANDLERS = {  # noqa: RUF012 - a class constant
        EStop: _on_estop, SetWalls: _on_set_walls, SetScene: _on_set_scene,
        SetShapes: _on_set_shapes, Reset: _on_reset, Arm: _on_arm, Start: _on_start,
        Disarm: _on_disarm, Stop: _on_stop, SwapDevice: _on_swap_device,
        SetController: _on_set_controller,
    }
