"""Validation of walls and experiment documents at the API edge.

Builds on :mod:`control.experiment` (which checks types, finiteness and generic ranges) and
adds what only the service knows: the stiffness limit of the rig's profile
(``Design.limits.wall_stiffness_max_n_per_m``), that a wall point lies in the workspace (a
reachable handle position of the bench's design), and that remote clients may name only
built-in designs or send a design object, never a file path on the server.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import numpy as np

from control.design import BUILTIN_DESIGNS, Design
from control.experiment import ExperimentError, Wall, parse_experiment, parse_wall
from control.kinematics import inverse_kinematics


@dataclass(frozen=True, slots=True)
class SceneLimits:
    """What a wall may be on this rig."""

    design: Design
    wall_stiffness_max_n_per_m: float


def wall_doc(w: Wall, wall_id: str | None = None) -> dict[str, Any]:
    d: dict[str, Any] = {
        "point_m": [w.point_m[0], w.point_m[1]],
        "normal": [w.normal[0], w.normal[1]],
        "stiffness_n_per_m": w.stiffness_n_per_m,
        "damping_ns_per_m": w.damping_ns_per_m,
    }
    if wall_id is not None:
        d["id"] = wall_id
    return d


def check_wall(doc: Any, limits: SceneLimits, path: str = "") -> Wall:
    """A validated :class:`Wall` (normal normalised), or :class:`ExperimentError` naming the
    field."""
    w = parse_wall(doc, path)
    kmax = limits.wall_stiffness_max_n_per_m
    if w.stiffness_n_per_m > kmax:
        raise ExperimentError(f"{path}stiffness_n_per_m",
                              f"must be in [0, {kmax:g}] N/m (the rig profile's limit), "
                              f"got {w.stiffness_n_per_m:g}")
    pose = inverse_kinematics(limits.design, np.array([w.point_m]))
    if int(pose.status[0]) & 0b111:  # non-finite or unreachable: outside the workspace
        l1, l5 = limits.design.l_m[0], limits.design.l_m[4]
        raise ExperimentError(f"{path}point_m",
                              f"must lie in the workspace of design {limits.design.name!r} "
                              f"(reachable handle positions, |p| within about "
                              f"[{abs(l1 - l5):.3f}, {l1 + l5:.3f}] m), got {list(w.point_m)}")
    return w


def check_experiment(doc: Any, limits: SceneLimits) -> dict[str, Any]:
    """Validate an experiment document for this bench; returns it unchanged (a deep copy)."""
    if not isinstance(doc, dict):
        raise ExperimentError("experiment", "must be a JSON object")
    design = doc.get("design", "after")
    if isinstance(design, str) and design not in BUILTIN_DESIGNS:
        raise ExperimentError("design", f"must be one of {list(BUILTIN_DESIGNS)} or a design "
                              f"object (file paths are not accepted over the API), got {design!r}")
    exp = parse_experiment(doc)
    for i, _ in enumerate(exp.walls):
        check_wall(doc["walls"][i], limits, f"walls[{i}].")
    return copy.deepcopy(doc)
