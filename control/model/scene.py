"""The scene's types the math needs: the half-plane wall and the plant's fidelity.

A wall is parsed once (:func:`parse_wall`, the one validator of a wall document, used by the
experiment parser, the bench process and the service) and put back into its document form
once (:meth:`Wall.to_doc`). Circles, polygons and guides are :mod:`brakebench.control.shapes`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from ..errors import ExperimentError
from .enums import FIDELITY_LEVELS
from .limits import (
    DAMPING_RANGE_NS_PER_M,
    DIRECTION_RANGE,
    POSITION_RANGE_M,
    STIFFNESS_RANGE_N_PER_M,
)
from .validators import num, only, vec

#: a wall document's fields (``id``: the service's, ignored here)
WALL_KEYS = frozenset({"point_m", "normal", "stiffness_n_per_m", "damping_ns_per_m", "id"})


@dataclass(frozen=True, slots=True)
class Wall:
    """A frictionless half-plane wall. ``normal`` is unit and points out of the wall."""

    point_m: tuple[float, float]
    normal: tuple[float, float]
    stiffness_n_per_m: float
    damping_ns_per_m: float = 0.0

    def penetration_m(self, x: float, y: float) -> float:
        """Depth inside the wall (>0 inside). Inside is the side opposite the normal."""
        return -((x - self.point_m[0]) * self.normal[0] + (y - self.point_m[1]) * self.normal[1])

    def to_doc(self, wall_id: str | None = None) -> dict[str, Any]:
        """The wall's document form (what :func:`parse_wall` reads back), with ``id`` if
        given."""
        d: dict[str, Any] = {
            "point_m": [self.point_m[0], self.point_m[1]],
            "normal": [self.normal[0], self.normal[1]],
            "stiffness_n_per_m": self.stiffness_n_per_m,
            "damping_ns_per_m": self.damping_ns_per_m,
        }
        if wall_id is not None:
            d["id"] = wall_id
        return d


def parse_wall(d: Any, path: str = "wall.") -> Wall:
    """A wall document: ``point_m`` in the position range, a non-zero ``normal`` (normalised
    here), ``stiffness_n_per_m`` in [0, 1e8] N/m (a bench's limit: ``check_stiffness``) and an
    optional ``damping_ns_per_m``."""
    d = only(d, WALL_KEYS, path)
    p = vec(d, "point_m", path, *POSITION_RANGE_M, "m")
    n = vec(d, "normal", path, *DIRECTION_RANGE, "", nonzero=True)
    norm = math.hypot(*n)
    k = num(d, "stiffness_n_per_m", path, *STIFFNESS_RANGE_N_PER_M, "N/m")
    c = num(d, "damping_ns_per_m", path, *DAMPING_RANGE_NS_PER_M, "N·s/m", default=0.0)
    return Wall(point_m=p, normal=(n[0] / norm, n[1] / norm), stiffness_n_per_m=k,
                damping_ns_per_m=c)


@dataclass(frozen=True, slots=True)
class Fidelity:
    level: str = "rigid"
    brake_lag: bool = False
    encoder_quantisation: bool = True
    sensor_noise: bool = False


def parse_fidelity(d: Any, path: str = "fidelity.") -> Fidelity:
    if isinstance(d, str):
        d = {"level": d}
    d = only(d, {"level", "brake_lag", "encoder_quantisation", "sensor_noise"}, path)
    level = d.get("level", "rigid")
    if level not in FIDELITY_LEVELS:
        raise ExperimentError(f"{path}level",
                              f"must be one of {list(FIDELITY_LEVELS)}, got {level!r}")
    flags = {}
    for key in ("brake_lag", "encoder_quantisation", "sensor_noise"):
        if key in d:
            if not isinstance(d[key], bool):
                raise ExperimentError(f"{path}{key}", f"must be true or false, got {d[key]!r}")
            flags[key] = d[key]
    return Fidelity(level=level, **flags)


def check_fidelity(fidelity: Fidelity, walls) -> None:
    """Refuse a scene that needs more than its fidelity: walls or shapes under ``kinematic``."""
    if walls and fidelity.level == "kinematic":
        raise ExperimentError(
            "fidelity.level",
            f"kinematic cannot display walls or shapes ({len(walls)} given): the handle follows "
            "the hand target through the brakes; use rigid, or leave fidelity out (rigid is chosen "
            "for a scene with walls)")
