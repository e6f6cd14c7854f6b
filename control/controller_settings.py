"""The settings of the ``smooth`` and ``pathfollow`` controllers in the experiment document.

Four top-level fields of the document, SI like the rest of it, each with a command-line flag of
``brakebench run`` in the unit a person thinks in (degrees, milliseconds, millimetres):

============================  ==================  ==========  ============================
document field                ControlParams       range       ``brakebench run`` flag
============================  ==================  ==========  ============================
``smooth_hysteresis_rad``     ``hysteresis_rad``  [0, 0.5]    ``--smooth-hysteresis-deg``
``smooth_fade_s``             ``blend_s``         [0, 1]      ``--smooth-fade-ms``
``pathfollow_deadband_rad``   ``deadband_rad``    [0, 1]      ``--pathfollow-deadband-deg``
``pathfollow_converge_m``     ``converge_m``      [0, 1]      ``--pathfollow-converge-mm``
============================  ==================  ==========  ============================

A field left out takes the :class:`ControlParams` default. The fields are read whatever the
controller (a sweep over ``controller`` keeps them); each matters only to its own controller.
They are flat, not one nested object, so that a sweep can set any one of them on a document
that gives none (runtime/sweepspec.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

from .model.validators import num
from .passive import ControlParams

_DEFAULTS = ControlParams()


@dataclass(frozen=True, slots=True)
class Setting:
    key: str  #: the document's field (SI)
    param: str  #: the :class:`ControlParams` field it sets
    lo: float
    hi: float
    unit: str  #: SI unit of the document's value
    flag: str  #: ``brakebench run`` option
    edge_unit: str  #: the option's unit
    edge_per_si: float  #: option value = document value × edge_per_si
    help: str

    @property
    def default(self) -> float:
        return getattr(_DEFAULTS, self.param)


SETTINGS: tuple[Setting, ...] = (
    Setting("smooth_hysteresis_rad", "hysteresis_rad", 0.0, 0.5, "rad",
            "--smooth-hysteresis-deg", "deg", 180.0 / math.pi,
            "smooth: keep the reference force in use while the coercive rule holds for it within "
            "this angle (0: no hysteresis)"),
    Setting("smooth_fade_s", "blend_s", 0.0, 1.0, "s", "--smooth-fade-ms", "ms", 1e3,
            "smooth: time over which the outgoing torques fade into the incoming ones at a "
            "change of reference force (0: a plain switch)"),
    Setting("pathfollow_deadband_rad", "deadband_rad", 0.0, 1.0, "rad",
            "--pathfollow-deadband-deg", "deg", 180.0 / math.pi,
            "pathfollow: motion within this angle of the steered direction is left free"),
    Setting("pathfollow_converge_m", "converge_m", 0.0, 1.0, "m", "--pathfollow-converge-mm",
            "mm", 1e3,
            "pathfollow: distance over which the steered direction turns back to the guide "
            "(0: along the tangent only)"),
)
KEYS = tuple(s.key for s in SETTINGS)


def parse_settings(d: dict) -> dict[str, float]:
    """The four fields of document ``d``, validated (defaults for those left out)."""
    return {s.key: num(d, s.key, "", s.lo, s.hi, s.unit, default=s.default) for s in SETTINGS}


def apply_settings(params: ControlParams, exp: Any) -> ControlParams:
    """``params`` with every setting of experiment ``exp`` (all four, so that nothing carries
    over from the experiment before)."""
    return replace(params, **{s.param: getattr(exp, s.key) for s in SETTINGS})


def edge_value_to_doc(s: Setting, value: float) -> float:
    """A command-line value (degrees, ms, mm) as the document's SI value; ``ValueError`` naming
    the option and its range in the option's unit when it is not finite or out of range."""
    lo, hi = s.lo * s.edge_per_si, s.hi * s.edge_per_si
    if not math.isfinite(value) or not lo <= value <= hi:
        raise ValueError(f"{s.flag}: must be a number in [{lo:g}, {hi:g}] {s.edge_unit}, "
                         f"got {value:g}")
    return min(max(value / s.edge_per_si, s.lo), s.hi)  # (rounding at the range's ends)
