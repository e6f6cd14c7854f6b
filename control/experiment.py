"""The experiment document: one validated description shared by the CLI, emulator and service.

An experiment names a design, a controller, the virtual walls, a duration and control rate and,
for the emulator, the operator's hand script and the plant fidelity. It is a JSON object::

    {
      "name": "wall_following",
      "design": "after",                      # built-in name, file path, or inline design object
      "controller": "coercive",               # passive | approximation | coercive | smooth
                                              # | pathfollow
      "control_rate_hz": 1000,
      "duration_s": 4.0,
      "walls": [{"point_m": [0.3, 0.0], "normal": [-1.0, 0.0], "stiffness_n_per_m": 1e7}],
      "shapes": [{"kind": "circle", "center_m": [0.4, 0.0], "radius_m": 0.02,
                  "side": "outside", "stiffness_n_per_m": 1e5}],   # control/shapes.py
      "hand": {
        "start_m": [0.28, 0.12],
        "stiffness_n_per_m": 400.0, "damping_ns_per_m": 10.0,
        "segments": [
          {"kind": "hold", "duration_s": 0.5},
          {"kind": "line", "to_m": [0.31, 0.12], "speed_m_per_s": 0.05},
          {"kind": "follow_wall", "direction": [0.0, -1.0], "speed_m_per_s": 0.05,
           "duration_s": 3.0, "press_n": [8.0, 0.0]},
          {"kind": "circle", "center_m": [0.4, 0.0], "radius_m": 0.03,
           "speed_m_per_s": 0.05, "turns": 1.0}
        ]
      },
      "fidelity": {"level": "rigid", "brake_lag": false, "encoder_quantisation": true,
                   "sensor_noise": false},
      "seed": 0,
      "plant_step_s": 1e-4,                   # emulator's internal plant step (default: its own)
      "integrator": "implicit",               # implicit | karnopp (emulator dry friction)
      "velocity_filter": "lowpass:150",       # diff | window:N | lowpass:HZ (the default)
      "accuracy": "reference",                # preset of the three above: default|reference
      "smooth_hysteresis_rad": 0.035,         # smooth and pathfollow settings:
      "smooth_fade_s": 0.010,                 # control/controller_settings.py
      "pathfollow_deadband_rad": 0.035,
      "pathfollow_converge_m": 0.01
    }

With no ``fidelity``, the level is chosen from the scene: ``rigid`` when there are walls (the
brakes must be able to stop the handle), ``kinematic`` otherwise; the choice is recorded
(``Experiment.fidelity_source`` = ``"automatic"``). An explicit ``kinematic`` with walls is
refused: under ``kinematic`` the handle follows the hand target through the brakes, so a wall
would only be drawn, never displayed, and every §8 figure would be meaningless.

A ``shapes`` entry of kind ``guide`` holds the handle to a path (a ``polyline`` of points or a
circular ``arc``): inside ``band_m`` of the path F_d = 0, outside it a spring of
``stiffness_n_per_m`` (and a damper of ``damping_ns_per_m`` on the outward speed) pulls back to
the band edge along the direction to the nearest path point. Walls and shapes together are at
most 16 per scene.

Every segment may carry ``press_n`` (a constant pressing force added to the impedance pull,
newtons, [Fx, Fy]). ``follow_wall`` moves the hand target along ``direction`` while pressing.
Validation raises :class:`ExperimentError` whose message starts with the field path and states
the allowed range, e.g. ``walls[0].stiffness_n_per_m: must be in [0, 1e8] N/m, got -5``.

The parts live in :mod:`brakebench.control.model`: the field validators, the limits, the enums,
the wall and fidelity (``model.scene``), the hand (``model.hand``) and the ``accuracy`` presets;
this module is the document parser, and the names importers take from it stay importable here.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any

from .controller_settings import KEYS as SETTING_KEYS
from .controller_settings import parse_settings
from .design import design_from_dict
from .errors import ExperimentError
from .estimator import parse_velocity_filter
from .model.enums import CONTROLLERS, FIDELITY_LEVELS, HAND_KINDS, INTEGRATORS, SEGMENT_KINDS
from .model.hand import (
    HandScript,
    RecordedHand,
    Segment,
    check_script_duration,
    parse_hand,
    parse_recorded_hand,
    parse_segment,
    recorded_hand_doc,
)
from .model.limits import (
    CONTROL_RATE_DEFAULT_HZ,
    CONTROL_RATE_RANGE_HZ,
    DURATION_RANGE_S,
    FORCE_RANGE_N,
    HAND_DAMPING_RANGE_NS_PER_M,
    HAND_STIFFNESS_RANGE_N_PER_M,
    MAX_PRIMITIVES,
    MAX_RECORDED_SAMPLES,
    MAX_SEGMENTS,
    MAX_WALLS,
    PLANT_STEP_RANGE_S,
    POSITION_RANGE_M,
    SEED_RANGE,
    SPEED_RANGE_M_PER_S,
    STIFFNESS_RANGE_N_PER_M,
)
from .model.path import path_doc
from .model.presets import ACCURACY_PRESETS
from .model.scene import Fidelity, Wall, check_fidelity, parse_fidelity, parse_wall
from .model.validators import check_name, check_stiffness, num, only
from .passive import ControlParams
from .shapes import parse_shape, shape_doc

#: the names other modules import from here (the parts moved to :mod:`brakebench.control.model`)
__all__ = ["ACCURACY_PRESETS", "CONTROLLERS", "CONTROL_RATE_RANGE_HZ", "DURATION_RANGE_S",
           "Experiment", "ExperimentError", "FIDELITY_LEVELS", "FORCE_RANGE_N", "Fidelity",
           "HAND_DAMPING_RANGE", "HAND_KINDS", "HAND_STIFFNESS_RANGE", "HandScript",
           "INTEGRATORS", "MAX_PRIMITIVES", "MAX_RECORDED_SAMPLES", "MAX_SEGMENTS", "MAX_WALLS",
           "PLANT_STEP_RANGE_S", "POSITION_RANGE_M", "RecordedHand", "SEGMENT_KINDS",
           "SPEED_RANGE_M_PER_S", "STIFFNESS_RANGE_N_PER_M", "Segment", "Wall",
           "check_fidelity", "check_name", "check_script_duration", "check_stiffness",
           "parse_experiment", "parse_fidelity", "parse_hand", "parse_recorded_hand",
           "parse_segment", "parse_shapes", "parse_wall", "recorded_hand_doc"]

HAND_STIFFNESS_RANGE = HAND_STIFFNESS_RANGE_N_PER_M
HAND_DAMPING_RANGE = HAND_DAMPING_RANGE_NS_PER_M
_num, _only = num, only  # the old private names

_PARAMS = ControlParams()  #: the defaults of the controller settings


@dataclass(frozen=True, slots=True)
class Experiment:
    name: str
    design: str | dict
    controller: str
    control_rate_hz: float
    duration_s: float
    walls: tuple[Wall, ...] = ()
    hand: HandScript | RecordedHand | None = None
    fidelity: Fidelity = field(default_factory=Fidelity)
    seed: int = 0
    #: "experiment" when the document gives ``fidelity``, "automatic" when chosen from the scene
    fidelity_source: str = "experiment"
    plant_step_s: float | None = None  #: None: the emulator's default
    integrator: str | None = None  #: None: the emulator's default (implicit)
    velocity_filter: str | None = None  #: ``kind:param``; None: the loop's (lowpass:150)
    accuracy: str | None = None  #: the preset the knobs came from (ACCURACY_PRESETS), if any
    #: circles, polygons and guides (:mod:`brakebench.control.shapes`), beside the walls
    shapes: tuple = ()
    #: the ``smooth`` and ``pathfollow`` settings (:mod:`brakebench.control.controller_settings`)
    smooth_hysteresis_rad: float = _PARAMS.hysteresis_rad
    smooth_fade_s: float = _PARAMS.blend_s
    pathfollow_deadband_rad: float = _PARAMS.deadband_rad
    pathfollow_converge_m: float = _PARAMS.converge_m

    @property
    def scene(self) -> tuple:
        """Every primitive of the scene: the walls, then the shapes."""
        return self.walls + self.shapes

    def to_dict(self) -> dict[str, Any]:
        recorded = isinstance(self.hand, RecordedHand)
        # asdict copies a recording's 10**6 samples one tuple at a time (seconds, in the loop
        # thread at a start): the recording goes straight to its document form instead
        d = asdict(replace(self, hand=None) if recorded else self)
        d["walls"] = [w.to_doc() for w in self.walls]
        d["shapes"] = [shape_doc(s) for s in self.shapes]
        if recorded:  # in document form: parse_hand reads it back
            d["hand"] = recorded_hand_doc(self.hand)
        elif self.hand is not None:
            for seg, sd in zip(self.hand.segments, d["hand"]["segments"], strict=True):
                if seg.path is not None:
                    sd["path"] = path_doc(seg.path)
        return d


def _run_duration(d: dict, default: float | None) -> float:
    """The experiment's ``duration_s``: more than 0 (a run of no length measures nothing; an
    emptied field sent as 0 is refused here, not run), at most a day."""
    hi = DURATION_RANGE_S[1]
    if "duration_s" not in d and default is None:
        raise ExperimentError("duration_s", f"missing; must be in (0, {hi:g}] s (or give a hand "
                              "script of non-zero length)")
    v = d.get("duration_s", default)
    if isinstance(v, bool) or not isinstance(v, int | float) or not 0 < v <= hi:  # NaN too
        raise ExperimentError("duration_s", f"must be a number in (0, {hi:g}] s (leave it out "
                              f"to run the hand script's length), got {v!r}")
    return float(v)


def parse_experiment(d: Any) -> Experiment:
    """Validate an experiment document (see the module docstring)."""
    d = only(d, {"name", "design", "controller", "control_rate_hz", "duration_s", "walls", "hand",
                  "fidelity", "seed", "description", "plant_step_s", "integrator",
                  "velocity_filter", "accuracy", "shapes", *SETTING_KEYS}, "")
    name = check_name(d.get("name", "experiment"))
    design = d.get("design", "after")
    if not isinstance(design, str | dict):
        raise ExperimentError("design", "must be a built-in name, a file path or a design object")
    if isinstance(design, dict):  # validates lengths and ratios now, not at run time
        try:
            design_from_dict(design)
        except ValueError as exc:
            raise ExperimentError("design", str(exc)) from None
    controller = d.get("controller", "coercive")
    if controller not in CONTROLLERS:
        raise ExperimentError("controller",
                              f"must be one of {list(CONTROLLERS)}, got {controller!r}")
    walls = d.get("walls", [])
    if not isinstance(walls, list) or len(walls) > MAX_WALLS:
        raise ExperimentError("walls", f"need a list of at most {MAX_WALLS} walls")
    hand = parse_hand(d["hand"]) if d.get("hand") is not None else None
    seed = d.get("seed", 0)
    lo, hi = SEED_RANGE
    if isinstance(seed, bool) or not isinstance(seed, int) or not lo <= seed < hi:
        raise ExperimentError("seed", f"must be an integer in [0, 2**32), got {seed!r}")
    default_duration = hand.duration_s if hand is not None and hand.duration_s > 0 else None
    parsed_walls = tuple(parse_wall(w, f"walls[{i}].") for i, w in enumerate(walls))
    parsed_shapes = parse_shapes(d.get("shapes", []), len(parsed_walls))
    if "fidelity" in d:
        fidelity, fidelity_source = parse_fidelity(d["fidelity"]), "experiment"
    else:
        fidelity = Fidelity(level="rigid" if parsed_walls or parsed_shapes else "kinematic")
        fidelity_source = "automatic"
    check_fidelity(fidelity, parsed_walls + parsed_shapes)
    if isinstance(hand, RecordedHand) and hand.kind == "recorded_force" and \
            fidelity.level == "kinematic":
        raise ExperimentError("hand.kind", "recorded_force needs the rigid plant (under "
                              "kinematic the handle follows a target, and a force has none)")
    accuracy = d.get("accuracy")
    if accuracy is not None:
        if accuracy not in ACCURACY_PRESETS:
            raise ExperimentError("accuracy", f"must be one of {list(ACCURACY_PRESETS)}, got "
                                  f"{accuracy!r}")
        d = {**ACCURACY_PRESETS[accuracy], **{k: v for k, v in d.items() if v is not None}}
    integrator = d.get("integrator")
    if integrator is not None and integrator not in INTEGRATORS:
        raise ExperimentError("integrator",
                              f"must be one of {list(INTEGRATORS)}, got {integrator!r}")
    vf = d.get("velocity_filter")
    if vf is not None:
        try:
            vf = parse_velocity_filter(vf).spec
        except ValueError as exc:
            raise ExperimentError("velocity_filter", str(exc).split(": ", 1)[-1]) from None
    return Experiment(
        name=name,
        design=design,
        controller=controller,
        control_rate_hz=num(d, "control_rate_hz", "", *CONTROL_RATE_RANGE_HZ, "Hz",
                            default=CONTROL_RATE_DEFAULT_HZ),
        duration_s=_run_duration(d, default_duration),
        walls=parsed_walls,
        hand=hand,
        fidelity=fidelity,
        seed=seed,
        fidelity_source=fidelity_source,
        plant_step_s=(None if d.get("plant_step_s") is None else
                      num(d, "plant_step_s", "", *PLANT_STEP_RANGE_S, "s")),
        integrator=integrator,
        velocity_filter=vf,
        accuracy=accuracy,
        shapes=parsed_shapes,
        **parse_settings(d),
    )


def parse_shapes(shapes: Any, n_walls: int = 0, path: str = "shapes") -> tuple:
    """The ``shapes`` list; with ``n_walls`` walls beside it, at most MAX_PRIMITIVES in all."""
    if not isinstance(shapes, list) or len(shapes) + n_walls > MAX_PRIMITIVES:
        raise ExperimentError(path, f"need a list of shapes; at most {MAX_PRIMITIVES} primitives"
                              f" per scene counting walls ({n_walls} walls given)")
    return tuple(parse_shape(s, f"{path}[{i}].") for i, s in enumerate(shapes))

