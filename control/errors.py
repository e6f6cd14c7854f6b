"""Error hierarchy of the analysis core. Subclasses of ValueError so callers may catch that."""

from __future__ import annotations


class BrakebenchError(ValueError):
    """Base class of every input error raised by brakebench."""


class DesignError(BrakebenchError):
    """A design (link lengths, reduction ratios, limits) is malformed or out of range."""


class WorkspaceError(BrakebenchError):
    """A working volume description is malformed."""
