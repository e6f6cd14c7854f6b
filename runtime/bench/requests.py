"""What :class:`brakebench.runtime.client.BenchClient` asks of the bench process: one frozen
dataclass per request, sent as it is over the authenticated channel.

The loop's own requests that need nothing of the bench but a state check (arm, disarm, reset,
e-stop, stop, the controller: :mod:`brakebench.control.loop.requests`) go as they are and are
passed on to the loop. The others carry what the page or the CLI sent (wall and shape dicts, an
experiment document), which the bench parses and checks before it hands the loop the loop's
typed request; or they read (``read = True``: the read channel serves those, and only those).
The bench answers each with ``("ok", result)``, ``("value_error", message)`` or
``("refused", message)`` (:mod:`brakebench.runtime.bench.api` dispatches by type).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from brakebench.control.loop.requests import Arm, Disarm, EStop, Reset, SetController, Stop


class Refused(Exception):
    """A request the bench does not serve now (its state, an unknown request): answered
    ``("refused", message)``, raised by the client as ``BenchError``."""


@dataclass(frozen=True)
class BenchRequest:
    """A request only the bench process answers. ``name``: what messages call it."""

    name: ClassVar[str]
    read: ClassVar[bool] = False  #: a read: served on the read channel too


# -- reads: never wait for the loop or the rig

@dataclass(frozen=True)
class Status(BenchRequest):
    name: ClassVar[str] = "status"
    read: ClassVar[bool] = True


@dataclass(frozen=True)
class Timing(BenchRequest):
    """Timing statistics over the last ``window`` cycles (None: all kept)."""

    name: ClassVar[str] = "timing"
    read: ClassVar[bool] = True
    window: int | None = None


@dataclass(frozen=True)
class Telemetry(BenchRequest):
    name: ClassVar[str] = "telemetry"
    read: ClassVar[bool] = True
    since_seq: int = 0


@dataclass(frozen=True)
class ExperimentSummary(BenchRequest):
    """The summary of ``experiment_id`` (None: the last started) once its logs are written."""

    name: ClassVar[str] = "experiment_summary"
    read: ClassVar[bool] = True
    experiment_id: str | None = None


@dataclass(frozen=True)
class LogFiles(BenchRequest):
    name: ClassVar[str] = "log_files"
    read: ClassVar[bool] = True
    experiment_id: str = ""


# -- commands with what the caller sent, parsed and checked by the bench

@dataclass(frozen=True)
class SetWallDocs(BenchRequest):
    name: ClassVar[str] = "set_walls"
    walls: list


@dataclass(frozen=True)
class SetShapeDocs(BenchRequest):
    name: ClassVar[str] = "set_shapes"
    shapes: list


@dataclass(frozen=True)
class SetSceneDocs(BenchRequest):
    """Walls and shapes at once (the service's scene): no count check against the old."""

    name: ClassVar[str] = "set_scene"
    walls: list
    shapes: list


@dataclass(frozen=True)
class StartExperiment(BenchRequest):
    name: ClassVar[str] = "start_experiment"
    experiment_id: str
    doc: dict


@dataclass(frozen=True)
class Close(BenchRequest):
    """End the channel (the owner's: the bench process shuts down)."""

    name: ClassVar[str] = "close"
    read: ClassVar[bool] = True  # on the read channel it ends only that channel


#: the loop's requests a client may send as they are
LOOP_COMMANDS = (Arm, Disarm, Reset, EStop, Stop, SetController)
#: what the read channel serves (besides :class:`Close`)
READ_REQUESTS = frozenset({Status, Timing, Telemetry, ExperimentSummary, LogFiles})


def request_name(request: object) -> str:
    """What messages call a request (or a request type): its name, the loop request's kind,
    else its type's name."""
    t = request if isinstance(request, type) else type(request)
    name = getattr(t, "name", None)
    if isinstance(name, str):
        return name
    kind = getattr(t, "kind", None)
    if kind is not None:
        return kind.value
    return t.__name__
