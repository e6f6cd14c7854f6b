"""Error hierarchy of the analysis core. Subclasses of ValueError so callers may catch that."""

from __future__ import annotations


class BrakebenchError(ValueError):
    """Base class of every input error raised by brakebench."""


class DesignError(BrakebenchError):
    """A design (link lengths, reduction ratios, limits) is malformed or out of range."""


class WorkspaceError(BrakebenchError):
    """A working volume description is malformed."""


class ExperimentError(BrakebenchError):
    """A document (an experiment, a wall, a shape, a hand) is invalid. ``field`` is the dotted
    path of the culprit; the message starts with it and states the allowed range."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.reason = message
