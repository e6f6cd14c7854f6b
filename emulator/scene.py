"""A scene: what the emulator must model for one experiment (hand script, fidelity, seed).

A script file is either a whole experiment document (:mod:`brakebench.control.experiment`) or just
its ``hand`` object (recognised by its ``start_m`` key). The scene enables only what it needs:
when the document gives no ``fidelity``, a scene with walls or shapes gets ``rigid`` (brakes
must be able to stop the handle) and one without either ``kinematic`` (the handle just follows
the hand, enough for FME maps and UI demos).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from brakebench.control.experiment import (
    ExperimentError,
    Fidelity,
    HandScript,
    Wall,
    parse_experiment,
    parse_hand,
)


@dataclass(frozen=True, slots=True)
class Scene:
    hand: HandScript | None = None
    fidelity: Fidelity = field(default_factory=Fidelity)
    walls: tuple[Wall, ...] = ()
    seed: int = 0
    design: str | dict | None = None
    control_rate_hz: float | None = None
    shapes: tuple = ()  #: circles, polygons, guides (they need ``rigid`` as walls do)


def scene_from_dict(doc: Any) -> Scene:
    if not isinstance(doc, dict):
        raise ExperimentError("script", "must be a JSON object (an experiment or a hand script)")
    if "start_m" in doc:
        return Scene(hand=parse_hand(doc), fidelity=Fidelity(level="kinematic"))
    exp = parse_experiment(doc)  # resolves an absent fidelity; refuses walls under kinematic
    return Scene(
        hand=exp.hand,
        fidelity=exp.fidelity,
        walls=exp.walls,
        seed=exp.seed,
        design=exp.design,
        control_rate_hz=exp.control_rate_hz,
        shapes=exp.shapes,
    )


def load_scene(path: str | Path) -> Scene:
    """Read a script file; errors name the file and the field."""
    try:
        doc = json.loads(Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise ExperimentError(
            "script", f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})"
        ) from None
    return scene_from_dict(doc)
