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
"""

from __future__ import annotations

import math
import unicodedata
from dataclasses import asdict, dataclass, field, replace
from typing import Any

from .controller_settings import KEYS as SETTING_KEYS
from .controller_settings import parse_settings
from .design import WALL_STIFFNESS_MAX_N_PER_M
from .errors import BrakebenchError
from .passive import ControlParams

_PARAMS = ControlParams()  #: the defaults of the controller settings

CONTROLLERS = ("passive", "approximation", "coercive", "smooth", "pathfollow")
INTEGRATORS = ("implicit", "karnopp")  #: the emulator's dry-friction integrators
PLANT_STEP_RANGE_S = (1e-7, 1e-2)

#: ``accuracy`` presets: two points on the measured speed-accuracy front (docs/control.md, "§8
#: against the plant step and the integrator", bench/bench_convergence.py). A knob the document
#: (or the command line) sets explicitly wins over the preset. ``default`` leaves every knob at
#: the emulator's and the loop's defaults (lockstep plant step min(period, 1 ms), realtime
#: 0.25 ms). ``reference`` is 0.1 ms, the coarsest step from which every §8 figure that
#: converges at all has converged; finer steps cost more CPU and move the event-driven maxima
#: (max γ, max penetration) only within their spread. There is no ``fast``: the lockstep
#: emulator runs at most one plant step per period, so a coarser preset would be ``default``.
ACCURACY_PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    "reference": {"plant_step_s": 1e-4, "integrator": "implicit",
                  "velocity_filter": "lowpass:150"},
}
FIDELITY_LEVELS = ("kinematic", "rigid")
SEGMENT_KINDS = ("hold", "line", "circle", "follow_wall", "follow_path")

CONTROL_RATE_RANGE_HZ = (50.0, 5000.0)
DURATION_RANGE_S = (0.0, 24 * 3600.0)
STIFFNESS_RANGE_N_PER_M = (0.0, WALL_STIFFNESS_MAX_N_PER_M)  #: a bench's limit may be lower
POSITION_RANGE_M = (-2.0, 2.0)
SPEED_RANGE_M_PER_S = (0.0, 5.0)
FORCE_RANGE_N = (-500.0, 500.0)
HAND_STIFFNESS_RANGE = (0.0, 1e5)
HAND_DAMPING_RANGE = (0.0, 1e4)
MAX_WALLS = 16
MAX_PRIMITIVES = 16  #: walls and shapes together, per scene
MAX_SEGMENTS = 1000


class ExperimentError(BrakebenchError):
    """An experiment document is invalid. ``field`` is the dotted path of the culprit."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.reason = message


def _num(d: dict, key: str, path: str, lo: float, hi: float, unit: str = "",
         default: float | None = None) -> float:
    if key not in d:
        if default is None:
            raise ExperimentError(f"{path}{key}",
                                  f"missing; must be in [{lo:g}, {hi:g}] {unit}".rstrip())
        return default
    v = d[key]
    if (isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v)
            or not lo <= v <= hi):
        raise ExperimentError(
            f"{path}{key}",
            f"must be a number in [{lo:g}, {hi:g}] {unit}, got {v!r}".replace("  ", " "))
    return float(v)


def _vec(d: dict, key: str, path: str, lo: float, hi: float, unit: str,
         default: tuple[float, float] | None = None, nonzero: bool = False) -> tuple[float, float]:
    if key not in d:
        if default is None:
            raise ExperimentError(f"{path}{key}",
                                  f"missing; need [x, y] with entries in [{lo:g}, {hi:g}] {unit}")
        return default
    v = d[key]
    ok = (isinstance(v, list | tuple) and len(v) == 2 and all(
        not isinstance(x, bool) and isinstance(x, int | float) and math.isfinite(x)
        and lo <= x <= hi
        for x in v))
    if not ok:
        raise ExperimentError(f"{path}{key}",
                              f"need [x, y] with finite entries in [{lo:g}, {hi:g}] {unit},"
                              f" got {v!r}")
    x, y = float(v[0]), float(v[1])
    if nonzero and math.hypot(x, y) < 1e-9:
        raise ExperimentError(f"{path}{key}", "must be a non-zero vector")
    return x, y


def _only(d: Any, allowed: set[str], path: str) -> dict:
    if not isinstance(d, dict):
        raise ExperimentError(path.rstrip(".") or "experiment", "must be an object")
    extra = set(d) - allowed
    if extra:
        raise ExperimentError(f"{path}{sorted(extra)[0]}",
                              f"unknown field; allowed {sorted(allowed)}")
    return d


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


def parse_wall(d: Any, path: str = "wall.") -> Wall:
    d = _only(d, {"point_m", "normal", "stiffness_n_per_m", "damping_ns_per_m", "id"}, path)
    p = _vec(d, "point_m", path, *POSITION_RANGE_M, "m")
    n = _vec(d, "normal", path, -1e6, 1e6, "", nonzero=True)
    norm = math.hypot(*n)
    k = _num(d, "stiffness_n_per_m", path, *STIFFNESS_RANGE_N_PER_M, "N/m")
    c = _num(d, "damping_ns_per_m", path, 0.0, 1e5, "N·s/m", default=0.0)
    return Wall(point_m=p, normal=(n[0] / norm, n[1] / norm), stiffness_n_per_m=k,
                damping_ns_per_m=c)


@dataclass(frozen=True, slots=True)
class Segment:
    kind: str
    duration_s: float | None = None
    to_m: tuple[float, float] | None = None
    center_m: tuple[float, float] | None = None
    radius_m: float | None = None
    turns: float | None = None
    direction: tuple[float, float] | None = None
    speed_m_per_s: float | None = None
    press_n: tuple[float, float] = (0.0, 0.0)
    path: Any = None  #: follow_path: a control.guide Polyline or Arc
    press_in_n: float = 0.0  #: circle: press toward the centre (< 0: outward) [N]
    press_left_n: float = 0.0  #: follow_path: press to the left of the direction of travel [N]

    def length_m(self) -> float:
        """Distance the target runs in a circle or follow_path segment."""
        if self.kind == "circle":
            return abs(self.turns) * 2 * math.pi * self.radius_m
        from .guide import length_m

        return length_m(self.path)


def parse_segment(d: Any, path: str) -> Segment:
    d = _only(d, {"kind", "duration_s", "to_m", "center_m", "radius_m", "turns", "direction",
                  "speed_m_per_s", "press_n", "press_in_n", "press_left_n", "path"}, path)
    kind = d.get("kind")
    if kind not in SEGMENT_KINDS:
        raise ExperimentError(f"{path}kind", f"must be one of {list(SEGMENT_KINDS)}, got {kind!r}")
    press = _vec(d, "press_n", path, *FORCE_RANGE_N, "N", default=(0.0, 0.0))
    if kind == "hold":
        return Segment(kind, duration_s=_num(d, "duration_s", path, *DURATION_RANGE_S, "s"),
                       press_n=press)
    if kind == "line":
        speed = _num(d, "speed_m_per_s", path, *SPEED_RANGE_M_PER_S, "m/s")
        if speed <= 0:
            raise ExperimentError(f"{path}speed_m_per_s", "must be > 0 m/s for a line")
        return Segment(kind, to_m=_vec(d, "to_m", path, *POSITION_RANGE_M, "m"),
                       speed_m_per_s=speed, press_n=press)
    if kind == "circle":
        speed = _num(d, "speed_m_per_s", path, *SPEED_RANGE_M_PER_S, "m/s")
        if speed <= 0:
            raise ExperimentError(f"{path}speed_m_per_s", "must be > 0 m/s for a circle")
        r = _num(d, "radius_m", path, 1e-4, 1.0, "m")
        return Segment(kind, center_m=_vec(d, "center_m", path, *POSITION_RANGE_M, "m"), radius_m=r,
                       turns=_num(d, "turns", path, -100.0, 100.0, "", default=1.0),
                       speed_m_per_s=speed, press_n=press,
                       press_in_n=_num(d, "press_in_n", path, *FORCE_RANGE_N, "N", default=0.0))
    if kind == "follow_path":
        from .shapes import parse_path

        speed = _num(d, "speed_m_per_s", path, *SPEED_RANGE_M_PER_S, "m/s")
        if speed <= 0:
            raise ExperimentError(f"{path}speed_m_per_s", "must be > 0 m/s for follow_path")
        if "path" not in d:
            raise ExperimentError(f"{path}path", 'missing; need {"kind": "polyline" | "arc", ...}')
        return Segment(kind, path=parse_path(d["path"], f"{path}path."), speed_m_per_s=speed,
                       press_n=press,
                       press_left_n=_num(d, "press_left_n", path, *FORCE_RANGE_N, "N",
                                         default=0.0))
    # follow_wall: move along `direction` at `speed` for `duration_s`, pressing with press_n
    direction = _vec(d, "direction", path, -1e6, 1e6, "", nonzero=True)
    norm = math.hypot(*direction)
    return Segment(kind, direction=(direction[0] / norm, direction[1] / norm),
                   speed_m_per_s=_num(d, "speed_m_per_s", path, *SPEED_RANGE_M_PER_S, "m/s"),
                   duration_s=_num(d, "duration_s", path, *DURATION_RANGE_S, "s"), press_n=press)


@dataclass(frozen=True, slots=True)
class HandScript:
    """The scripted operator: an impedance pulling the handle toward a moving target."""

    start_m: tuple[float, float]
    stiffness_n_per_m: float = 400.0
    damping_ns_per_m: float = 10.0
    segments: tuple[Segment, ...] = ()

    @property
    def duration_s(self) -> float:
        """Total scripted time (lines and circles take length/speed)."""
        t = 0.0
        pos = self.start_m
        for s in self.segments:
            if s.kind == "line":
                t += math.dist(pos, s.to_m) / s.speed_m_per_s
                pos = s.to_m
            elif s.kind == "circle":
                t += s.length_m() / s.speed_m_per_s
            elif s.kind == "follow_path":
                t += s.length_m() / s.speed_m_per_s
                pos = _path_end(s.path)
            elif s.kind == "follow_wall":
                t += s.duration_s
                pos = (pos[0] + s.direction[0] * s.speed_m_per_s * s.duration_s,
                       pos[1] + s.direction[1] * s.speed_m_per_s * s.duration_s)
            else:
                t += s.duration_s
        return t


    def motion_intervals(self) -> tuple[tuple[float, float], ...]:
        """Script-time intervals [s] in which the target moves (every segment but ``hold``).

        A handle at rest during a hold is where the hand wants it, not stuck: the stuck time
        that counts only these intervals does not depend on how the handle comes to rest.
        """
        out = []
        t = 0.0
        pos = self.start_m
        for s in self.segments:
            if s.kind == "line":
                d = math.dist(pos, s.to_m) / s.speed_m_per_s
                pos = s.to_m
            elif s.kind == "circle":
                d = s.length_m() / s.speed_m_per_s
            elif s.kind == "follow_path":
                d = s.length_m() / s.speed_m_per_s
                pos = _path_end(s.path)
            elif s.kind == "follow_wall":
                d = s.duration_s
                pos = (pos[0] + s.direction[0] * s.speed_m_per_s * s.duration_s,
                       pos[1] + s.direction[1] * s.speed_m_per_s * s.duration_s)
            else:
                t += s.duration_s
                continue
            if d > 0 and (s.kind != "follow_wall" or s.speed_m_per_s > 0):
                out.append((t, t + d))
            t += d
        return tuple(out)


HAND_KINDS = ("script", "recorded_force", "recorded_target")
MAX_RECORDED_SAMPLES = 1_000_000


@dataclass(frozen=True, slots=True)
class RecordedHand:
    """An operator replayed from a log: samples ``values`` at plant times ``t_s`` [s].

    * ``recorded_force``: ``values`` are the hand force [N] applied open-loop (the sample with
      the first time stamp at or after the plant time; none after the last sample).
    * ``recorded_target``: ``values`` are the impedance hand's target [m], linear between
      samples (its slope the target velocity), pulled with ``stiffness_n_per_m`` and
      ``damping_ns_per_m`` like a script's hand (no press: it is part of the target).

    ``motion_s`` are the intervals in which the operator tries to move the handle (the source
    script's, for the stuck time that excludes holds); by default the whole recording.
    """

    kind: str
    start_m: tuple[float, float]
    t_s: tuple[float, ...]
    values: tuple[tuple[float, float], ...]
    stiffness_n_per_m: float = 0.0
    damping_ns_per_m: float = 0.0
    motion_s: tuple[tuple[float, float], ...] | None = None

    @property
    def duration_s(self) -> float:
        return self.t_s[-1]

    def motion_intervals(self) -> tuple[tuple[float, float], ...]:
        return self.motion_s if self.motion_s is not None else ((0.0, self.t_s[-1]),)


def _pairs(d: dict, key: str, path: str, lo: float, hi: float, unit: str, n: int
           ) -> tuple[tuple[float, float], ...]:
    import numpy as np

    v = d.get(key)
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape != (n, 2) or not np.isfinite(a).all() or a.min() < lo or \
            a.max() > hi:
        raise ExperimentError(f"{path}{key}", f"need {n} [x, y] pairs (one per t_s) with "
                              f"finite entries in [{lo:g}, {hi:g}] {unit}")
    return tuple(map(tuple, a.tolist()))


def parse_recorded_hand(d: Any, path: str = "hand.") -> RecordedHand:
    import numpy as np

    kind = d.get("kind")
    key = "force_n" if kind == "recorded_force" else "target_m"
    allowed = {"kind", "start_m", "t_s", key, "motion_s"}
    if kind == "recorded_target":
        allowed |= {"stiffness_n_per_m", "damping_ns_per_m"}
    d = _only(d, allowed, path)
    t = d.get("t_s")
    try:
        ta = np.asarray(t, dtype=float)
    except (TypeError, ValueError):
        ta = None
    if (ta is None or ta.ndim != 1 or not 1 <= ta.size <= MAX_RECORDED_SAMPLES
            or not np.isfinite(ta).all() or ta[0] < 0 or (np.diff(ta) <= 0).any()):
        raise ExperimentError(f"{path}t_s", f"need 1 to {MAX_RECORDED_SAMPLES} finite, "
                              "strictly increasing plant times >= 0 s")
    if not ta[-1] <= DURATION_RANGE_S[1]:
        raise ExperimentError(f"{path}t_s", f"the recording would last {ta[-1]:.6g} s, more "
                              f"than the {DURATION_RANGE_S[1]:g} s a hand may last")
    if kind == "recorded_force":
        values = _pairs(d, key, path, *FORCE_RANGE_N, "N", ta.size)
    else:
        values = _pairs(d, key, path, *POSITION_RANGE_M, "m", ta.size)
    motion = d.get("motion_s")
    if motion is not None:
        if not isinstance(motion, list) or len(motion) > MAX_SEGMENTS:
            raise ExperimentError(f"{path}motion_s", f"need a list of at most {MAX_SEGMENTS} "
                                  "[t0, t1] intervals")
        motion = _pairs(d, "motion_s", path, 0.0, DURATION_RANGE_S[1], "s", len(motion))
        if any(a > b for a, b in motion):
            raise ExperimentError(f"{path}motion_s", "each interval needs t0 <= t1")
    return RecordedHand(
        kind=kind, start_m=_vec(d, "start_m", path, *POSITION_RANGE_M, "m"),
        t_s=tuple(ta.tolist()), values=values,
        stiffness_n_per_m=(_num(d, "stiffness_n_per_m", path, *HAND_STIFFNESS_RANGE, "N/m")
                           if kind == "recorded_target" else 0.0),
        damping_ns_per_m=(_num(d, "damping_ns_per_m", path, *HAND_DAMPING_RANGE, "N·s/m",
                               default=0.0) if kind == "recorded_target" else 0.0),
        motion_s=motion)


def _path_end(p) -> tuple[float, float]:
    from .guide import length_m, point_at

    return point_at(p, length_m(p))


def parse_hand(d: Any, path: str = "hand.") -> HandScript | RecordedHand:
    """A hand: a script (``kind`` absent or ``script``), or a recording (:class:`RecordedHand`)."""
    kind = d.get("kind", "script") if isinstance(d, dict) else "script"
    if kind not in HAND_KINDS:
        raise ExperimentError(f"{path}kind", f"must be one of {list(HAND_KINDS)}, got {kind!r}")
    if kind != "script":
        return parse_recorded_hand(d, path)
    d = _only(d, {"kind", "start_m", "stiffness_n_per_m", "damping_ns_per_m", "segments"}, path)
    segs = d.get("segments", [])
    if not isinstance(segs, list) or len(segs) > MAX_SEGMENTS:
        raise ExperimentError(f"{path}segments", f"need a list of at most {MAX_SEGMENTS} segments")
    return check_script_duration(HandScript(
        start_m=_vec(d, "start_m", path, *POSITION_RANGE_M, "m"),
        stiffness_n_per_m=_num(d, "stiffness_n_per_m", path, *HAND_STIFFNESS_RANGE, "N/m",
                               default=400.0),
        damping_ns_per_m=_num(d, "damping_ns_per_m", path, *HAND_DAMPING_RANGE, "N·s/m",
                              default=10.0),
        segments=tuple(parse_segment(s, f"{path}segments[{i}].") for i, s in enumerate(segs)),
    ), path)


def check_script_duration(script: HandScript, path: str = "hand.") -> HandScript:
    """Refuse a script whose segments or whole take longer than DURATION_RANGE_S allows: a
    line, circle or follow_path segment lasts its length over its speed, which a tiny speed
    makes unbounded (1e-12 m/s over 22 mm: 2.2e10 s). Returns ``script``."""
    hi = DURATION_RANGE_S[1]
    pos = script.start_m
    total = 0.0
    for i, s in enumerate(script.segments):
        if s.kind in ("line", "circle", "follow_path"):
            if s.kind == "line":
                length, pos = math.dist(pos, s.to_m), s.to_m
            else:
                length = s.length_m()
                if s.kind == "follow_path":
                    pos = _path_end(s.path)
            d = length / s.speed_m_per_s
            if not d <= hi:
                raise ExperimentError(f"{path}segments[{i}].speed_m_per_s",
                                      f"the {s.kind} segment of {length:.6g} m at "
                                      f"{s.speed_m_per_s:g} m/s would take {d:.3g} s, more than "
                                      f"the {hi:g} s a script may last; need a speed of at "
                                      f"least {length / hi:.3g} m/s")
        else:
            d = s.duration_s
            if s.kind == "follow_wall":
                pos = (pos[0] + s.direction[0] * s.speed_m_per_s * d,
                       pos[1] + s.direction[1] * s.speed_m_per_s * d)
        total += d
    if not total <= hi:
        raise ExperimentError(f"{path}segments", f"the script would take {total:.6g} s in all, "
                              f"more than the {hi:g} s it may last")
    return script


@dataclass(frozen=True, slots=True)
class Fidelity:
    level: str = "rigid"
    brake_lag: bool = False
    encoder_quantisation: bool = True
    sensor_noise: bool = False


def parse_fidelity(d: Any, path: str = "fidelity.") -> Fidelity:
    if isinstance(d, str):
        d = {"level": d}
    d = _only(d, {"level", "brake_lag", "encoder_quantisation", "sensor_noise"}, path)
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
        from .shapes import path_doc, shape_doc

        recorded = isinstance(self.hand, RecordedHand)
        # asdict copies a recording's 10**6 samples one tuple at a time (seconds, in the loop
        # thread at a start): the recording goes straight to its document form instead
        d = asdict(replace(self, hand=None) if recorded else self)
        d["shapes"] = [shape_doc(s) for s in self.shapes]
        if recorded:  # in document form: parse_hand reads it back
            d["hand"] = recorded_hand_doc(self.hand)
        elif self.hand is not None:
            for seg, sd in zip(self.hand.segments, d["hand"]["segments"], strict=True):
                if seg.path is not None:
                    sd["path"] = path_doc(seg.path)
        return d


def recorded_hand_doc(h: RecordedHand) -> dict[str, Any]:
    """A :class:`RecordedHand` as the experiment document's ``hand`` object."""
    out: dict[str, Any] = {"kind": h.kind, "start_m": list(h.start_m), "t_s": list(h.t_s),
                           ("force_n" if h.kind == "recorded_force" else "target_m"):
                               [list(v) for v in h.values]}
    if h.kind == "recorded_target":
        out["stiffness_n_per_m"] = h.stiffness_n_per_m
        out["damping_ns_per_m"] = h.damping_ns_per_m
    if h.motion_s is not None:
        out["motion_s"] = [list(m) for m in h.motion_s]
    return out


#: what a name may not contain: control characters (NUL, tab, newline), format characters (the
#: bidi overrides such as U+202E, the BOM U+FEFF, zero-width ones), surrogates, private-use and
#: unassigned code points, line and paragraph separators
_NAME_REFUSED = frozenset({"Cc", "Cf", "Cs", "Co", "Cn", "Zl", "Zp"})


def check_name(value: Any, field: str = "name", max_len: int = 200) -> str:
    """A name people will read (the page, the history, a log's id): 1 to ``max_len``
    characters of printable text, any script and emoji included. The one check of the
    command line and the service."""
    if not isinstance(value, str) or not 0 < len(value) <= max_len:
        raise ExperimentError(field, f"must be a string of 1 to {max_len} characters")
    for i, ch in enumerate(value):
        if unicodedata.category(ch) in _NAME_REFUSED:
            raise ExperimentError(field, f"must be printable text; character {i} is "
                                  f"U+{ord(ch):04X} {unicodedata.name(ch, '(unnamed)')}, a "
                                  "control or format character")
    if not value.strip():
        raise ExperimentError(field, "must not be blank")
    return value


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
    d = _only(d, {"name", "design", "controller", "control_rate_hz", "duration_s", "walls", "hand",
                  "fidelity", "seed", "description", "plant_step_s", "integrator",
                  "velocity_filter", "accuracy", "shapes", *SETTING_KEYS}, "")
    name = check_name(d.get("name", "experiment"))
    design = d.get("design", "after")
    if not isinstance(design, str | dict):
        raise ExperimentError("design", "must be a built-in name, a file path or a design object")
    if isinstance(design, dict):
        from .design import design_from_dict  # validates lengths and ratios now, not at run time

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
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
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
        from .estimator import parse_velocity_filter

        try:
            vf = parse_velocity_filter(vf).spec
        except ValueError as exc:
            raise ExperimentError("velocity_filter", str(exc).split(": ", 1)[-1]) from None
    return Experiment(
        name=name,
        design=design,
        controller=controller,
        control_rate_hz=_num(d, "control_rate_hz", "", *CONTROL_RATE_RANGE_HZ, "Hz",
                             default=1000.0),
        duration_s=_run_duration(d, default_duration),
        walls=parsed_walls,
        hand=hand,
        fidelity=fidelity,
        seed=seed,
        fidelity_source=fidelity_source,
        plant_step_s=(None if d.get("plant_step_s") is None else
                      _num(d, "plant_step_s", "", *PLANT_STEP_RANGE_S, "s")),
        integrator=integrator,
        velocity_filter=vf,
        accuracy=accuracy,
        shapes=parsed_shapes,
        **parse_settings(d),
    )


def parse_shapes(shapes: Any, n_walls: int = 0, path: str = "shapes") -> tuple:
    """The ``shapes`` list; with ``n_walls`` walls beside it, at most MAX_PRIMITIVES in all."""
    from .shapes import parse_shape

    if not isinstance(shapes, list) or len(shapes) + n_walls > MAX_PRIMITIVES:
        raise ExperimentError(path, f"need a list of shapes; at most {MAX_PRIMITIVES} primitives"
                              f" per scene counting walls ({n_walls} walls given)")
    return tuple(parse_shape(s, f"{path}[{i}].") for i, s in enumerate(shapes))


def check_fidelity(fidelity: Fidelity, walls) -> None:
    """Refuse a scene that needs more than its fidelity: walls or shapes under ``kinematic``."""
    if walls and fidelity.level == "kinematic":
        raise ExperimentError(
            "fidelity.level",
            f"kinematic cannot display walls or shapes ({len(walls)} given): the handle follows "
            "the hand target through the brakes; use rigid, or leave fidelity out (rigid is chosen "
            "for a scene with walls)")


def check_stiffness(k: float, kmax: float, field: str, source: str,
                    positive: bool = False) -> None:
    """Refuse a wall's or shape's stiffness ``k`` above ``kmax`` N/m, a bench's limit
    (``source`` says whose, e.g. "limits.wall_stiffness_max_n_per_m of design 'after'"): the
    one check the control loop makes at every scene change and start, and the service at its
    edge (``positive``: zero is refused too, the range is then (0, kmax])."""
    if k > kmax or (positive and not k > 0):
        raise ExperimentError(field, f"must be in {'(' if positive else '['}0, {kmax:g}] N/m "
                              f"({source}), got {k:g}")
