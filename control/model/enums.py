"""The names every layer uses: one ``StrEnum`` per choice, and its values as a tuple.

A member compares equal to its string (``Engine.AUTO == "auto"``), so documents, command lines
and JSON carry plain strings; the tuples (``ENGINES`` …) are what ``argparse`` choices, pydantic
``Literal`` types and the messages ("must be one of [...]") take. Loop states and request kinds
are the loop's (:mod:`brakebench.control.loopstate`).
"""

from __future__ import annotations

from enum import StrEnum


class Engine(StrEnum):
    """Which implementation of a kernel runs (the plant step, the control cycle): ``auto``
    resolves, per process and mode, to one of the other two."""

    AUTO = "auto"
    PYTHON = "python"
    COMPILED = "compiled"


#: an engine as asked for (``--plant-engine``, ``--cycle-engine``, the service's options)
ENGINES: tuple[str, ...] = tuple(e.value for e in Engine)
#: an engine as it runs (``auto`` resolved); a sweep names one of these
RESOLVED_ENGINES: tuple[str, ...] = (Engine.PYTHON.value, Engine.COMPILED.value)


class Integrator(StrEnum):
    """The emulator's dry-friction integrator."""

    IMPLICIT = "implicit"
    KARNOPP = "karnopp"


INTEGRATORS: tuple[str, ...] = tuple(e.value for e in Integrator)


class FidelityLevel(StrEnum):
    """How much of the plant the emulator models: ``kinematic`` (the handle follows the hand
    target through the brakes) or ``rigid`` (the brakes can stop it)."""

    KINEMATIC = "kinematic"
    RIGID = "rigid"


FIDELITY_LEVELS: tuple[str, ...] = tuple(e.value for e in FidelityLevel)


class EmulatorMode(StrEnum):
    """How the plant's time runs: with the wall clock, or one period per valid command."""

    REALTIME = "realtime"
    LOCKSTEP = "lockstep"


EMULATOR_MODES: tuple[str, ...] = tuple(e.value for e in EmulatorMode)


class Transport(StrEnum):
    """Between a ``brakebench run`` loop and its emulated rig: Modbus TCP on loopback, or the
    emulator's register image called in the same process."""

    MODBUS = "modbus"
    INPROCESS = "inprocess"


TRANSPORTS: tuple[str, ...] = tuple(e.value for e in Transport)


class LockstepEngine(StrEnum):
    """What runs a lockstep experiment's cycles: the control loop's thread with the device and
    the rig (over a transport), or the whole cycle compiled in one call per block of cycles
    (``brakebench.runtime.fused``)."""

    LOOP = "loop"
    FUSED = "fused"


LOCKSTEP_ENGINES: tuple[str, ...] = tuple(e.value for e in LockstepEngine)


class Controller(StrEnum):
    """The control laws: the paper's three, and two for its open problems."""

    PASSIVE = "passive"
    APPROXIMATION = "approximation"
    COERCIVE = "coercive"
    SMOOTH = "smooth"
    PATHFOLLOW = "pathfollow"


CONTROLLERS: tuple[str, ...] = tuple(e.value for e in Controller)


class Priority(StrEnum):
    """The emulator process's scheduling: ordinary, a raised nice level, or SCHED_FIFO."""

    NORMAL = "normal"
    HIGH = "high"
    FIFO = "fifo"


PRIORITIES: tuple[str, ...] = tuple(e.value for e in Priority)

# -- the kinds of the experiment document's scene and hand

SEGMENT_KINDS: tuple[str, ...] = ("hold", "line", "circle", "follow_wall", "follow_path")
HAND_KINDS: tuple[str, ...] = ("script", "recorded_force", "recorded_target")
SHAPE_KINDS: tuple[str, ...] = ("circle", "polygon", "guide")
SIDES: tuple[str, ...] = ("outside", "inside")  #: a shape's: an obstacle, an enclosure
PATH_KINDS: tuple[str, ...] = ("polyline", "arc")  #: a guide's path
