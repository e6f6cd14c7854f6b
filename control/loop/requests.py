"""What other threads ask of the control loop: one frozen dataclass per kind of request.

The loop takes a request at the top of its next cycle and dispatches it by its type
(:meth:`brakebench.control.loop.ControlLoop.submit`); a request that carries a stiffness or a
duration passes the loop's one limit check first (:meth:`LoopRequest.limited`). Where a kind
must be named across a process boundary it is a :class:`RequestKind`, and :func:`make_request`
builds the request of that kind from its arguments.

Pure data: no clock, no thread, no I/O (the waiting is :class:`Ticket`'s, a thread event).
"""

from __future__ import annotations

import enum
import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

if TYPE_CHECKING:
    from collections.abc import Sequence

    from brakebench.device.protocol import Device

    from ..experiment import Experiment, Wall


class RequestKind(str, enum.Enum):  # noqa: UP042 -- StrEnum would change str()/format() output
    """The kinds of request, by the name they have had on the wire (``loop.request(name)``)."""

    ARM = "arm"
    DISARM = "disarm"
    START = "start"
    STOP = "stop"
    RESET = "reset"
    ESTOP = "estop"
    SET_WALLS = "set_walls"
    SET_SHAPES = "set_shapes"
    SET_SCENE = "set_scene"
    SET_CONTROLLER = "controller"
    SWAP_DEVICE = "swap_device"


@dataclass(frozen=True, slots=True)
class LoopRequest:
    """A request to the loop. ``kind`` names it; ``event`` is the state-table event it makes
    (:data:`brakebench.control.loopstate.TRANSITIONS`), None for one that changes no state."""

    kind: ClassVar[RequestKind]
    event: ClassVar[str | None] = None

    def limited(self) -> tuple[Sequence, Sequence, float | None]:
        """What the loop's limit check sees of this request: (walls, shapes, duration in s or
        None). A request that carries none of them: nothing to check."""
        return (), (), None


@dataclass(frozen=True, slots=True)
class Arm(LoopRequest):
    kind: ClassVar[RequestKind] = RequestKind.ARM
    event: ClassVar[str | None] = "arm"


@dataclass(frozen=True, slots=True)
class Disarm(LoopRequest):
    kind: ClassVar[RequestKind] = RequestKind.DISARM
    event: ClassVar[str | None] = "disarm"


@dataclass(frozen=True, slots=True)
class Start(LoopRequest):
    """Start an experiment (arming first from idle). ``numerics``: what the bench resolved for
    the run (recorded in its metadata and summary); ``exp_doc``: ``experiment.to_dict()`` made
    by the caller, outside the loop thread."""

    kind: ClassVar[RequestKind] = RequestKind.START
    event: ClassVar[str | None] = "start"
    experiment_id: str
    experiment: Experiment
    numerics: dict | None = None
    exp_doc: dict | None = None

    def limited(self) -> tuple[Sequence, Sequence, float | None]:
        e = self.experiment
        return e.walls, e.shapes, e.duration_s


@dataclass(frozen=True, slots=True)
class Stop(LoopRequest):
    kind: ClassVar[RequestKind] = RequestKind.STOP
    event: ClassVar[str | None] = "stop"


@dataclass(frozen=True, slots=True)
class Reset(LoopRequest):
    """Clear a latched fault: answered once the rig reads healthy (a few cycles later)."""

    kind: ClassVar[RequestKind] = RequestKind.RESET
    event: ClassVar[str | None] = "reset"


@dataclass(frozen=True, slots=True)
class EStop(LoopRequest):
    kind: ClassVar[RequestKind] = RequestKind.ESTOP
    event: ClassVar[str | None] = "estop"


@dataclass(frozen=True, slots=True)
class SetWalls(LoopRequest):
    kind: ClassVar[RequestKind] = RequestKind.SET_WALLS
    walls: tuple[Wall, ...]

    def limited(self) -> tuple[Sequence, Sequence, float | None]:
        return self.walls, (), None


@dataclass(frozen=True, slots=True)
class SetShapes(LoopRequest):
    kind: ClassVar[RequestKind] = RequestKind.SET_SHAPES
    shapes: tuple

    def limited(self) -> tuple[Sequence, Sequence, float | None]:
        return (), self.shapes, None


@dataclass(frozen=True, slots=True)
class SetScene(LoopRequest):
    kind: ClassVar[RequestKind] = RequestKind.SET_SCENE
    walls: tuple[Wall, ...]
    shapes: tuple

    def limited(self) -> tuple[Sequence, Sequence, float | None]:
        return self.walls, self.shapes, None


@dataclass(frozen=True, slots=True)
class SetController(LoopRequest):
    kind: ClassVar[RequestKind] = RequestKind.SET_CONTROLLER
    controller: str


@dataclass(frozen=True, slots=True)
class SwapDevice(LoopRequest):
    """Hand the loop another device (idle or faulted only); it connects on its next cycle."""

    kind: ClassVar[RequestKind] = RequestKind.SWAP_DEVICE
    device: Device


#: kind → the request type of that kind
REQUEST_TYPES: dict[RequestKind, type[LoopRequest]] = {
    t.kind: t for t in (Arm, Disarm, Start, Stop, Reset, EStop, SetWalls, SetShapes, SetScene,
                        SetController, SwapDevice)}


def make_request(kind: RequestKind | str, *args: Any) -> LoopRequest:
    """The request of ``kind`` (a :class:`RequestKind` or its name) from its fields in order.
    Raises ``ValueError`` for a kind that does not exist, ``TypeError`` for wrong arguments."""
    try:
        k = RequestKind(kind)
    except ValueError:
        raise ValueError(f"unknown request {kind!r}") from None
    return REQUEST_TYPES[k](*args)


_CLAIM_LOCK = threading.Lock()  #: serialises take-or-cancel of a ticket (rare, never contended)


class Ticket:
    """One request on its way through the loop: the request, its answer and who has it."""

    __slots__ = ("request", "done", "error", "result", "_claim")

    def __init__(self, request: LoopRequest):
        self.request = request
        self.done = threading.Event()
        self.error: BaseException | None = None
        self.result: Any = None
        #: None: waiting; "taken": the loop is handling it; "cancelled": its waiter gave up,
        #: so the loop drops it (a start nobody waits for any more never runs)
        self._claim: str | None = None

    @property
    def name(self) -> str:
        return self.request.kind.value

    def claim(self, how: str) -> bool:
        """Mark the ticket taken (by the loop) or cancelled (by its waiter, on a timeout);
        False if the other came first."""
        with _CLAIM_LOCK:
            if self._claim is not None:
                return False
            self._claim = how
            return True

    def finish(self, result: Any = None, error: BaseException | None = None) -> None:
        self.result, self.error = result, error
        self.done.set()
